//! `lts history`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_lake::HistoryQuery;
use lts_pipeline::plans::history::{
    HistoryEngine, HistoryPlan, check_query, history, map_history, write_map_rows, write_rows,
};

use crate::cli::HistoryArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: HistoryArgs) -> anyhow::Result<()> {
    let bbox = match a.bbox.as_deref() {
        None => None,
        Some(&[x0, y0, x1, y1]) => Some([x0, y0, x1, y1]),
        Some(b) => anyhow::bail!("--bbox {b:?}: want XMIN,YMIN,XMAX,YMAX"),
    };
    let plan = HistoryPlan {
        site: SiteId::new(&a.site).context("--site")?,
        query: HistoryQuery {
            tile_m: a.tile_size,
            bbox,
            threshold: a.threshold,
        },
        engine: a.engine.clone(),
    };
    // The flag at fault first: "--tile-size ...", "--bbox ...".
    check_query(&plan.query).map_err(|e| anyhow::anyhow!("--{e}"))?;
    if a.what == "map" {
        if plan.engine != HistoryEngine::Native {
            anyhow::bail!(
                "--engine: the map's history is read natively (query the maps table with lts sql)"
            );
        }
        let rows = map_history(&ctx.open_lake()?, &plan.site, &plan.query)?;
        return write_map_rows(&rows, a.format, &mut std::io::stdout().lock());
    }
    let rows = history(&ctx.open_lake()?, &plan)?;
    write_rows(&rows, a.format, &mut std::io::stdout().lock())
}
