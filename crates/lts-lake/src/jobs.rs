//! Sharded jobs' files beside the tables: `LAKE/_lts/jobs/<job>/` ([`JobFiles`]) holds a job's plan
//! (`plan.json`, with its [`JobKind`]), what its tasks need, one output file per task, and
//! `committed.json` once its results were published.
//!
//! Every job has the same shape, whatever it computes: a plan ([`JobPlan`], written by
//! [`JobFiles::write_plan`] and read back, its kind checked, by [`JobFiles::read_plan`]), tasks
//! whose outputs start with a header naming the kind, the plan and the task
//! ([`task_header`], [`JobFiles::read_task`]), a worker's share of them ([`share`]), and a
//! commit marker ([`JobFiles::check_uncommitted`], [`JobFiles::mark_committed`]). The stages that
//! shard (labels, prep) keep their own plan contents and record formats. Every failure is a
//! [`JobError`].

use std::fmt;
use std::path::PathBuf;

use lts_core::{JobId, SessionId};
use object_store::ObjectStoreExt;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::{Lake, LakeError};

/// Where jobs live, under the lake's folder.
pub const JOBS_DIR: &str = "_lts/jobs";
/// The plan of a job, inside its folder.
pub const PLAN_FILE: &str = "plan.json";
/// Written when the job's results were committed.
pub const COMMITTED_FILE: &str = "committed.json";

/// What a sharded job computes; stored as the plan's `kind` (`"label"`, `"prep"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    /// Labelling a site (`lts plan label`).
    Label,
    /// Preparing a site's sessions (`lts plan prep`).
    Prep,
}

impl JobKind {
    /// Every kind.
    pub const ALL: [JobKind; 2] = [JobKind::Label, JobKind::Prep];

    /// The kind's name in plans and messages: `label`, `prep`.
    pub const fn as_str(self) -> &'static str {
        match self {
            JobKind::Label => "label",
            JobKind::Prep => "prep",
        }
    }
}

impl fmt::Display for JobKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.as_str())
    }
}

/// The plan of one kind of job: what [`JobFiles::write_plan`] writes (its fields, after the
/// `kind`) and [`JobFiles::read_plan`] reads back.
pub trait JobPlan: Serialize + DeserializeOwned {
    /// The kind of job this is the plan of.
    const KIND: JobKind;
}

/// What is wrong with one task's output (see [`JobFiles::read_task`]).
#[derive(Debug, thiserror::Error)]
pub enum TaskProblem {
    /// The task has not written its output (yet).
    #[error("missing")]
    Missing,
    /// The output is there but cannot be read.
    #[error(transparent)]
    Unreadable(Box<JobError>),
    /// The output is shorter than its header.
    #[error("truncated header")]
    TruncatedHeader,
    /// The output is not of this kind of task (another magic).
    #[error("not an output of this kind of task")]
    OtherKind,
    /// The output was written for another plan (another plan hash).
    #[error("written for another plan")]
    OtherPlan,
    /// The output was written by another task (another position).
    #[error("written by another task")]
    OtherTask,
    /// The output announces another number of records than the plan says.
    #[error("holds {records} records; the plan says {planned}")]
    Count {
        /// Records the header announces.
        records: usize,
        /// Records the plan says the task has.
        planned: usize,
    },
    /// The output's length does not match the records its header announces.
    #[error("{bytes} bytes for {records} records")]
    Size {
        /// Bytes of the output.
        bytes: usize,
        /// Records its header announces.
        records: usize,
    },
    /// A record of the output names a point that is not its task's, or one another task has.
    #[error("point {point} out of place")]
    Misplaced {
        /// The point's index in its session.
        point: usize,
    },
}

/// One task that a commit found missing or damaged.
#[derive(Debug)]
pub struct BadTask {
    /// Position of the task in the plan.
    pub index: usize,
    /// The session the task is about.
    pub session: SessionId,
    /// What is wrong.
    pub problem: TaskProblem,
}

impl fmt::Display for BadTask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({}: {})", self.index, self.session, self.problem)
    }
}

impl JobError {
    /// Refuses a job step when tasks are missing or damaged: [`JobError::TasksMissing`]
    /// naming `bad` (of the plan's `tasks`), nothing when `bad` is empty.
    pub fn check_tasks(job: &JobId, tasks: usize, bad: Vec<BadTask>) -> Result<(), JobError> {
        if bad.is_empty() {
            Ok(())
        } else {
            Err(JobError::TasksMissing {
                job: job.clone(),
                tasks,
                bad,
            })
        }
    }
}

/// At most this many bad tasks are named in a [`JobError::TasksMissing`] message.
const SHOWN_BAD_TASKS: usize = 10;

fn bad_tasks(bad: &[BadTask]) -> String {
    let mut s = bad
        .iter()
        .take(SHOWN_BAD_TASKS)
        .map(BadTask::to_string)
        .collect::<Vec<_>>()
        .join(", ");
    if bad.len() > SHOWN_BAD_TASKS {
        s.push_str(", ...");
    }
    s
}

/// Why a job's files could not be read or written, or the job cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The job has no plan: it was never planned (or its folder is gone).
    #[error("job {job}: no such job ({path} is missing)")]
    NoSuchJob {
        /// The job.
        job: JobId,
        /// Where its plan would be.
        path: String,
    },
    /// A plan exists already where a new job was to be planned.
    #[error("job {job}: already planned in {path}; choose another name")]
    AlreadyPlanned {
        /// The job.
        job: JobId,
        /// The job's folder.
        path: String,
    },
    /// The job's results were committed already.
    #[error("job {job}: already committed ({path})")]
    AlreadyCommitted {
        /// The job.
        job: JobId,
        /// Its commit marker.
        path: String,
    },
    /// The plan is of another kind of job than the step that reads it.
    #[error("job {job}: a {found} job, not a {expected} job")]
    WrongKind {
        /// The job.
        job: JobId,
        /// The kind the step wants.
        expected: JobKind,
        /// The kind of the plan.
        found: JobKind,
    },
    /// The plan has no `kind`.
    #[error("{path}: the plan has no `kind`")]
    NoKind {
        /// The plan.
        path: String,
    },
    /// The plan's `kind` is none that this version knows.
    #[error("{path}: unknown job kind {found} (known: label, prep)")]
    UnknownKind {
        /// The plan.
        path: String,
        /// The `kind` as written, in JSON.
        found: String,
    },
    /// A worker's position among the workers is impossible.
    #[error("job {job}: worker {index} of {count}: want 0 <= index < count")]
    BadWorker {
        /// The job.
        job: JobId,
        /// The worker's index.
        index: usize,
        /// The number of workers.
        count: usize,
    },
    /// A commit found tasks without a valid output.
    #[error(
        "job {job}: {} of {tasks} tasks are missing or damaged: {}; run their workers again",
        .bad.len(),
        bad_tasks(.bad)
    )]
    TasksMissing {
        /// The job.
        job: JobId,
        /// The plan's number of tasks.
        tasks: usize,
        /// The tasks missing or damaged, in plan order.
        bad: Vec<BadTask>,
    },
    /// A file of the job that must be there is not.
    #[error("{path}: not found")]
    NotFound {
        /// The file.
        path: String,
    },
    /// A JSON file of the job cannot be parsed as what it should hold.
    #[error("{path}: not readable: {source}")]
    Unreadable {
        /// The file.
        path: String,
        /// The parser's error.
        #[source]
        source: serde_json::Error,
    },
    /// A value could not be written as JSON.
    #[error("{path}: cannot be written as JSON: {source}")]
    Encode {
        /// The file.
        path: String,
        /// The serializer's error.
        #[source]
        source: serde_json::Error,
    },
    /// The file system refused.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The object store refused.
    #[error("{path}: {source}")]
    Store {
        /// The object.
        path: String,
        /// The error.
        #[source]
        source: Box<object_store::Error>,
    },
    /// The lake's object store could not be opened.
    #[error("{path}: {source}")]
    Lake {
        /// The file.
        path: String,
        /// The error.
        #[source]
        source: Box<LakeError>,
    },
}

impl Lake {
    /// The files of job `job`: `LAKE/_lts/jobs/<job>/`, a folder of a local lake or objects
    /// under that prefix of a lake on object storage.
    pub fn job_files(&self, job: &JobId) -> JobFiles<'_> {
        JobFiles {
            lake: self,
            job: job.clone(),
            prefix: format!("{JOBS_DIR}/{job}"),
            dir: self
                .local_root()
                .map(|r| r.join(JOBS_DIR).join(job.as_str())),
        }
    }
}

/// A plan as written: its kind, then the plan's own fields. Serialized, it is byte for byte
/// what the plans with a `kind` field of their own were (the field came first).
#[derive(Serialize)]
struct Envelope<'a, P> {
    kind: JobKind,
    #[serde(flatten)]
    plan: &'a P,
}

/// The `kind` of a plan, read before the plan itself.
#[derive(Deserialize)]
struct PlanHead {
    kind: Option<serde_json::Value>,
}

/// A task's output whose header was checked (see [`JobFiles::read_task`]).
#[derive(Debug, Clone)]
pub struct TaskOutput {
    records: usize,
    bytes: Vec<u8>,
}

impl TaskOutput {
    /// The number of records the header announces (the body holds exactly that many).
    pub fn records(&self) -> usize {
        self.records
    }

    /// The records: the bytes after the header.
    pub fn body(&self) -> &[u8] {
        &self.bytes[TASK_HEADER..]
    }
}

/// A job's files (see [`Lake::job_files`]), named relative to the job (`plan.json`,
/// `out/task-000001.bin`). Writes are atomic: a temporary file, fsynced and renamed, in a
/// folder; one put (whole or not at all) on object storage.
pub struct JobFiles<'a> {
    lake: &'a Lake,
    job: JobId,
    prefix: String,
    dir: Option<PathBuf>,
}

impl JobFiles<'_> {
    /// The job.
    pub fn job(&self) -> &JobId {
        &self.job
    }

    /// Where `rel` lives, for messages: a path, or the object's URL.
    pub fn location(&self, rel: &str) -> String {
        match &self.dir {
            Some(d) if rel.is_empty() => d.display().to_string(),
            Some(d) => d.join(rel).display().to_string(),
            None => format!("{}{}/{rel}", self.lake.root(), self.prefix),
        }
    }

    fn key(&self, rel: &str) -> object_store::path::Path {
        object_store::path::Path::from(format!("{}/{rel}", self.prefix))
    }

    fn store(&self, rel: &str) -> Result<deltalake::logstore::ObjectStoreRef, JobError> {
        self.lake.root_store().map_err(|e| JobError::Lake {
            path: self.location(rel),
            source: Box::new(e),
        })
    }

    fn store_err(&self, rel: &str, e: object_store::Error) -> JobError {
        match e {
            object_store::Error::NotFound { .. } => JobError::NotFound {
                path: self.location(rel),
            },
            e => JobError::Store {
                path: self.location(rel),
                source: Box::new(e),
            },
        }
    }

    fn io_err(&self, rel: &str, e: std::io::Error) -> JobError {
        if e.kind() == std::io::ErrorKind::NotFound {
            JobError::NotFound {
                path: self.location(rel),
            }
        } else {
            JobError::Io {
                path: self.location(rel),
                source: e,
            }
        }
    }

    /// Whether `rel` exists.
    pub fn exists(&self, rel: &str) -> Result<bool, JobError> {
        if let Some(d) = &self.dir {
            return Ok(d.join(rel).is_file());
        }
        let store = self.store(rel)?;
        match self.lake.block_on(store.head(&self.key(rel))) {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(self.store_err(rel, e)),
        }
    }

    /// The bytes of `rel` ([`JobError::NotFound`] when there is none).
    pub fn read(&self, rel: &str) -> Result<Vec<u8>, JobError> {
        if let Some(d) = &self.dir {
            return std::fs::read(d.join(rel)).map_err(|e| self.io_err(rel, e));
        }
        let store = self.store(rel)?;
        let key = self.key(rel);
        self.lake
            .block_on(async { store.get(&key).await?.bytes().await })
            .map(|b| b.to_vec())
            .map_err(|e| self.store_err(rel, e))
    }

    /// Writes `bytes` to `rel`, atomically, creating folders.
    pub fn write(&self, rel: &str, bytes: &[u8]) -> Result<(), JobError> {
        if let Some(d) = &self.dir {
            let path = d.join(rel);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| JobError::Io {
                    path: parent.display().to_string(),
                    source: e,
                })?;
            }
            return lts_core::atomic::write_bytes_atomic(&path, bytes)
                .map_err(|e| self.io_err(rel, e));
        }
        let store = self.store(rel)?;
        let payload = object_store::PutPayload::from(bytes::Bytes::copy_from_slice(bytes));
        self.lake
            .block_on(store.put(&self.key(rel), payload))
            .map(|_| ())
            .map_err(|e| self.store_err(rel, e))
    }

    /// Writes `v` as JSON to `rel`.
    pub fn write_json<T: Serialize>(&self, rel: &str, v: &T) -> Result<(), JobError> {
        let text = serde_json::to_vec_pretty(v).map_err(|e| JobError::Encode {
            path: self.location(rel),
            source: e,
        })?;
        self.write(rel, &text)
    }

    /// Reads JSON from `rel`.
    pub fn read_json<T: DeserializeOwned>(&self, rel: &str) -> Result<T, JobError> {
        let bytes = self.read(rel)?;
        self.parse(rel, &bytes)
    }

    fn parse<T: DeserializeOwned>(&self, rel: &str, bytes: &[u8]) -> Result<T, JobError> {
        serde_json::from_slice(bytes).map_err(|e| JobError::Unreadable {
            path: self.location(rel),
            source: e,
        })
    }

    /// Refuses ([`JobError::AlreadyPlanned`]) when the job has a plan already.
    pub fn check_unplanned(&self) -> Result<(), JobError> {
        if self.exists(PLAN_FILE)? {
            return Err(JobError::AlreadyPlanned {
                job: self.job.clone(),
                path: self.location(""),
            });
        }
        Ok(())
    }

    /// The hash of `plan` as [`write_plan`](Self::write_plan) would write it (compact): give it
    /// the plan with its own hash field at 0, and store the result there, so that every task's
    /// output names the plan it was written for.
    pub fn plan_hash<P: JobPlan>(&self, plan: &P) -> Result<u64, JobError> {
        let envelope = Envelope {
            kind: P::KIND,
            plan,
        };
        let bytes = serde_json::to_vec(&envelope).map_err(|e| JobError::Encode {
            path: self.location(PLAN_FILE),
            source: e,
        })?;
        Ok(fnv1a(&bytes))
    }

    /// Writes `plan` as the job's plan: `{"kind": P::KIND, ...the plan's fields}`. Write it
    /// last, after what its tasks need: a folder without a plan is no job.
    pub fn write_plan<P: JobPlan>(&self, plan: &P) -> Result<(), JobError> {
        self.write_json(
            PLAN_FILE,
            &Envelope {
                kind: P::KIND,
                plan,
            },
        )
    }

    /// The kind of the job's plan; [`JobError::NoSuchJob`] when it has none, and
    /// [`JobError::NoKind`], [`JobError::UnknownKind`] or [`JobError::Unreadable`] when the plan
    /// does not say.
    pub fn plan_kind(&self) -> Result<JobKind, JobError> {
        let bytes = self.read_plan_bytes()?;
        self.kind_in(&bytes)
    }

    /// The job's plan, refusing a plan of another kind ([`JobError::WrongKind`]), a job that
    /// does not exist ([`JobError::NoSuchJob`]) and a plan that cannot be read.
    pub fn read_plan<P: JobPlan>(&self) -> Result<P, JobError> {
        let bytes = self.read_plan_bytes()?;
        let found = self.kind_in(&bytes)?;
        if found != P::KIND {
            return Err(JobError::WrongKind {
                job: self.job.clone(),
                expected: P::KIND,
                found,
            });
        }
        self.parse(PLAN_FILE, &bytes)
    }

    fn read_plan_bytes(&self) -> Result<Vec<u8>, JobError> {
        self.read(PLAN_FILE).map_err(|e| match e {
            JobError::NotFound { path } => JobError::NoSuchJob {
                job: self.job.clone(),
                path,
            },
            e => e,
        })
    }

    fn kind_in(&self, plan: &[u8]) -> Result<JobKind, JobError> {
        let head: PlanHead = self.parse(PLAN_FILE, plan)?;
        let kind = head.kind.ok_or_else(|| JobError::NoKind {
            path: self.location(PLAN_FILE),
        })?;
        serde_json::from_value(kind.clone()).map_err(|_| JobError::UnknownKind {
            path: self.location(PLAN_FILE),
            found: kind.to_string(),
        })
    }

    /// Refuses ([`JobError::BadWorker`]) a worker `index` of `count` that cannot be.
    pub fn check_worker(&self, index: usize, count: usize) -> Result<(), JobError> {
        if count == 0 || index >= count {
            return Err(JobError::BadWorker {
                job: self.job.clone(),
                index,
                count,
            });
        }
        Ok(())
    }

    /// Writes task `index`'s output: its [`task_header`], then its records.
    pub fn write_task(&self, index: usize, bytes: &[u8]) -> Result<(), JobError> {
        self.write(&task_file(index), bytes)
    }

    /// Reads task `index`'s output and checks it: the header's `magic`, plan hash and position,
    /// `record_bytes` bytes per record announced, and, when `planned` is given, that many
    /// records. A retried worker skips tasks whose output passes; a commit takes only those.
    pub fn read_task(
        &self,
        index: usize,
        magic: &[u8; 8],
        plan_hash: u64,
        record_bytes: usize,
        planned: Option<usize>,
    ) -> Result<TaskOutput, TaskProblem> {
        let bytes = match self.read(&task_file(index)) {
            Ok(b) => b,
            Err(JobError::NotFound { .. }) => return Err(TaskProblem::Missing),
            Err(e) => return Err(TaskProblem::Unreadable(Box::new(e))),
        };
        let records = check_task_header(&bytes, magic, plan_hash, index)?;
        if let Some(planned) = planned
            && records != planned
        {
            return Err(TaskProblem::Count { records, planned });
        }
        if records
            .checked_mul(record_bytes)
            .and_then(|v| v.checked_add(TASK_HEADER))
            != Some(bytes.len())
        {
            return Err(TaskProblem::Size {
                bytes: bytes.len(),
                records,
            });
        }
        Ok(TaskOutput { records, bytes })
    }

    /// Refuses ([`JobError::AlreadyCommitted`]) a job whose results were committed.
    pub fn check_uncommitted(&self) -> Result<(), JobError> {
        if self.exists(COMMITTED_FILE)? {
            return Err(JobError::AlreadyCommitted {
                job: self.job.clone(),
                path: self.location(COMMITTED_FILE),
            });
        }
        Ok(())
    }

    /// Writes the commit marker, `{"<version_key>": version, "at": now}` (`version_key`: the
    /// table version the commit wrote, e.g. `labels_version`; `null` when it wrote none).
    pub fn mark_committed(&self, version_key: &str, version: Option<i64>) -> Result<(), JobError> {
        let mut marker = serde_json::Map::new();
        marker.insert(version_key.to_owned(), serde_json::Value::from(version));
        marker.insert(
            "at".to_owned(),
            serde_json::Value::from(chrono::Utc::now().to_rfc3339()),
        );
        self.write_json(COMMITTED_FILE, &marker)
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
) -> Result<usize, TaskProblem> {
    let word = |at: usize| -> Result<u64, TaskProblem> {
        b.get(at..at + 8)
            .and_then(|s| s.try_into().ok())
            .map(u64::from_le_bytes)
            .ok_or(TaskProblem::TruncatedHeader)
    };
    if b.get(..8) != Some(magic.as_slice()) {
        return Err(TaskProblem::OtherKind);
    }
    if word(8)? != plan_hash {
        return Err(TaskProblem::OtherPlan);
    }
    if word(16)? != index as u64 {
        return Err(TaskProblem::OtherTask);
    }
    usize::try_from(word(24)?).map_err(|_| TaskProblem::TruncatedHeader)
}

/// The output file of task `index` of a job, relative to the job.
pub fn task_file(index: usize) -> String {
    format!("out/task-{index:06}.bin")
}

/// The positions of worker `index`'s share of `tasks` tasks among `count` workers.
pub fn share(tasks: usize, index: usize, count: usize) -> Vec<usize> {
    (0..tasks).filter(|t| t % count == index).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct TestPlan {
        job: JobId,
        tasks: Vec<u32>,
        margin_m: f32,
        plan_hash: u64,
    }

    impl JobPlan for TestPlan {
        const KIND: JobKind = JobKind::Label;
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct OtherPlan {
        n: u32,
    }

    impl JobPlan for OtherPlan {
        const KIND: JobKind = JobKind::Prep;
    }

    /// A plan as the code before [`JobKind`] wrote it: `kind` as a field of its own.
    #[derive(Serialize)]
    struct OldPlan<'a> {
        kind: String,
        job: &'a JobId,
        tasks: &'a [u32],
        margin_m: f32,
        plan_hash: u64,
    }

    fn lake() -> (tempfile::TempDir, Lake) {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        (dir, lake)
    }

    fn job(name: &str) -> JobId {
        JobId::new(name).expect("job id")
    }

    fn plan(name: &str) -> TestPlan {
        TestPlan {
            job: job(name),
            tasks: vec![3, 1, 4],
            margin_m: 2.01,
            plan_hash: 0,
        }
    }

    #[test]
    fn kinds_print_and_serialize_as_before() {
        for (k, s) in [(JobKind::Label, "label"), (JobKind::Prep, "prep")] {
            assert_eq!(k.to_string(), s);
            assert_eq!(serde_json::to_string(&k).expect("json"), format!("\"{s}\""));
            assert_eq!(
                serde_json::from_str::<JobKind>(&format!("\"{s}\"")).expect("kind"),
                k
            );
        }
        assert_eq!(JobKind::ALL.len(), 2);
    }

    #[test]
    fn plans_round_trip_and_are_written_as_before() {
        let (_dir, lake) = lake();
        let files = lake.job_files(&job("j1"));
        files.check_unplanned().expect("no plan yet");
        let mut p = plan("j1");
        let old = OldPlan {
            kind: "label".into(),
            job: &p.job,
            tasks: &p.tasks,
            margin_m: p.margin_m,
            plan_hash: 0,
        };
        let old_hash = fnv1a(&serde_json::to_vec(&old).expect("json"));
        p.plan_hash = files.plan_hash(&p).expect("hash");
        assert_eq!(
            p.plan_hash, old_hash,
            "the hash of the same bytes as before"
        );
        files.write_plan(&p).expect("write");
        let old = OldPlan {
            plan_hash: p.plan_hash,
            ..old
        };
        assert_eq!(
            files.read(PLAN_FILE).expect("read"),
            serde_json::to_vec_pretty(&old).expect("json"),
            "the same file as before"
        );
        assert_eq!(files.plan_kind().expect("kind"), JobKind::Label);
        assert_eq!(files.read_plan::<TestPlan>().expect("plan"), p);
        assert!(matches!(
            files.check_unplanned(),
            Err(JobError::AlreadyPlanned { .. })
        ));
        match files.read_plan::<OtherPlan>() {
            Err(e @ JobError::WrongKind { .. }) => {
                assert_eq!(e.to_string(), "job j1: a label job, not a prep job")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn missing_and_damaged_plans_are_typed_errors() {
        let (_dir, lake) = lake();
        let files = lake.job_files(&job("nope"));
        match files.plan_kind() {
            Err(e @ JobError::NoSuchJob { .. }) => {
                assert!(e.to_string().contains("job nope: no such job"), "{e}")
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            files.read_plan::<TestPlan>(),
            Err(JobError::NoSuchJob { .. })
        ));
        files
            .write(PLAN_FILE, b"{\"job\": \"nope\"}")
            .expect("write");
        assert!(matches!(files.plan_kind(), Err(JobError::NoKind { .. })));
        files
            .write(PLAN_FILE, b"{\"kind\": \"train\"}")
            .expect("write");
        match files.plan_kind() {
            Err(JobError::UnknownKind { found, .. }) => assert_eq!(found, "\"train\""),
            other => panic!("{other:?}"),
        }
        files.write(PLAN_FILE, b"{\"kind\": \"lab").expect("write");
        assert!(matches!(
            files.plan_kind(),
            Err(JobError::Unreadable { .. })
        ));
        files
            .write(PLAN_FILE, b"{\"kind\": \"label\"}")
            .expect("write");
        assert!(matches!(
            files.read_plan::<TestPlan>(),
            Err(JobError::Unreadable { .. })
        ));
    }

    #[test]
    fn task_outputs_are_checked() {
        let (_dir, lake) = lake();
        let files = lake.job_files(&job("j2"));
        let magic = b"LTSTEST1";
        let read = |planned| files.read_task(1, magic, 7, 2, planned);
        assert!(matches!(read(None), Err(TaskProblem::Missing)));
        let mut b = task_header(magic, 7, 1, 3);
        b.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        files.write_task(1, &b).expect("write");
        let out = read(Some(3)).expect("valid");
        assert_eq!(out.records(), 3);
        assert_eq!(out.body(), &[1, 2, 3, 4, 5, 6]);
        assert!(matches!(
            read(Some(4)),
            Err(TaskProblem::Count {
                records: 3,
                planned: 4
            })
        ));
        assert!(matches!(
            files.read_task(1, magic, 7, 3, None),
            Err(TaskProblem::Size {
                bytes: 38,
                records: 3
            })
        ));
        assert!(matches!(
            files.read_task(1, magic, 8, 2, None),
            Err(TaskProblem::OtherPlan)
        ));
        assert!(matches!(
            files.read_task(1, b"LTSTEST2", 7, 2, None),
            Err(TaskProblem::OtherKind)
        ));
        files.write_task(2, &b).expect("write");
        assert!(matches!(
            files.read_task(2, magic, 7, 2, None),
            Err(TaskProblem::OtherTask)
        ));
        files.write_task(1, &b[..20]).expect("write");
        assert!(matches!(read(None), Err(TaskProblem::TruncatedHeader)));
    }

    #[test]
    fn workers_commits_and_missing_tasks() {
        let (_dir, lake) = lake();
        let files = lake.job_files(&job("j3"));
        assert!(files.check_worker(1, 2).is_ok());
        for (i, n) in [(2, 2), (0, 0)] {
            match files.check_worker(i, n) {
                Err(e @ JobError::BadWorker { .. }) => {
                    assert!(e.to_string().contains("want 0 <= index < count"), "{e}")
                }
                other => panic!("{other:?}"),
            }
        }
        files.check_uncommitted().expect("not committed");
        files
            .mark_committed("labels_version", Some(3))
            .expect("mark");
        let marker: serde_json::Value = files.read_json(COMMITTED_FILE).expect("marker");
        assert_eq!(marker["labels_version"], 3);
        assert!(marker["at"].is_string());
        match files.check_uncommitted() {
            Err(e @ JobError::AlreadyCommitted { .. }) => {
                assert!(e.to_string().contains("already committed"), "{e}")
            }
            other => panic!("{other:?}"),
        }
        let s = SessionId::new("s01").expect("session");
        let bad: Vec<BadTask> = (0..12)
            .map(|index| BadTask {
                index,
                session: s.clone(),
                problem: TaskProblem::Missing,
            })
            .collect();
        let e = JobError::TasksMissing {
            job: job("j3"),
            tasks: 20,
            bad,
        };
        let text = e.to_string();
        assert!(
            text.starts_with("job j3: 12 of 20 tasks are missing or damaged: 0 (s01: missing), "),
            "{text}"
        );
        assert!(
            text.ends_with("9 (s01: missing), ...; run their workers again"),
            "{text}"
        );
        assert_eq!(share(7, 1, 3), vec![1, 4]);
    }
}
