//! `lts label`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_pipeline::plans::label::{LabelPlan, label, label_params, summary};

use crate::cli::LabelArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: LabelArgs) -> anyhow::Result<()> {
    let plan = LabelPlan {
        site: SiteId::new(&a.site).context("--site")?,
        params: label_params(a.lambda),
        full: a.full,
    };
    plan.params.validate().context("--lambda")?;
    let rep = label(&ctx.open_lake()?, &plan)?;
    for (s, n) in rep.sessions.iter().zip(&rep.points) {
        println!("{}/{s}: {n} points labelled", plan.site);
    }
    println!("{}", summary(&rep, plan.params.lambda, Some(rep.seconds)));
    Ok(())
}
