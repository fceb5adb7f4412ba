//! `lts label`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_pipeline::plans::label::{LabelPlan, describe_decay, label, resolve_params, summary};

use crate::cli::LabelArgs;
use crate::commands::Context;
use crate::progress::Bar;

/// Refuses a `--lambda` that is not finite and positive, naming the flag (a decay chosen from
/// the data is checked where it is chosen).
pub(crate) fn check_lambda(lambda: Option<f32>) -> anyhow::Result<()> {
    if let Some(l) = lambda {
        lts_label::decay::params_for_lambda(l)
            .validate()
            .context("--lambda")?;
    }
    Ok(())
}

pub fn run(ctx: &Context, a: LabelArgs) -> anyhow::Result<()> {
    let site = SiteId::new(&a.site).context("--site")?;
    check_lambda(a.lambda)?;
    let lake = ctx.open_lake()?;
    let (params, decay) = resolve_params(&lake, &site, a.lambda)?;
    let plan = LabelPlan {
        site,
        params,
        decay,
        full: a.full,
        tiles: lts_label::tiled::TileOptions {
            tile_size_m: a.tile_size,
            ..Default::default()
        },
    };
    let rep = label(&lake, &plan, &Bar::new(ctx.quiet))?;
    for (s, n) in rep.sessions.iter().zip(&rep.points) {
        println!("{}/{s}: {n} points labelled", plan.site);
    }
    let decay = describe_decay(plan.params.lambda, &plan.decay);
    println!("{}", summary(&rep, &decay, Some(rep.seconds)));
    Ok(())
}
