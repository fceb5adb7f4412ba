//! Each stage of lts as a typed plan and a function that carries it out and returns what it did.
//!
//! The `lts` commands turn their arguments into these plans; `lts run` and the paper's protocol
//! build the same plans from a pipeline file. Nothing here parses arguments or prints: progress
//! goes to a [`lts_core::Progress`], results come back as reports.

pub mod check;
pub mod eval;
pub mod export;
pub mod history;
pub mod ingest;
pub mod label;
pub mod map;
pub mod predict;
pub mod prep;
pub mod register;
pub mod simulate;
pub mod train;
pub mod verify;
pub mod view;
