//! One module per subcommand; [`run`] dispatches.

mod bench;
mod demo;
mod ingest;
mod sessions;
mod simulate;
mod vacuum;

use crate::cli::{Cli, Command};

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    let ctx = Context {
        lake: cli.lake,
        quiet: cli.quiet,
    };
    match cli.command {
        Command::Simulate(a) => simulate::run(&ctx, a),
        Command::Ingest(a) => ingest::run(&ctx, a),
        Command::Sessions(a) => sessions::run(&ctx, a),
        Command::Vacuum(a) => vacuum::run(&ctx, a),
        Command::Demo(a) => demo::run(&ctx, a),
        Command::Bench(a) => bench::run(&ctx, a),
    }
}

/// What every command may need from the global flags.
pub struct Context {
    /// Lake location.
    pub lake: String,
    /// No progress output.
    pub quiet: bool,
}

impl Context {
    /// Opens the lake named by `--lake`.
    pub fn open_lake(&self) -> anyhow::Result<lts_lake::Lake> {
        Ok(lts_lake::Lake::open(&self.lake)?)
    }
}
