//! `lts run PIPELINE.toml`.

use lts_pipeline::{RunOptions, run_file};

use crate::cli::RunArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: RunArgs) -> anyhow::Result<()> {
    let opts = RunOptions {
        force: a.force,
        dry_run: a.dry_run,
    };
    let bar = Bar::new(ctx.quiet);
    run_file(
        &ctx.lake,
        &a.pipeline,
        opts,
        &mut std::io::stdout().lock(),
        &bar,
    )?;
    Ok(())
}
