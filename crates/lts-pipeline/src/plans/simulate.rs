//! Simulate: a synthetic site recorded several times, with per-point truth.

use std::path::PathBuf;

use anyhow::Context as _;
use lts_core::Progress;
use lts_sim::{Manifest, OutputFormat, SimConfig};

/// What to simulate and where to write it.
#[derive(Debug, Clone)]
pub struct SimulatePlan {
    /// The simulator's configuration (seed and sessions included).
    pub config: SimConfig,
    /// The output folder (created).
    pub out: PathBuf,
    /// The recordings' format.
    pub format: OutputFormat,
}

/// Runs the simulator; returns its manifest (also written to the folder).
pub fn simulate(plan: &SimulatePlan, progress: &dyn Progress) -> anyhow::Result<Manifest> {
    std::fs::create_dir_all(&plan.out)
        .with_context(|| format!("{}: cannot create the folder", plan.out.display()))?;
    let manifest = lts_sim::simulate(&plan.config, &plan.out, plan.format, progress)
        .with_context(|| format!("simulating into {}", plan.out.display()));
    progress.finish();
    manifest
}
