//! Ingest: the recordings of one session into the lake.

use std::path::PathBuf;

use lts_core::Progress;
use lts_ingest::{IngestOptions, IngestSummary};
use lts_lake::Lake;

/// The recordings of one session and how to store them.
#[derive(Debug, Clone)]
pub struct IngestPlan {
    /// Site, session, topics, poses, voxel size, replacement.
    pub options: IngestOptions,
    /// The recording files: MCAP, PCD, PLY or KITTI scans.
    pub files: Vec<PathBuf>,
}

/// What an ingest did.
pub type IngestReport = IngestSummary;

/// Reads the plan's files into a session of `lake` (one commit).
pub fn ingest(
    lake: &Lake,
    plan: &IngestPlan,
    progress: &dyn Progress,
) -> anyhow::Result<IngestReport> {
    let result = lts_ingest::ingest(lake, &plan.files, &plan.options, progress);
    progress.finish();
    Ok(result?)
}
