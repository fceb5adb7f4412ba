//! `lts sessions`.

use anyhow::Context as _;
use lts_core::SiteId;

use crate::cli::SessionsArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: SessionsArgs) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let site = a
        .site
        .as_deref()
        .map(SiteId::new)
        .transpose()
        .context("--site")?;
    let lake = ctx.open_lake()?;
    let rows = lake.sessions(site.as_ref())?;
    if a.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&rows)?)?;
        return Ok(());
    }
    if rows.is_empty() {
        writeln!(out, "no sessions in {}", lake.root())?;
        return Ok(());
    }
    writeln!(
        out,
        "{:<16} {:<16} {:<20} {:>10} {:>6}  stages",
        "site", "session", "recorded_at", "points", "scans"
    )?;
    for r in rows {
        // Pipeline order first, then anything else recorded.
        const ORDER: [&str; 5] = ["prep", "register", "label", "train", "predict"];
        let stages: Vec<&str> = std::iter::once("ingest")
            .chain(ORDER.iter().copied().filter(|s| r.stages.contains_key(*s)))
            .chain(
                r.stages
                    .keys()
                    .map(String::as_str)
                    .filter(|k| !ORDER.contains(k)),
            )
            .collect();
        writeln!(
            out,
            "{:<16} {:<16} {:<20} {:>10} {:>6}  {}",
            r.site.as_str(),
            r.session.as_str(),
            r.recorded_at.format("%Y-%m-%dT%H:%M:%SZ"),
            r.num_points,
            r.num_scans,
            stages.join(",")
        )?;
    }
    Ok(())
}
