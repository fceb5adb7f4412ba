//! `lts demo`: the whole method on simulated areas, end to end: simulate, ingest, prepare,
//! register, label, train LTS-NET and the classifier baseline on session 0 of area 1, predict
//! every other map, evaluate labels and predictions against the simulator's truth, and write the
//! report (tables, figures, JSON) and Rerun recordings.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use lts_core::{ModelId, PredictionMap, SessionId, SiteId};
use lts_eval::matching::match_nearest;
use lts_eval::{Confusion, RocCurve};
use lts_label::labels::LabelParams;
use lts_lake::Lake;
use lts_lake::stages::{LabelStage, RegisterStage};
use lts_model::data::MapInput;
use lts_model::model_dir::TrainedModel;
use lts_model::train::{TrainOptions, train};
use lts_model::{ModelConfig, ModelKind};
use lts_prep::stage::{PrepConfig, RegisterConfig, needs_prep, prep_session, register_site};
use lts_report::{Colormap, MarkdownTable, fmt3};
use lts_sim::{Manifest, OutputFormat, SimConfig};

use crate::cli::{DemoArgs, IngestArgs};
use crate::commands::train::TrainBars;
use crate::commands::{Context, ingest, simulate};

/// One row of Table 1: a session's labels against the simulator's truth.
#[derive(Debug, Clone, serde::Serialize)]
struct LabelRow {
    site: String,
    session: String,
    points: usize,
    unmatched: usize,
    roc_auc: f64,
    gmean_threshold: f64,
    miou: f64,
    registration_error_m: f64,
    registration_error_deg: f64,
}

/// One row of Table 2: both networks on one map.
#[derive(Debug, Clone, serde::Serialize)]
struct PredictionRow {
    experiment: String,
    site: String,
    session: String,
    trained_on_it: bool,
    points: usize,
    baseline_miou: f64,
    baseline_rmse: f64,
    baseline_auc: f64,
    lts_net_miou: f64,
    lts_net_rmse: f64,
    lts_net_auc: f64,
}

/// A simulated area in the lake.
struct Area {
    name: String,
    site: SiteId,
    dir: PathBuf,
    manifest: Manifest,
}

/// A map's scores matched onto the truth: the score and the truth of every matched point.
struct Matched {
    scores: Vec<f32>,
    truth: Vec<bool>,
    /// Per scored point: its truth (NaN where unmatched), for the figures.
    truth_per_point: Vec<f32>,
    unmatched: usize,
}

fn build_area(
    ctx: &Context,
    lake: &Lake,
    name: &str,
    config: &SimConfig,
    out: &Path,
) -> anyhow::Result<Area> {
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
    register_site(lake, &site, None, &RegisterConfig::default(), false)?;
    let label = lts_label::stage::label_site(lake, &site, &LabelParams::default(), false)?;
    eprintln!(
        "[{name}] {} labelling of {} sessions in {:.1} s",
        label.mode,
        label.sessions.len(),
        label.seconds
    );
    Ok(Area {
        name: name.into(),
        site,
        dir,
        manifest,
    })
}

/// The truth of each reference-frame point of a session, from its truth file (in its world
/// frame): 1 dynamic, 0 stable, NaN where no truth point lies within 10 cm.
fn truth_of_points(
    lake: &Lake,
    area: &Area,
    session: &str,
    xyz: &[[f32; 3]],
) -> anyhow::Result<Vec<f32>> {
    let s = area
        .manifest
        .sessions
        .iter()
        .find(|s| s.id == session)
        .context("session not in the manifest")?;
    let sid = SessionId::new(session)?;
    let rec = lake
        .session(&area.site, &sid)?
        .context("session vanished")?;
    let reg: RegisterStage = rec.stage("register").context("not registered")?;
    let to_session = reg.pose().inverse();
    let frame = rec.local_frame();
    let world: Vec<[f64; 3]> = xyz
        .iter()
        .map(|p| {
            let q = to_session * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            frame.to_world([q.x as f32, q.y as f32, q.z as f32])
        })
        .collect();
    let truth = lts_formats::ply::read_ply(&area.dir.join(&s.truth))?;
    let dynamic = &truth
        .scalar("dynamic")
        .context("truth without dynamic")?
        .values;
    let m = match_nearest(&truth.xyz, &world, 0.1)?;
    Ok(m.iter()
        .map(|mm| mm.map_or(f32::NAN, |i| dynamic[i] as f32))
        .collect())
}

impl Matched {
    /// The scores of the points that have a truth, beside it.
    fn new(truth_per_point: Vec<f32>, scores: &[f32]) -> Matched {
        let mut out = Matched {
            scores: Vec::new(),
            truth: Vec::new(),
            truth_per_point: Vec::new(),
            unmatched: 0,
        };
        for (t, s) in truth_per_point.iter().zip(scores) {
            if t.is_nan() {
                out.unmatched += 1;
            } else {
                out.scores.push(*s);
                out.truth.push(*t >= 0.5);
            }
        }
        out.truth_per_point = truth_per_point;
        out
    }
}

fn label_rows(lake: &Lake, area: &Area) -> anyhow::Result<(Vec<LabelRow>, Vec<RocCurve>)> {
    let mut rows = Vec::new();
    let mut curves = Vec::new();
    let w0 = nalgebra::Matrix4::from_row_slice(&area.manifest.sessions[0].world_from_site.concat());
    for s in &area.manifest.sessions {
        let session = SessionId::new(&s.id)?;
        let rec = lake
            .session(&area.site, &session)?
            .context("session vanished")?;
        let reg: RegisterStage = rec.stage("register").context("not registered")?;
        let stage: LabelStage = rec.stage("label").context("not labelled")?;
        let ids: Vec<SessionId> = stage
            .sessions
            .iter()
            .filter_map(|x| SessionId::new(x).ok())
            .collect();
        let labels = lake.read_labels(&area.site, &session, &ids, None)?;
        let m = Matched::new(
            truth_of_points(lake, area, &s.id, &labels.xyz)?,
            &labels.label,
        );
        let roc = RocCurve::new(&m.scores, &m.truth)?;
        let best = roc.gmean_optimal();
        let c = Confusion::new(&m.scores, &m.truth, best.threshold)?;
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
            site: area.name.clone(),
            session: s.id.clone(),
            points: m.scores.len(),
            unmatched: m.unmatched,
            roc_auc: roc.auc(),
            gmean_threshold: best.threshold,
            miou: c.miou(),
            registration_error_m: dt,
            registration_error_deg: deg,
        });
        curves.push(roc);
    }
    Ok((rows, curves))
}

fn train_pair(
    ctx: &Context,
    cfg: &ModelConfig,
    train_map: &MapInput,
    dir: &Path,
) -> anyhow::Result<(TrainedModel, TrainedModel)> {
    let mut out = Vec::new();
    for (kind, name) in [
        (ModelKind::Regression, "lts-net"),
        (ModelKind::Classifier, "baseline"),
    ] {
        let path = dir.join(name);
        eprintln!(
            "[train] {kind} on {} ({} points), {} epochs -> {}",
            train_map.name,
            train_map.xyz.len(),
            cfg.train.epochs,
            path.display()
        );
        let opts = TrainOptions {
            kind,
            resume: false,
            device: lts_model::device(),
            eval_batch: 8,
            validate_every: 1,
        };
        let mut bars = TrainBars::new(ctx.quiet);
        let info = train(
            cfg,
            std::slice::from_ref(train_map),
            &[],
            &path,
            &opts,
            &mut bars,
        )?;
        drop(bars);
        eprintln!(
            "[train] {kind}: {:.0} s, training AUC {:.4}, threshold {:.3}",
            info.train_seconds,
            info.train_auc.unwrap_or(f64::NAN),
            info.threshold
        );
        out.push(TrainedModel::load(&path, &lts_model::device())?);
    }
    let classifier = out.pop().context("two models")?;
    let regression = out.pop().context("two models")?;
    Ok((regression, classifier))
}

/// What the figures need of one map's predictions.
struct MapScores {
    site: String,
    session: String,
    xyz: Vec<[f32; 3]>,
    label: Vec<f32>,
    truth: Vec<f32>,
    lts_net: Vec<f32>,
    baseline: Vec<f32>,
    lts_net_miou: f64,
    trained_on_it: bool,
}

fn predict_area(
    lake: &Lake,
    area: &Area,
    experiment: &str,
    train_ref: (&str, &str),
    models: &(TrainedModel, TrainedModel),
    limit: Option<usize>,
) -> anyhow::Result<(Vec<PredictionRow>, Vec<MapScores>)> {
    let mut rows = Vec::new();
    let mut maps = Vec::new();
    // The training map is scored too (as in the paper's tables); `limit` caps the others.
    let mut others = 0;
    for s in &area.manifest.sessions {
        let is_train = train_ref == (area.name.as_str(), s.id.as_str());
        if !is_train {
            others += 1;
            if limit.is_some_and(|l| others > l) {
                continue;
            }
        } else if limit.is_some() {
            continue;
        }
        let sid = SessionId::new(&s.id)?;
        let map = lts_model::dataset::load_session(lake, &area.site, &sid, true)?;
        let labels = map.target.clone().unwrap_or_default();
        let truth = truth_of_points(lake, area, &s.id, &map.xyz)?;
        let mut res = Vec::new();
        for (model, id) in [(&models.0, "lts-net"), (&models.1, "baseline")] {
            let t0 = Instant::now();
            let (score, votes) = model.predict(&map, 8, &mut |_, _| {})?;
            let mut meta = std::collections::HashMap::new();
            meta.insert(
                "lts.threshold".into(),
                serde_json::json!(model.info.threshold),
            );
            meta.insert(
                "lts.kind".into(),
                serde_json::json!(model.info.kind.to_string()),
            );
            meta.insert("lts.experiment".into(), serde_json::json!(experiment));
            let model_id = ModelId::new(format!("{experiment}-{id}"))?;
            lake.write_predictions(
                &area.site,
                &sid,
                &model_id,
                &PredictionMap {
                    xyz: map.xyz.clone(),
                    score: score.clone(),
                    votes,
                },
                &meta,
            )?;
            let m = Matched::new(truth.clone(), &score);
            let c = Confusion::new(&m.scores, &m.truth, model.info.threshold)?;
            let auc = RocCurve::new(&m.scores, &m.truth)
                .map(|r| r.auc())
                .unwrap_or(f64::NAN);
            let rmse = lts_eval::rmse(&score, &labels).unwrap_or(f64::NAN);
            eprintln!(
                "[{experiment}] {id} on {}/{}: mIoU {:.3}, AUC {:.4}, RMSE {:.4} ({:.1} s)",
                area.name,
                s.id,
                c.miou(),
                auc,
                rmse,
                t0.elapsed().as_secs_f64()
            );
            res.push((score, c.miou(), rmse, auc, m));
        }
        let (b_score, b_miou, b_rmse, b_auc, _) = res.pop().context("two models")?;
        let (r_score, r_miou, r_rmse, r_auc, m) = res.pop().context("two models")?;
        let trained_on_it = train_ref == (area.name.as_str(), s.id.as_str());
        rows.push(PredictionRow {
            experiment: experiment.into(),
            site: area.name.clone(),
            session: s.id.clone(),
            trained_on_it,
            points: m.scores.len(),
            baseline_miou: b_miou,
            baseline_rmse: b_rmse,
            baseline_auc: b_auc,
            lts_net_miou: r_miou,
            lts_net_rmse: r_rmse,
            lts_net_auc: r_auc,
        });
        maps.push(MapScores {
            site: area.name.clone(),
            session: s.id.clone(),
            xyz: map.xyz,
            label: labels,
            truth: m.truth_per_point,
            lts_net: r_score,
            baseline: b_score,
            lts_net_miou: r_miou,
            trained_on_it,
        });
    }
    Ok((rows, maps))
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

#[allow(clippy::too_many_arguments)] // the report's parts, each used once
fn write_report(
    out: &Path,
    quick: bool,
    cfg: &ModelConfig,
    label_rows: &[LabelRow],
    label_curves: &[(String, RocCurve)],
    pred_rows: &[PredictionRow],
    maps: &[MapScores],
    rrds: &[PathBuf],
    seconds: f64,
) -> anyhow::Result<PathBuf> {
    let fig = out.join("figures");
    std::fs::create_dir_all(&fig).with_context(|| fig.display().to_string())?;
    // ROC of the labels, one figure per area.
    for area in ["area1", "area2"] {
        let curves: Vec<(String, &RocCurve)> = label_curves
            .iter()
            .filter(|(n, _)| n.starts_with(area))
            .map(|(n, c)| (n.clone(), c))
            .collect();
        if !curves.is_empty() {
            lts_report::roc_figure(
                &fig.join(format!("roc_labels_{area}.png")),
                &format!("Labels against truth, {area}"),
                &curves,
            )?;
        }
    }
    // ROC of the predictions of Exp. 1 on area 2, pooled, against the labels' own.
    fn label_of(m: &MapScores) -> &[f32] {
        &m.label
    }
    fn lts_net_of(m: &MapScores) -> &[f32] {
        &m.lts_net
    }
    fn baseline_of(m: &MapScores) -> &[f32] {
        &m.baseline
    }
    type Pick = fn(&MapScores) -> &[f32];
    let picks: [(&str, Pick); 3] = [
        ("labels", label_of),
        ("LTS-NET", lts_net_of),
        ("baseline", baseline_of),
    ];
    let area2: Vec<&MapScores> = maps
        .iter()
        .filter(|m| m.site == "area2" && !m.trained_on_it)
        .collect();
    let mut curves = Vec::new();
    let mut hists: Vec<(String, Vec<f32>)> = Vec::new();
    for (name, f) in picks {
        let (mut sc, mut t) = (Vec::new(), Vec::new());
        for m in &area2 {
            for (v, tr) in f(m).iter().zip(&m.truth) {
                if tr.is_finite() {
                    sc.push(*v);
                    t.push(*tr >= 0.5);
                }
            }
        }
        if let Ok(c) = RocCurve::new(&sc, &t) {
            curves.push((name.to_string(), c));
        }
        hists.push((
            name.to_string(),
            area2.iter().flat_map(|m| f(m).iter().copied()).collect(),
        ));
    }
    let refs: Vec<(String, &RocCurve)> = curves.iter().map(|(n, c)| (n.clone(), c)).collect();
    lts_report::roc_figure(
        &fig.join("roc_predictions_area2.png"),
        "Area 2 (never trained on): scores against truth",
        &refs,
    )?;
    let series: Vec<(String, &[f32])> = hists
        .iter()
        .map(|(n, v)| (n.clone(), v.as_slice()))
        .collect();
    lts_report::histogram_figure(
        &fig.join("histogram_area2.png"),
        "Area 2: labels and predictions",
        &series,
        40,
    )?;
    // Top-down maps of the best and the worst map (by LTS-NET mIoU, not trained on).
    let test: Vec<&MapScores> = maps.iter().filter(|m| !m.trained_on_it).collect();
    let best = test
        .iter()
        .max_by(|a, b| a.lts_net_miou.total_cmp(&b.lts_net_miou));
    let worst = test
        .iter()
        .min_by(|a, b| a.lts_net_miou.total_cmp(&b.lts_net_miou));
    let mut topdowns = Vec::new();
    for (tag, m) in [("best", best), ("worst", worst)] {
        let Some(m) = m else { continue };
        let path = fig.join(format!("topdown_{tag}.png"));
        lts_report::topdown_figure(
            &path,
            &format!(
                "{} map: {}/{} (LTS-NET mIoU {:.3})",
                tag, m.site, m.session, m.lts_net_miou
            ),
            &[
                ("truth".to_string(), m.xyz.as_slice(), m.truth.as_slice()),
                ("label".to_string(), m.xyz.as_slice(), m.label.as_slice()),
                (
                    "LTS-NET".to_string(),
                    m.xyz.as_slice(),
                    m.lts_net.as_slice(),
                ),
                (
                    "baseline".to_string(),
                    m.xyz.as_slice(),
                    m.baseline.as_slice(),
                ),
            ],
            Colormap::Stability,
        )?;
        topdowns.push((tag, path));
    }

    let mut md = String::from("# lts demo report\n\n");
    md.push_str(&format!(
        "Two simulated areas, five sessions each, one month apart ({}); recordings in `area1/` and `area2/`, the lake in `lake/`. \
         Networks: the `tiny` configuration ({} points per {} m submap, {} epochs), trained on area1/s00 only; \
         the threshold of each is its G-mean-optimal one on its training map. Finished in {:.0} s.\n\n",
        if quick { "--quick" } else { "default size" },
        cfg.submap.points,
        cfg.submap.size_m,
        cfg.train.epochs,
        seconds
    ));
    md.push_str("## Table 1: automatic labels against the simulator's truth\n\n");
    let mut t1 = MarkdownTable::new(&[
        "area",
        "session",
        "points",
        "unmatched",
        "ROC AUC",
        "G-mean threshold",
        "mIoU at it",
        "registration error",
    ]);
    for r in label_rows {
        t1.push(vec![
            r.site.clone(),
            r.session.clone(),
            r.points.to_string(),
            r.unmatched.to_string(),
            format!("{:.4}", r.roc_auc),
            fmt3(r.gmean_threshold),
            fmt3(r.miou),
            format!(
                "{:.1} mm, {:.3} deg",
                1e3 * r.registration_error_m,
                r.registration_error_deg
            ),
        ]);
    }
    md.push_str(&t1.to_markdown());
    md.push_str("\nPaper (NCLT): ROC AUC 0.988 to 0.999.\n\n![ROC of the labels, area 1](figures/roc_labels_area1.png)\n\n");
    md.push_str("## Table 2: predictions against the truth (mIoU) and the labels (RMSE)\n\n");
    let mut t2 = MarkdownTable::new(&[
        "experiment",
        "map",
        "points",
        "baseline mIoU",
        "LTS-NET mIoU",
        "baseline RMSE",
        "LTS-NET RMSE",
        "LTS-NET AUC",
    ]);
    for r in pred_rows {
        t2.push(vec![
            r.experiment.clone(),
            format!(
                "{}/{}{}",
                r.site,
                r.session,
                if r.trained_on_it { " (train)" } else { "" }
            ),
            r.points.to_string(),
            fmt3(r.baseline_miou),
            fmt3(r.lts_net_miou),
            fmt3(r.baseline_rmse),
            fmt3(r.lts_net_rmse),
            fmt3(r.lts_net_auc),
        ]);
    }
    md.push_str(&t2.to_markdown());
    md.push_str("\nPaper: LTS-NET mIoU 0.73 to 0.98 within an area, 0.65 to 0.82 across areas; the regression beats the classifier across areas.\n\n");
    md.push_str("![ROC of the predictions on area 2](figures/roc_predictions_area2.png)\n\n![Histograms](figures/histogram_area2.png)\n\n");
    for (tag, p) in &topdowns {
        md.push_str(&format!(
            "![{tag} map](figures/{})\n\n",
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        ));
    }
    md.push_str("## Rerun recordings\n\n");
    for r in rrds {
        md.push_str(&format!(
            "- `{}`: open with `rerun {}`\n",
            r.display(),
            r.display()
        ));
    }
    let report = out.join("report.md");
    lts_core::atomic::write_bytes_atomic(&report, md.as_bytes())
        .with_context(|| report.display().to_string())?;
    let json = out.join("report.json");
    let body = serde_json::json!({
        "labels": label_rows,
        "predictions": pred_rows,
        "config": cfg,
        "seconds": seconds,
    });
    lts_core::atomic::write_bytes_atomic(&json, serde_json::to_string_pretty(&body)?.as_bytes())
        .with_context(|| json.display().to_string())?;
    Ok(report)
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
    let areas = [
        build_area(ctx, &lake, "area1", &area1, &a.out)?,
        build_area(ctx, &lake, "area2", &area2, &a.out)?,
    ];
    let mut label_table = Vec::new();
    let mut label_curves = Vec::new();
    for area in &areas {
        let (rows, curves) = label_rows(&lake, area)?;
        for (r, c) in rows.iter().zip(curves) {
            label_curves.push((format!("{}/{}", r.site, r.session), c));
        }
        label_table.extend(rows);
    }

    // The `tiny` network: Candle's CPU backward is slow (see `lts bench model`), and the demo
    // must finish in minutes on 2 cores; `lts train --config small|paper` trains the larger ones.
    let mut cfg = ModelConfig::tiny();
    cfg.train.epochs = a.epochs.unwrap_or(if a.quick { 12 } else { 30 });
    // With --quick, two maps of each area are scored (the network's CPU inference is slow).
    let limit = if a.quick { Some(2) } else { None };
    let models_dir = a.out.join("models");
    let mut pred_rows = Vec::new();
    let mut maps = Vec::new();
    let exps: Vec<(&str, usize)> = if a.exp2 || !a.quick {
        vec![("exp1", 0), ("exp2", 1)]
    } else {
        vec![("exp1", 0)]
    };
    for (exp, train_area) in exps {
        let tr = &areas[train_area];
        let s0 = SessionId::new(&tr.manifest.sessions[0].id)?;
        let train_map = lts_model::dataset::load_session(&lake, &tr.site, &s0, true)?;
        let models = train_pair(ctx, &cfg, &train_map, &models_dir.join(exp))?;
        for area in &areas {
            let (rows, m) = predict_area(
                &lake,
                area,
                exp,
                (tr.name.as_str(), s0.as_str()),
                &models,
                limit,
            )?;
            pred_rows.extend(rows);
            if exp == "exp1" {
                maps.extend(m);
            }
        }
    }

    let mut rrds = Vec::new();
    for area in &areas {
        let path = a.out.join(format!("{}.rrd", area.name));
        lts_viz::view_site(
            &lake,
            &area.site,
            &lts_viz::LoadOptions::default(),
            &lts_viz::LogOptions::default(),
            &lts_viz::Target::Save(path.clone()),
        )?;
        rrds.push(path);
    }
    let seconds = start.elapsed().as_secs_f64();
    let report = write_report(
        &a.out,
        a.quick,
        &cfg,
        &label_table,
        &label_curves,
        &pred_rows,
        &maps,
        &rrds,
        seconds,
    )?;

    let label_mean = |site: &str| {
        mean(
            label_table
                .iter()
                .filter(|r| r.site == site)
                .map(|r| r.roc_auc),
        )
    };
    println!(
        "labels: mean ROC AUC {:.4} on area1, {:.4} on area2 (per session in the report)",
        label_mean("area1"),
        label_mean("area2")
    );
    for exp in ["exp1", "exp2"] {
        let rows: Vec<&PredictionRow> = pred_rows
            .iter()
            .filter(|r| r.experiment == exp && !r.trained_on_it)
            .collect();
        if rows.is_empty() {
            continue;
        }
        let (train_site, other) = if exp == "exp1" {
            ("area1", "area2")
        } else {
            ("area2", "area1")
        };
        let within = |f: &dyn Fn(&PredictionRow) -> f64, site: &str| {
            mean(rows.iter().filter(|r| r.site == site).map(|r| f(r)))
        };
        println!(
            "{exp} (trained on {train_site}/s00): LTS-NET mIoU {:.3} within {train_site}, {:.3} on {other}; baseline {:.3} / {:.3}",
            within(&|r| r.lts_net_miou, train_site),
            within(&|r| r.lts_net_miou, other),
            within(&|r| r.baseline_miou, train_site),
            within(&|r| r.baseline_miou, other),
        );
    }
    println!(
        "report: {} ({})",
        report.display(),
        a.out.join("report.json").display()
    );
    for r in &rrds {
        println!("rerun: {}  (rerun {})", r.display(), r.display());
    }
    println!(
        "lake: {}   models: {}",
        lake_dir.display(),
        models_dir.display()
    );
    println!("done in {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
