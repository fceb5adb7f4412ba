//! lts as a library: the layer between the stage crates and the command line.
//!
//! - [`plans`]: each stage as a typed plan and a function that carries it out and returns what
//!   it did ([`plans::ingest::ingest`], [`plans::train::train`], ...). The `lts` commands build
//!   these plans from their arguments; nothing here parses arguments or prints.
//! - [`spec`]: pipeline files (`lts run FILE.toml`), their TOML model and its resolution.
//! - [`run`]: the pipeline runner, one [`run::Stage`] per file under `run/`, done like a build
//!   tool (a stage runs only when its inputs changed); [`state`] keeps what each stage last saw.
//! - [`protocol`]: the paper's protocol on simulated areas (`lts demo`, `[protocol]` pipelines)
//!   and its report.
//!
//! Progress goes to a [`lts_core::Progress`]; lines a run prints go to the writer it is given.

pub mod plans;
pub mod protocol;
pub mod run;
pub mod spec;
pub mod state;

pub use run::{RunOptions, RunSummary, Runner, Stage, run_file};
pub use spec::Pipeline;
