//! `lts export`.

use anyhow::Context as _;
use lts_core::{ModelId, SessionId, SiteId};
use lts_pipeline::plans::export::{ExportPlan, ExportWhat, export};

use crate::cli::ExportArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: ExportArgs) -> anyhow::Result<()> {
    let plan = ExportPlan {
        site: SiteId::new(&a.site).context("--site")?,
        session: a
            .session
            .as_deref()
            .map(SessionId::new)
            .transpose()
            .context("--session")?,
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
        layers: a.layer,
    };
    let rep = export(&ctx.open_lake()?, &plan)?;
    let of = match &plan.session {
        Some(s) if plan.what != ExportWhat::Map => format!("{}/{s}", plan.site),
        _ => format!("the map of {}", plan.site),
    };
    println!(
        "wrote {} points of {of} to {}",
        rep.points,
        rep.out.display()
    );
    Ok(())
}
