//! `lts demo`: the whole method on simulated areas, end to end: simulate, ingest, prepare,
//! register, label, train LTS-NET and the classifier baseline on session 0 of area 1, predict
//! other maps, evaluate labels and predictions against the simulator's truth, and write the
//! report (tables, figures, JSON) and Rerun recordings. The steps are [`lts_pipeline::protocol`]'s,
//! which `lts run` runs from a pipeline file (`pipelines/paper.toml`).

use std::time::Instant;

use anyhow::Context as _;
use lts_lake::Lake;
use lts_model::ModelConfig;
use lts_sim::SimConfig;

use lts_pipeline::protocol::{AreaSpec, ExperimentSpec, Protocol, run_protocol};

use crate::cli::DemoArgs;
use crate::commands::Context;
use crate::progress::Bar;

/// The demo's protocol: area 1 (the large lot; the small one with `--quick`) and area 2 (another
/// seed, small); the `demo` network (the `tiny` widths on 1024 points per submap), because
/// Candle's CPU backward is slow (see `lts bench model`) and the demo must finish in minutes on
/// 2 cores.
fn demo_protocol(a: &DemoArgs) -> Protocol {
    let mut area1 = if a.quick {
        SimConfig::small()
    } else {
        SimConfig::default()
    };
    area1.seed = 1;
    let mut area2 = SimConfig::small();
    area2.seed = 2;
    let mut model = ModelConfig::demo();
    if let Some(e) = a.epochs {
        model.train.epochs = e;
    }
    let exp = |name: &str, area: &str| ExperimentSpec {
        name: name.into(),
        area: area.into(),
        session: "s00".into(),
    };
    let mut experiments = vec![exp("exp1", "area1")];
    if a.exp2 || !a.quick {
        experiments.push(exp("exp2", "area2"));
    }
    Protocol {
        out: a.out.clone(),
        areas: vec![
            AreaSpec {
                name: "area1".into(),
                sim: area1,
            },
            AreaSpec {
                name: "area2".into(),
                sim: area2,
            },
        ],
        experiments,
        model,
        model_name: "demo".into(),
        maps_per_area: None,
        title: format!("lts demo report{}", if a.quick { " (--quick)" } else { "" }),
    }
}

pub fn run(ctx: &Context, a: DemoArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    std::fs::create_dir_all(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
    let lake_dir = a.out.join("lake");
    let lake = Lake::open(&lake_dir.display().to_string())?;
    let proto = demo_protocol(&a);
    let run = run_protocol(&lake, &proto, &Bar::new(ctx.quiet))?;
    for line in run.summary.headlines(&proto) {
        println!("{line}");
    }
    for r in &run.rrds {
        println!("rerun: {}  (rerun {})", r.display(), r.display());
    }
    println!(
        "lake: {}   models: {}",
        lake_dir.display(),
        a.out.join("models").display()
    );
    println!("done in {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
