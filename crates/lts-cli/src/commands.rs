//! One module per subcommand; [`run`] dispatches.

mod bench;
mod bench_archive;
mod bench_map;
mod bench_shards;
mod check;
mod demo;
mod eval;
mod export;
mod history;
mod ingest;
mod jobs;
mod label;
mod map;
mod predict;
mod prep;
mod run;
mod sessions;
mod simulate;
mod sql;
mod train;
mod vacuum;
mod verify;
mod view;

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
        Command::Prep(a) => prep::run_prep(&ctx, a),
        Command::Register(a) => prep::run_register(&ctx, a),
        Command::Label(a) => label::run(&ctx, a),
        Command::Train(a) => train::run(&ctx, a),
        Command::Predict(a) => predict::run(&ctx, a),
        Command::Map(a) => map::run(&ctx, a),
        Command::Export(a) => export::run(&ctx, a),
        Command::Eval(a) => eval::run(&ctx, a),
        Command::History(a) => history::run(&ctx, a),
        Command::Sql(a) => sql::run(&ctx, a),
        Command::View(a) => view::run(&ctx, a),
        Command::Check(a) => check::run(&ctx, a),
        Command::Verify(a) => verify::run(&ctx, a),
        Command::Vacuum(a) => vacuum::run(&ctx, a),
        Command::Run(a) => run::run(&ctx, a),
        Command::Demo(a) => demo::run(&ctx, a),
        Command::Bench(a) => bench::run(&ctx, a),
        Command::Plan(a) => jobs::plan(&ctx, a),
        Command::Task(a) => jobs::task(&ctx, a),
        Command::Commit(a) => jobs::commit(&ctx, a),
    }
}

/// What every command may need from the global flags.
pub struct Context {
    /// Lake location.
    pub lake: String,
    /// No progress output.
    pub quiet: bool,
}

/// An optional session flag (`--session`, `--reference`) as an id; the error names the flag.
pub fn session_flag(
    value: Option<&str>,
    flag: &'static str,
) -> anyhow::Result<Option<lts_core::SessionId>> {
    use anyhow::Context as _;
    value
        .map(lts_core::SessionId::new)
        .transpose()
        .context(flag)
}

impl Context {
    /// Opens the lake named by `--lake`.
    pub fn open_lake(&self) -> anyhow::Result<lts_lake::Lake> {
        Ok(lts_lake::Lake::open(&self.lake)?)
    }
}
