//! `lts run PIPELINE.toml`.

use crate::cli::RunArgs;
use crate::commands::Context;
use crate::pipeline::RunOptions;

pub fn run(ctx: &Context, a: RunArgs) -> anyhow::Result<()> {
    crate::pipeline::run(
        ctx,
        &a.pipeline,
        RunOptions {
            force: a.force,
            dry_run: a.dry_run,
        },
    )
}
