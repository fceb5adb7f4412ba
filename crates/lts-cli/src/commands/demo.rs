//! `lts demo`: the method end to end on simulated areas, as far as the stages exist.

use std::time::Instant;

use anyhow::Context as _;
use lts_sim::{OutputFormat, SimConfig};

use crate::cli::{DemoArgs, IngestArgs};
use crate::commands::{Context, ingest, simulate};

pub fn run(ctx: &Context, a: DemoArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let lake_dir = a.out.join("lake");
    let lake_ctx = Context {
        lake: lake_dir.display().to_string(),
        quiet: ctx.quiet,
    };
    // Area 1 (the large one, small with --quick) and area 2 (another seed, the small size).
    let mut area1 = if a.quick {
        SimConfig::small()
    } else {
        SimConfig::default()
    };
    area1.seed = 1;
    let mut area2 = SimConfig::small();
    area2.seed = 2;
    for (name, config) in [("area1", &area1), ("area2", &area2)] {
        let dir = a.out.join(name);
        eprintln!(
            "simulating {name} ({} x {} m, {} sessions)",
            config.width_m, config.length_m, config.sessions
        );
        let manifest = simulate::simulate(ctx, config, &dir, OutputFormat::Mcap)?;
        let lake = lake_ctx.open_lake()?;
        for s in &manifest.sessions {
            let session = lts_core::SessionId::new(&s.id)?;
            let site = lts_core::SiteId::new(name)?;
            let replace = lake.session(&site, &session)?.is_some();
            let args = IngestArgs {
                site: name.into(),
                session: s.id.clone(),
                recorded_at: Some(s.recorded_at.clone()),
                cloud_topic: None,
                pose_topic: None,
                poses: None,
                voxel: Some(0.1),
                replace,
                json: false,
                files: vec![dir.join(&s.recording)],
            };
            let sum = ingest::ingest(&lake_ctx, &args)
                .with_context(|| format!("ingesting {}", dir.join(&s.recording).display()))?;
            eprintln!(
                "ingested {name}/{}: {} points ({} read, 0.1 m voxels) from {} scans",
                s.id, sum.points, sum.input_points, sum.scans
            );
        }
    }
    let lake = lake_ctx.open_lake()?;
    let rows = lake.sessions(None)?;
    println!("lake {} holds {} sessions:", lake_dir.display(), rows.len());
    for r in &rows {
        println!(
            "  {}/{}  {}  {} points",
            r.site,
            r.session,
            r.recorded_at.format("%Y-%m-%d"),
            r.num_points
        );
    }
    println!(
        "recordings and truth in {}, pictures {} and {}",
        a.out.display(),
        a.out.join("area1/site.png").display(),
        a.out.join("area1/sessions_0_1.png").display()
    );
    println!("done in {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
