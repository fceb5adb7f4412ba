//! `lts export`.

use anyhow::Context as _;
use lts_core::{ModelId, SessionId, SiteId};
use lts_pipeline::plans::export::{ExportPlan, export};

use crate::cli::ExportArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: ExportArgs) -> anyhow::Result<()> {
    let plan = ExportPlan {
        site: SiteId::new(&a.site).context("--site")?,
        session: SessionId::new(&a.session).context("--session")?,
        out: a.out.clone(),
        frame: a.frame,
        what: a.what,
        stable_only: a.stable_only,
        threshold: a.threshold,
        model_id: a
            .model_id
            .as_deref()
            .map(ModelId::new)
            .transpose()
            .context("--model-id")?,
    };
    let rep = export(&ctx.open_lake()?, &plan)?;
    println!(
        "wrote {} points of {}/{} to {}",
        rep.points,
        plan.site,
        plan.session,
        rep.out.display()
    );
    Ok(())
}
