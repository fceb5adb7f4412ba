//! Sharded jobs' files beside the tables: `LAKE/_lts/jobs/<job>/` ([`JobFiles`]) holds a job's plan
//! (`plan.json`, with its `kind`), what its tasks need, one output file per task, and
//! `committed.json` once its results were published. The stages that shard (labels, prep) keep
//! their own plan formats; this module has what they share.

use std::path::{Path, PathBuf};

use lts_core::JobId;
use object_store::ObjectStoreExt;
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
    /// The files of job `job`: `LAKE/_lts/jobs/<job>/`, a folder of a local lake or objects
    /// under that prefix of a lake on object storage.
    pub fn job_files(&self, job: &JobId) -> JobFiles<'_> {
        JobFiles {
            lake: self,
            prefix: format!("{JOBS_DIR}/{job}"),
            dir: self
                .local_root()
                .map(|r| r.join(JOBS_DIR).join(job.as_str())),
        }
    }
}

/// A job's files (see [`Lake::job_files`]), named relative to the job (`plan.json`,
/// `out/task-000001.bin`). Writes are atomic: a temporary file, fsynced and renamed, in a
/// folder; one put (whole or not at all) on object storage.
pub struct JobFiles<'a> {
    lake: &'a Lake,
    prefix: String,
    dir: Option<PathBuf>,
}

impl JobFiles<'_> {
    /// Where `rel` lives, for messages: a path, or the object's URL.
    pub fn location(&self, rel: &str) -> String {
        match &self.dir {
            Some(d) if rel.is_empty() => d.display().to_string(),
            Some(d) => d.join(rel).display().to_string(),
            None => format!("{}{}/{rel}", self.lake.root(), self.prefix),
        }
    }

    fn err(&self, rel: &str, message: impl std::fmt::Display) -> JobFileError {
        JobFileError {
            path: self.location(rel),
            message: message.to_string(),
        }
    }

    fn key(&self, rel: &str) -> object_store::path::Path {
        object_store::path::Path::from(format!("{}/{rel}", self.prefix))
    }

    /// Whether `rel` exists.
    pub fn exists(&self, rel: &str) -> Result<bool, JobFileError> {
        if let Some(d) = &self.dir {
            return Ok(d.join(rel).is_file());
        }
        let store = self.lake.root_store().map_err(|e| self.err(rel, e))?;
        match self.lake.block_on(store.head(&self.key(rel))) {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(self.err(rel, e)),
        }
    }

    /// The bytes of `rel`.
    pub fn read(&self, rel: &str) -> Result<Vec<u8>, JobFileError> {
        if let Some(d) = &self.dir {
            return std::fs::read(d.join(rel)).map_err(|e| self.err(rel, e));
        }
        let store = self.lake.root_store().map_err(|e| self.err(rel, e))?;
        let key = self.key(rel);
        let got = self
            .lake
            .block_on(async { store.get(&key).await?.bytes().await });
        match got {
            Ok(b) => Ok(b.to_vec()),
            Err(object_store::Error::NotFound { .. }) => Err(self.err(rel, "not found")),
            Err(e) => Err(self.err(rel, e)),
        }
    }

    /// Writes `bytes` to `rel`, atomically, creating folders.
    pub fn write(&self, rel: &str, bytes: &[u8]) -> Result<(), JobFileError> {
        if let Some(d) = &self.dir {
            let path = d.join(rel);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| JobFileError::new(parent, e))?;
            }
            return lts_core::atomic::write_bytes_atomic(&path, bytes)
                .map_err(|e| self.err(rel, e));
        }
        let store = self.lake.root_store().map_err(|e| self.err(rel, e))?;
        let payload = object_store::PutPayload::from(bytes::Bytes::copy_from_slice(bytes));
        self.lake
            .block_on(store.put(&self.key(rel), payload))
            .map(|_| ())
            .map_err(|e| self.err(rel, e))
    }

    /// Writes `v` as JSON to `rel`.
    pub fn write_json<T: Serialize>(&self, rel: &str, v: &T) -> Result<(), JobFileError> {
        let text = serde_json::to_vec_pretty(v).map_err(|e| self.err(rel, e))?;
        self.write(rel, &text)
    }

    /// Reads JSON from `rel`.
    pub fn read_json<T: for<'de> Deserialize<'de>>(&self, rel: &str) -> Result<T, JobFileError> {
        let bytes = self.read(rel)?;
        serde_json::from_slice(&bytes).map_err(|e| self.err(rel, format!("not readable: {e}")))
    }

    /// The `kind` of the job's plan (`label`, `prep`), or why there is none.
    pub fn plan_kind(&self) -> Result<String, JobFileError> {
        if !self.exists(PLAN_FILE)? {
            return Err(self.err(PLAN_FILE, "no such job (its plan is missing)"));
        }
        let v: serde_json::Value = self.read_json(PLAN_FILE)?;
        v.get("kind")
            .and_then(|k| k.as_str())
            .map(str::to_owned)
            .ok_or_else(|| self.err(PLAN_FILE, "the plan has no `kind`"))
    }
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

/// The output file of task `index` of a job, relative to the job.
pub fn task_file(index: usize) -> String {
    format!("out/task-{index:06}.bin")
}

/// The positions of worker `index`'s share of `tasks` tasks among `count` workers.
pub fn share(tasks: usize, index: usize, count: usize) -> Vec<usize> {
    (0..tasks).filter(|t| t % count == index).collect()
}
