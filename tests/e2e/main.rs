//! The end-to-end tests of lts: one test binary (`cargo test -p lts-cli --test e2e`), one module
//! per area, run against the `lts` binary of this build ([`util::Env`]). One binary links the
//! dependency tree once instead of once per file; a module's tests are `MODULE::TEST`, so
//! `cargo test -p lts-cli --test e2e kill::` runs the crash-safety tests alone.
//!
//! The modules that need a feature of lts-cli are compiled only with it: `s3` (the lake on
//! object storage), `sql` (SQL over the lake), `ballista` (with `s3`: distributed SQL). `layers`
//! checks the workspace's crate layering (see `ARCHITECTURE.md`).

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

mod util;

#[cfg(all(feature = "ballista", feature = "s3"))]
mod ballista;
mod bench;
mod check;
mod history;
mod ingest_errors;
mod ingest_real;
mod integrity;
mod jobs;
mod kill;
mod labels_real;
mod lake_interop;
mod layers;
mod map;
mod model;
mod pipeline;
mod protocol;
#[cfg(feature = "s3")]
mod s3;
mod simulate;
#[cfg(feature = "sql")]
mod sql;
mod stages;
mod view;
