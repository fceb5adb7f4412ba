//! `lts verify`.

use anyhow::Context as _;
use lts_core::SiteId;

use crate::cli::VerifyArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: VerifyArgs) -> anyhow::Result<()> {
    let site = a
        .site
        .as_deref()
        .map(SiteId::new)
        .transpose()
        .context("--site")?;
    let lake = ctx.open_lake()?;
    let rep = lake.verify(site.as_ref(), !a.no_sources)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        for p in &rep.problems {
            println!("PROBLEM {p}");
        }
        for n in &rep.notes {
            println!("note    {n}");
        }
        println!(
            "checked {} data files ({} rows) and {} source recordings: {} problems",
            rep.files,
            rep.rows,
            rep.sources_checked,
            rep.problems.len()
        );
    }
    if !rep.problems.is_empty() {
        anyhow::bail!(
            "{}: {} problems found (first: {})",
            lake.root(),
            rep.problems.len(),
            rep.problems[0]
        );
    }
    Ok(())
}
