//! Sharded jobs' files beside the tables: `LAKE/_lts/jobs/<job>/` holds a job's plan
//! (`plan.json`, with its `kind`), what its tasks need, one output file per task, and
//! `committed.json` once its results were published. The stages that shard (labels, prep) keep
//! their own plan formats; this module has what they share.

use std::path::{Path, PathBuf};

use lts_core::JobId;
use serde::{Deserialize, Serialize};

use crate::Lake;

/// Where jobs live, under the lake's folder.
pub const JOBS_DIR: &str = "_lts/jobs";
/// The plan of a job, inside its folder.
pub const PLAN_FILE: &str = "plan.json";
/// Written when the job's results were committed.
pub const COMMITTED_FILE: &str = "committed.json";

/// A job file that cannot be read or written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct JobFileError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub message: String,
}

impl JobFileError {
    /// An error about `path`.
    pub fn new(path: &Path, message: impl std::fmt::Display) -> Self {
        Self {
            path: path.display().to_string(),
            message: message.to_string(),
        }
    }
}

impl Lake {
    /// The folder of job `job`; an error for a lake that is not a folder.
    pub fn job_dir(&self, job: &JobId) -> Result<PathBuf, JobFileError> {
        match self.local_root() {
            Some(root) => Ok(root.join(JOBS_DIR).join(job.as_str())),
            None => Err(JobFileError {
                path: self.root().to_string(),
                message: format!(
                    "job {job}: sharded jobs need a lake folder (object storage is not built)"
                ),
            }),
        }
    }
}

/// Writes `v` as JSON to `path`, atomically (temporary file, fsync, rename), creating folders.
pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), JobFileError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| JobFileError::new(parent, e))?;
    }
    let text = serde_json::to_vec_pretty(v).map_err(|e| JobFileError::new(path, e))?;
    lts_core::atomic::write_bytes_atomic(path, &text).map_err(|e| JobFileError::new(path, e))
}

/// Reads JSON from `path`.
pub fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, JobFileError> {
    let bytes = std::fs::read(path).map_err(|e| JobFileError::new(path, e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| JobFileError::new(path, format!("not readable: {e}")))
}

/// The `kind` of the plan in `dir` (`label`, `prep`), or why there is none.
pub fn plan_kind(dir: &Path) -> Result<String, JobFileError> {
    let path = dir.join(PLAN_FILE);
    if !path.is_file() {
        return Err(JobFileError::new(
            &path,
            "no such job (its plan is missing)",
        ));
    }
    let v: serde_json::Value = read_json(&path)?;
    v.get("kind")
        .and_then(|k| k.as_str())
        .map(str::to_owned)
        .ok_or_else(|| JobFileError::new(&path, "the plan has no `kind`"))
}

/// FNV-1a, 64 bits: a stable fingerprint of a plan's bytes, written into its tasks' outputs.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Bytes of a task output's header: [`task_header`].
pub const TASK_HEADER: usize = 32;

/// The header of a task's output: the kind's `magic`, the plan's hash, the task's position in
/// the plan and how many records follow, each 8 bytes little-endian after the magic.
pub fn task_header(magic: &[u8; 8], plan_hash: u64, index: usize, records: usize) -> Vec<u8> {
    let mut b = Vec::with_capacity(TASK_HEADER);
    b.extend_from_slice(magic);
    b.extend_from_slice(&plan_hash.to_le_bytes());
    b.extend_from_slice(&(index as u64).to_le_bytes());
    b.extend_from_slice(&(records as u64).to_le_bytes());
    b
}

/// Checks the header of a task's output against the kind's `magic`, the plan's hash and the
/// task's position; returns how many records it announces, or what is wrong.
pub fn check_task_header(
    b: &[u8],
    magic: &[u8; 8],
    plan_hash: u64,
    index: usize,
) -> Result<usize, String> {
    let word = |at: usize| -> Result<u64, String> {
        b.get(at..at + 8)
            .and_then(|s| s.try_into().ok())
            .map(u64::from_le_bytes)
            .ok_or_else(|| "truncated header".to_string())
    };
    if b.get(..8) != Some(magic.as_slice()) {
        return Err("not an output of this kind of task".into());
    }
    if word(8)? != plan_hash {
        return Err("written for another plan".into());
    }
    if word(16)? != index as u64 {
        return Err("written by another task".into());
    }
    Ok(word(24)? as usize)
}

/// The output file of task `index` of the job in `dir`.
pub fn task_path(dir: &Path, index: usize) -> PathBuf {
    dir.join("out").join(format!("task-{index:06}.bin"))
}

/// The positions of worker `index`'s share of `tasks` tasks among `count` workers.
pub fn share(tasks: usize, index: usize, count: usize) -> Vec<usize> {
    (0..tasks).filter(|t| t % count == index).collect()
}
