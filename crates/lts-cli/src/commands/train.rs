//! `lts train`: LTS-NET (or the classifier baseline) on the labelled sessions of the lake.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_model::ModelConfig;
use lts_pipeline::plans::train::{TrainPlan, parse_map_ref, train};

use crate::cli::TrainArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: TrainArgs) -> anyhow::Result<()> {
    let mut config =
        ModelConfig::load(&a.config).with_context(|| format!("--config {}", a.config))?;
    if let Some(e) = a.epochs {
        config.train.epochs = e;
    }
    let plan = TrainPlan {
        sites: a
            .site
            .iter()
            .map(|s| SiteId::new(s).context("--site"))
            .collect::<anyhow::Result<_>>()?,
        sessions: a.sessions.clone(),
        validate: a
            .validate
            .iter()
            .map(|s| parse_map_ref(s).context("--validate"))
            .collect::<anyhow::Result<_>>()?,
        out: a.out.clone(),
        kind: a.kind,
        config,
        resume: a.resume,
        validate_every: a.validate_every,
    };
    let rep = train(&ctx.open_lake()?, &plan, &Bar::new(ctx.quiet))?;
    let info = &rep.info;
    println!(
        "trained {} for {} epochs ({:.0} s, {} parameters): best epoch {}, training AUC {:.4}, RMSE {:.4}, threshold {:.3}",
        info.kind,
        info.epochs,
        info.train_seconds,
        info.parameters,
        info.best_epoch,
        info.train_auc.unwrap_or(f64::NAN),
        info.train_rmse.unwrap_or(f64::NAN),
        info.threshold
    );
    println!("model: {}", a.out.display());
    Ok(())
}
