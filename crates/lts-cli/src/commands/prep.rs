//! `lts prep` and `lts register`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_pipeline::plans::prep::{PrepPlan, prep, session_line};
use lts_pipeline::plans::register::{RegisterPlan, RegisterRun, register};

use crate::cli::{PrepArgs, RegisterArgs};
use crate::commands::{Context, session_flag};
use crate::progress::Bar;

/// A JSON parameter file, or the defaults.
pub(crate) fn read_config<T: for<'de> serde::Deserialize<'de> + Default>(
    path: Option<&std::path::Path>,
) -> anyhow::Result<T> {
    match path {
        None => Ok(T::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not a valid configuration", p.display()))
        }
    }
}

pub fn run_prep(ctx: &Context, a: PrepArgs) -> anyhow::Result<()> {
    let plan = PrepPlan {
        site: SiteId::new(&a.site).context("--site")?,
        session: session_flag(a.session.as_deref(), "--session")?,
        force: a.force,
        config: read_config(a.config.as_deref())?,
    };
    let run = prep(&ctx.open_lake()?, &plan, &Bar::new(ctx.quiet))?;
    for rep in &run.prepared {
        println!("{}", session_line(&plan.site, rep));
    }
    if run.up_to_date > 0 {
        println!(
            "{} sessions already prepared with these parameters (use --force to redo)",
            run.up_to_date
        );
    }
    Ok(())
}

pub fn run_register(ctx: &Context, a: RegisterArgs) -> anyhow::Result<()> {
    let plan = RegisterPlan {
        site: SiteId::new(&a.site).context("--site")?,
        reference: session_flag(a.reference.as_deref(), "--reference")?,
        config: {
            let mut c: lts_prep::stage::RegisterConfig = read_config(a.config.as_deref())?;
            c.trust_poses |= a.trust_poses;
            c
        },
        force: a.force,
    };
    let run = register(&ctx.open_lake()?, &plan)?;
    for r in &run.sessions {
        println!("{}", RegisterRun::line(&plan.site, r, true));
    }
    let failed = run.failed();
    if failed.is_empty() {
        return Ok(());
    }
    for r in run.sessions.iter().filter(|r| !r.stage.converged) {
        println!(
            "{}/{} not registered: {}",
            plan.site,
            r.session,
            r.stage.reason.as_deref().unwrap_or("no reason recorded")
        );
    }
    let registered = run.sessions.len() - failed.len();
    if registered < 2 {
        anyhow::bail!(
            "--site {}: no session could be registered to the reference ({} failed: {})",
            plan.site,
            failed.len(),
            failed.join(", ")
        );
    }
    println!(
        "{registered} of {} sessions registered; {} left out of the labels until registered: {}",
        run.sessions.len(),
        failed.len(),
        failed.join(", ")
    );
    Ok(())
}
