//! `lts demo`: the method end to end on simulated areas, as far as its stages are built:
//! simulate, ingest, prepare, register, label, and evaluate the labels against the truth.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_eval::matching::match_nearest;
use lts_eval::{Confusion, RocCurve};
use lts_label::labels::LabelParams;
use lts_lake::Lake;
use lts_lake::stages::{LabelStage, RegisterStage};
use lts_prep::stage::{PrepConfig, RegisterConfig, needs_prep, prep_session, register_site};
use lts_sim::{OutputFormat, SimConfig};

use crate::cli::{DemoArgs, IngestArgs};
use crate::commands::{Context, ingest, simulate};

/// One row of the labels table: a session's labels against the simulator's truth.
#[derive(Debug, serde::Serialize)]
struct LabelRow {
    site: String,
    session: String,
    points: usize,
    roc_auc: f64,
    gmean_threshold: f64,
    miou: f64,
    registration_error_m: f64,
    registration_error_deg: f64,
}

fn run_area(
    ctx: &Context,
    lake: &Lake,
    name: &str,
    config: &SimConfig,
    out: &Path,
) -> anyhow::Result<Vec<LabelRow>> {
    let dir = out.join(name);
    eprintln!(
        "[{name}] simulating {} x {} m, {} sessions",
        config.width_m, config.length_m, config.sessions
    );
    let manifest = simulate::simulate(ctx, config, &dir, OutputFormat::Mcap)?;
    let site = SiteId::new(name)?;
    let lake_ctx = Context {
        lake: lake.root().to_string(),
        quiet: ctx.quiet,
    };
    for s in &manifest.sessions {
        let session = SessionId::new(&s.id)?;
        let replace = lake.session(&site, &session)?.is_some();
        let args = IngestArgs {
            site: name.into(),
            session: s.id.clone(),
            recorded_at: Some(s.recorded_at.clone()),
            cloud_topic: None,
            pose_topic: None,
            poses: None,
            voxel: Some(0.05),
            replace,
            json: false,
            files: vec![dir.join(&s.recording)],
        };
        let sum = ingest::ingest(&lake_ctx, &args)
            .with_context(|| format!("ingesting {}", dir.join(&s.recording).display()))?;
        eprintln!(
            "[{name}] ingested {}: {} points ({} read, 5 cm voxels)",
            s.id, sum.points, sum.input_points
        );
    }
    let prep = PrepConfig::default();
    for r in lake.sessions(Some(&site))? {
        if needs_prep(&r, &prep) {
            let rep = prep_session(lake, &site, &r.session, &prep)?;
            eprintln!(
                "[{name}] prepared {}: {} ground, {} outliers of {} points",
                rep.session, rep.ground, rep.outliers, rep.points
            );
        }
    }
    let regs = register_site(lake, &site, None, &RegisterConfig::default(), false)?;
    let label = lts_label::stage::label_site(lake, &site, &LabelParams::default(), false)?;
    eprintln!(
        "[{name}] {} labelling of {} sessions in {:.1} s",
        label.mode,
        label.sessions.len(),
        label.seconds
    );

    // Evaluate each session's labels against its truth file, in its own world frame.
    let mut rows = Vec::new();
    let w0 = nalgebra::Matrix4::from_row_slice(&manifest.sessions[0].world_from_site.concat());
    for s in &manifest.sessions {
        let session = SessionId::new(&s.id)?;
        let rec = lake.session(&site, &session)?.context("session vanished")?;
        let reg: RegisterStage = rec.stage("register").context("not registered")?;
        let stage: LabelStage = rec.stage("label").context("not labelled")?;
        let ids: Vec<SessionId> = stage
            .sessions
            .iter()
            .filter_map(|x| SessionId::new(x).ok())
            .collect();
        let labels = lake.read_labels(&site, &session, &ids, None)?;
        let to_session = reg.pose().inverse();
        let frame = rec.local_frame();
        let xyz: Vec<[f64; 3]> = labels
            .xyz
            .iter()
            .map(|p| {
                let q = to_session * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                frame.to_world([q.x as f32, q.y as f32, q.z as f32])
            })
            .collect();
        let truth = lts_formats::ply::read_ply(&dir.join(&s.truth))?;
        let dynamic = &truth
            .scalar("dynamic")
            .context("truth without dynamic")?
            .values;
        let m = match_nearest(&truth.xyz, &xyz, 0.1)?;
        let (mut sc, mut t) = (Vec::new(), Vec::new());
        for (k, mm) in m.iter().enumerate() {
            if let Some(i) = mm {
                sc.push(labels.label[k]);
                t.push(dynamic[*i] >= 0.5);
            }
        }
        let roc = RocCurve::new(&sc, &t)?;
        let best = roc.gmean_optimal();
        let c = Confusion::new(&sc, &t, best.threshold)?;
        // Registration error against the simulator's offsets.
        let ws = nalgebra::Matrix4::from_row_slice(&s.world_from_site.concat());
        let want = w0 * ws.try_inverse().context("singular transform")?;
        let got = reg.pose().to_homogeneous();
        let dt = (got.fixed_view::<3, 1>(0, 3) - want.fixed_view::<3, 1>(0, 3)).norm();
        let dr = got.fixed_view::<3, 3>(0, 0).transpose() * want.fixed_view::<3, 3>(0, 0);
        let deg = ((dr.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        rows.push(LabelRow {
            site: name.into(),
            session: s.id.clone(),
            points: sc.len(),
            roc_auc: roc.auc(),
            gmean_threshold: best.threshold,
            miou: c.miou(),
            registration_error_m: dt,
            registration_error_deg: deg,
        });
    }
    let _ = regs;
    Ok(rows)
}

pub fn run(ctx: &Context, a: DemoArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    std::fs::create_dir_all(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
    let lake_dir = a.out.join("lake");
    let lake = Lake::open(&lake_dir.display().to_string())?;
    // Area 1 (the large lot; the small one with --quick) and area 2 (another seed, small).
    let mut area1 = if a.quick {
        SimConfig::small()
    } else {
        SimConfig::default()
    };
    area1.seed = 1;
    let mut area2 = SimConfig::small();
    area2.seed = 2;
    let mut rows = run_area(ctx, &lake, "area1", &area1, &a.out)?;
    rows.extend(run_area(ctx, &lake, "area2", &area2, &a.out)?);

    let mut md = String::new();
    let _ = writeln!(md, "# lts demo report\n");
    let _ = writeln!(
        md,
        "Two simulated areas, five sessions each, one month apart; recordings in `area1/`, `area2/`, the lake in `lake/`.\n"
    );
    let _ = writeln!(
        md,
        "## Automatic labels against the simulator's truth (Table 1 of the paper)\n"
    );
    let _ = writeln!(
        md,
        "| area | session | points | ROC AUC | G-mean threshold | mIoU at it | registration error |"
    );
    let _ = writeln!(md, "| --- | --- | ---: | ---: | ---: | ---: | ---: |");
    for r in &rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.4} | {:.3} | {:.3} | {:.1} mm, {:.3} deg |",
            r.site,
            r.session,
            r.points,
            r.roc_auc,
            r.gmean_threshold,
            r.miou,
            1e3 * r.registration_error_m,
            r.registration_error_deg
        );
    }
    let _ = writeln!(
        md,
        "\nThe network (Table 2: predictions on the second area) is not built yet; see the README's status."
    );
    let report = a.out.join("report.md");
    lts_core::atomic::write_bytes_atomic(&report, md.as_bytes())
        .with_context(|| report.display().to_string())?;
    let json = a.out.join("report.json");
    lts_core::atomic::write_bytes_atomic(&json, serde_json::to_string_pretty(&rows)?.as_bytes())
        .with_context(|| json.display().to_string())?;
    print!("{md}");
    let mean = |site: &str| {
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| r.site == site)
            .map(|r| r.roc_auc)
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    println!(
        "\nlabels: mean ROC AUC {:.4} on area1, {:.4} on area2",
        mean("area1"),
        mean("area2")
    );
    println!("report: {}  ({})", report.display(), json.display());
    println!(
        "lake: {}   pictures: {}",
        lake_dir.display(),
        a.out.join("area1/site.png").display()
    );
    println!("done in {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
