//! Pipeline files and `lts run`: a site, its recordings and the stages to run on them, done
//! like a build tool: each stage runs only when what it depends on changed since it last ran.
//!
//! [`spec`] is the TOML model, [`state`] the run state kept in the lake, [`stages`] each stage's
//! fingerprint and run function. The format is described in `pipelines/README.md`.

/// `println!` that returns the error: a closed pipe (`lts run ... | head`) ends the run with
/// the usual quiet exit instead of a panic.
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout(), $($t)*)
    }};
}

pub mod spec;
pub mod stages;
pub mod state;

use std::time::Instant;

use crate::commands::Context;
pub use spec::Pipeline;
pub use stages::{RunOptions, Runner};

/// Loads `path` and runs its stages; prints one line per stage (what it did, or why not).
pub fn run(ctx: &Context, path: &std::path::Path, opts: RunOptions) -> anyhow::Result<()> {
    let started = Instant::now();
    let p = Pipeline::load(path)?;
    let mut runner = Runner::new(ctx, &p, opts)?;
    let sites = match &p.protocol {
        Some(proto) => {
            let names: Vec<&str> = proto.areas.iter().map(|a| a.name.as_str()).collect();
            format!("protocol on {}", names.join(", "))
        }
        None => format!("site {}", p.site),
    };
    out!(
        "pipeline {} ({}): {sites}, lake {}, state {}{}",
        p.name,
        p.path.display(),
        runner.lake_location(),
        runner.state_path().display(),
        if opts.force {
            " (ignored: --force)"
        } else {
            ""
        }
    )?;
    runner.run_all()?;
    let ran = runner.outcomes.iter().filter(|o| o.ran).count();
    let skipped = runner.outcomes.len() - ran;
    if opts.dry_run {
        out!(
            "pipeline {}: {ran} stages would run, {skipped} are up to date (dry run: nothing done)",
            p.name
        )?;
    } else {
        let names: Vec<&str> = runner
            .outcomes
            .iter()
            .filter(|o| o.ran)
            .map(|o| o.stage.as_str())
            .collect();
        out!(
            "pipeline {}: {ran} stages ran, {skipped} skipped in {:.1} s{}",
            p.name,
            started.elapsed().as_secs_f64(),
            if names.is_empty() {
                String::new()
            } else {
                format!(" (ran: {})", names.join(", "))
            }
        )?;
    }
    Ok(())
}
