//! `lts map`.

use anyhow::Context as _;
use lts_core::{ModelId, SiteId};
use lts_map::{MapParams, MapSource};
use lts_pipeline::plans::map::{MapPlan, map, summary};

use crate::cli::MapArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: MapArgs) -> anyhow::Result<()> {
    let source = match a.model_id.as_deref() {
        None => MapSource::Labels,
        Some(m) => MapSource::Predictions(ModelId::new(m).context("--model-id")?),
    };
    let plan = MapPlan {
        site: SiteId::new(&a.site).context("--site")?,
        source,
        params: MapParams {
            voxel_m: a.voxel,
            stable_below: a.threshold,
            min_sessions: a.min_sessions,
        },
        force: a.force,
    };
    plan.params.validate().context("lts map")?;
    let rep = map(&ctx.open_lake()?, &plan, &Bar::new(ctx.quiet))?;
    println!("{}", summary(&plan.site, &rep));
    Ok(())
}
