//! `lts label`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_pipeline::plans::label::{LabelPlan, label, label_params, summary};

use crate::cli::LabelArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: LabelArgs) -> anyhow::Result<()> {
    let plan = LabelPlan {
        site: SiteId::new(&a.site).context("--site")?,
        params: label_params(a.lambda),
        full: a.full,
        tiles: lts_label::tiled::TileOptions {
            tile_size_m: a.tile_size,
        },
    };
    plan.params.validate().context("--lambda")?;
    let rep = label(&ctx.open_lake()?, &plan, &Bar::new(ctx.quiet))?;
    for (s, n) in rep.sessions.iter().zip(&rep.points) {
        println!("{}/{s}: {n} points labelled", plan.site);
    }
    println!("{}", summary(&rep, plan.params.lambda, Some(rep.seconds)));
    Ok(())
}
