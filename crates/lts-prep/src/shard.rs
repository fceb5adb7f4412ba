//! Prep as a sharded job, like the labels' ([`lts_lake::jobs`]): [`plan_prep`] lists the
//! sessions of a site that need preparing (one task each), [`run_prep_tasks`] runs a worker's
//! share, each task into its own file, and [`commit_prep`] publishes every prepared session in
//! one commit of the prepared table (then the sessions table), refusing, naming them, while
//! tasks are missing. The result equals `lts prep` bit for bit.

use lts_core::{JobId, PreparedMap, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::jobs::{
    COMMITTED_FILE, JobFileError, JobFiles, PLAN_FILE, TASK_HEADER, check_task_header, fnv1a,
    share, task_file, task_header,
};
use serde::{Deserialize, Serialize};

use crate::stage::{PrepConfig, StageError, compute_prep, needs_prep, publish_prep};

const MAGIC: &[u8; 8] = b"LTSPREP1";

/// One task: prepare one session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrepTask {
    /// Position in the plan (the task's file name).
    pub index: usize,
    /// The session.
    pub session: SessionId,
    /// Its points version when planned.
    pub points_version: i64,
}

/// A planned prep job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrepPlan {
    /// Always `prep`.
    pub kind: String,
    /// The job.
    pub job: JobId,
    /// The site.
    pub site: SiteId,
    /// The parameters.
    pub params: PrepConfig,
    /// The tasks, by session id.
    pub tasks: Vec<PrepTask>,
    /// When it was planned.
    pub created_at: String,
    /// A hash of the plan's content, written into every task's output.
    pub plan_hash: u64,
}

/// What a prep worker or commit did.
#[derive(Debug, Clone, Serialize)]
pub struct PrepJobReport {
    /// Sessions prepared now (a worker) or published (a commit).
    pub sessions: Vec<SessionId>,
    /// Tasks of the share whose output was already there.
    pub skipped: usize,
    /// The prepared table's version (a commit).
    pub prepared_version: Option<i64>,
    /// Seconds.
    pub seconds: f64,
}

/// Why a prep job step failed.
#[derive(Debug, thiserror::Error)]
pub enum PrepJobError {
    /// The prep refused.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// A file of the job.
    #[error(transparent)]
    File(#[from] JobFileError),
    /// The job cannot go on.
    #[error("job {job}: {message}")]
    Job {
        /// The job.
        job: JobId,
        /// Why.
        message: String,
    },
}

fn job_err(job: &JobId, message: impl Into<String>) -> PrepJobError {
    PrepJobError::Job {
        job: job.clone(),
        message: message.into(),
    }
}

/// Plans preparing every session of `site` that needs it (as `lts prep` would) as job `job`.
pub fn plan_prep(
    lake: &Lake,
    site: &SiteId,
    cfg: &PrepConfig,
    job: &JobId,
) -> Result<PrepPlan, PrepJobError> {
    let files = lake.job_files(job);
    if files.exists(PLAN_FILE)? {
        return Err(job_err(
            job,
            format!(
                "already planned in {}; choose another name",
                files.location("")
            ),
        ));
    }
    let records = lake.sessions(Some(site)).map_err(StageError::from)?;
    if records.is_empty() {
        return Err(job_err(job, format!("site {site} has no session")));
    }
    let tasks: Vec<PrepTask> = records
        .iter()
        .filter(|r| needs_prep(r, cfg))
        .enumerate()
        .map(|(index, r)| PrepTask {
            index,
            session: r.session.clone(),
            points_version: r.points_version,
        })
        .collect();
    let mut plan = PrepPlan {
        kind: "prep".into(),
        job: job.clone(),
        site: site.clone(),
        params: cfg.clone(),
        tasks,
        created_at: chrono::Utc::now().to_rfc3339(),
        plan_hash: 0,
    };
    let bytes = serde_json::to_vec(&plan).map_err(|e| JobFileError {
        path: files.location(PLAN_FILE),
        message: e.to_string(),
    })?;
    plan.plan_hash = fnv1a(&bytes);
    files.write_json(PLAN_FILE, &plan)?;
    Ok(plan)
}

/// Reads job `job`'s prep plan.
pub fn read_prep_plan(lake: &Lake, job: &JobId) -> Result<PrepPlan, PrepJobError> {
    let files = lake.job_files(job);
    let kind = files.plan_kind()?;
    if kind != "prep" {
        return Err(job_err(job, format!("a {kind} job, not a prep job")));
    }
    Ok(files.read_json(PLAN_FILE)?)
}

fn encode(plan: &PrepPlan, task: &PrepTask, m: &PreparedMap) -> Vec<u8> {
    let n = m.len();
    let mut b = task_header(MAGIC, plan.plan_hash, task.index, n);
    b.reserve(n * 26);
    for p in m.xyz.iter().chain(&m.normal) {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b.extend(m.ground.iter().map(|g| *g as u8));
    b.extend(m.outlier.iter().map(|o| *o as u8));
    b
}

fn decode(files: &JobFiles, plan: &PrepPlan, task: &PrepTask) -> Result<PreparedMap, String> {
    let b = files.read(&task_file(task.index)).map_err(|e| e.message)?;
    let n = check_task_header(&b, MAGIC, plan.plan_hash, task.index)?;
    if n.checked_mul(26).and_then(|v| v.checked_add(TASK_HEADER)) != Some(b.len()) {
        return Err(format!("{} bytes for {n} points", b.len()));
    }
    let f = |at: usize| f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]);
    let vec3 = |base: usize, i: usize| {
        let at = base + 12 * i;
        [f(at), f(at + 4), f(at + 8)]
    };
    let (xyz0, nrm0, g0) = (TASK_HEADER, TASK_HEADER + 12 * n, TASK_HEADER + 24 * n);
    Ok(PreparedMap {
        xyz: (0..n).map(|i| vec3(xyz0, i)).collect(),
        normal: (0..n).map(|i| vec3(nrm0, i)).collect(),
        ground: b[g0..g0 + n].iter().map(|v| *v != 0).collect(),
        outlier: b[g0 + n..g0 + 2 * n].iter().map(|v| *v != 0).collect(),
    })
}

/// Runs the share `index` of `count` workers of prep job `job`, skipping tasks whose output is
/// there and valid; `on_task` gets (tasks done, tasks of the share).
pub fn run_prep_tasks(
    lake: &Lake,
    job: &JobId,
    index: usize,
    count: usize,
    on_task: &mut dyn FnMut(usize, usize),
) -> Result<PrepJobReport, PrepJobError> {
    let start = std::time::Instant::now();
    if count == 0 || index >= count {
        return Err(job_err(
            job,
            format!("worker {index} of {count}: want 0 <= index < count"),
        ));
    }
    let plan = read_prep_plan(lake, job)?;
    let files = lake.job_files(job);
    if files.exists(COMMITTED_FILE)? {
        return Err(job_err(job, "already committed"));
    }
    let mine = share(plan.tasks.len(), index, count);
    let mut report = PrepJobReport {
        sessions: Vec::new(),
        skipped: 0,
        prepared_version: None,
        seconds: 0.0,
    };
    for (done, &t) in mine.iter().enumerate() {
        let task = &plan.tasks[t];
        if decode(&files, &plan, task).is_ok() {
            report.skipped += 1;
        } else {
            let (m, pv) = compute_prep(lake, &plan.site, &task.session, &plan.params)?;
            if pv != task.points_version {
                return Err(job_err(
                    job,
                    format!(
                        "session {} changed since the job was planned; plan a new job",
                        task.session
                    ),
                ));
            }
            files.write(&task_file(t), &encode(&plan, task, &m))?;
            report.sessions.push(task.session.clone());
        }
        on_task(done + 1, mine.len());
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Publishes every task's prepared session of job `job` in one commit of the prepared table,
/// then the sessions table; refuses, naming them, while tasks are missing or damaged.
pub fn commit_prep(lake: &Lake, job: &JobId) -> Result<PrepJobReport, PrepJobError> {
    let start = std::time::Instant::now();
    let plan = read_prep_plan(lake, job)?;
    let files = lake.job_files(job);
    if files.exists(COMMITTED_FILE)? {
        return Err(job_err(
            job,
            format!("already committed ({})", files.location(COMMITTED_FILE)),
        ));
    }
    let mut maps = Vec::new();
    let mut bad = Vec::new();
    for task in &plan.tasks {
        match decode(&files, &plan, task) {
            Ok(m) => maps.push((task.session.clone(), m, task.points_version)),
            Err(why) => bad.push(format!("{} ({}: {why})", task.index, task.session)),
        }
    }
    if !bad.is_empty() {
        return Err(job_err(
            job,
            format!(
                "{} of {} tasks are missing or damaged: {}; run their workers again",
                bad.len(),
                plan.tasks.len(),
                bad.join(", ")
            ),
        ));
    }
    let _lock = lake.lock_site(&plan.site).map_err(StageError::from)?;
    let refs: Vec<(SessionId, &PreparedMap, i64)> =
        maps.iter().map(|(s, m, v)| (s.clone(), m, *v)).collect();
    let version = if refs.is_empty() {
        None
    } else {
        Some(publish_prep(lake, &plan.site, &refs, &plan.params)?)
    };
    files.write_json(
        COMMITTED_FILE,
        &serde_json::json!({ "prepared_version": version, "at": chrono::Utc::now().to_rfc3339() }),
    )?;
    Ok(PrepJobReport {
        sessions: plan.tasks.iter().map(|t| t.session.clone()).collect(),
        skipped: 0,
        prepared_version: version,
        seconds: start.elapsed().as_secs_f64(),
    })
}
