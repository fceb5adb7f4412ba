//! `lts verify`.

use std::time::Instant;

use anyhow::Context as _;
use lts_core::SiteId;
use lts_lake::VerifyDepth;
use lts_pipeline::plans::verify::{VerifyPlan, verify};

use crate::cli::VerifyArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: VerifyArgs) -> anyhow::Result<()> {
    let site = a
        .site
        .as_deref()
        .map(SiteId::new)
        .transpose()
        .context("--site")?;
    let lake = ctx.open_lake()?;
    let plan = VerifyPlan {
        site,
        depth: if a.quick {
            VerifyDepth::Quick
        } else {
            VerifyDepth::Full
        },
        sources: !a.no_sources,
        repair: a.repair,
    };
    let start = Instant::now();
    let out = verify(&lake, &plan, &Bar::new(ctx.quiet || a.json))?;
    let seconds = start.elapsed().as_secs_f64();
    let rep = &out.report;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        for r in &out.repairs {
            let tag = if r.restored { "REPAIRED" } else { "CANNOT  " };
            println!("{tag} {}: {}", r.file.line(), r.how);
        }
        for p in &rep.problems {
            println!("PROBLEM {p}");
        }
        for n in &rep.notes {
            println!("note    {n}");
        }
        let how = match plan.depth {
            VerifyDepth::Quick => "present with their sizes".to_owned(),
            VerifyDepth::Full => format!(
                "{} with their SHA-256, {} unverifiable",
                rep.checksummed,
                rep.unverifiable.len()
            ),
        };
        println!(
            "checked {} data files ({} rows, {:.1} MB: {how}) and {} source recordings in {seconds:.1} s ({:.0} MB/s): {} problems",
            rep.files,
            rep.rows,
            rep.bytes as f64 / 1e6,
            rep.sources_checked,
            rep.bytes as f64 / 1e6 / seconds.max(1e-6),
            rep.problems.len()
        );
    }
    if !rep.problems.is_empty() {
        anyhow::bail!(
            "{}: {} problems found (first: {}){}",
            lake.root(),
            rep.problems.len(),
            rep.problems[0],
            if plan.repair || rep.damaged.is_empty() {
                ""
            } else {
                "; `lts verify --repair` rebuilds what the lake can"
            }
        );
    }
    Ok(())
}
