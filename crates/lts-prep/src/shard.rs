//! Prep as a sharded job, like the labels' ([`lts_lake::jobs`]): [`plan_prep`] lists the
//! sessions of a site that need preparing (one task each), [`run_prep_tasks`] runs a worker's
//! share, each task into its own file, and [`commit_prep`] publishes every prepared session in
//! one commit of the prepared table (then the sessions table), refusing, naming them, while
//! tasks are missing. The result equals `lts prep` bit for bit.

use lts_core::{JobId, PreparedMap, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::jobs::{
    BadTask, JobError, JobFiles, JobKind, JobPlan, TaskProblem, share, task_header,
};
use serde::{Deserialize, Serialize};

use crate::stage::{PrepConfig, Prepared, StageError, compute_prep, needs_prep, publish_prep};

const MAGIC: &[u8; 8] = b"LTSPREP1";
/// Bytes of one prepared point in a task's output: xyz and normal (f32 each), ground, outlier.
const RECORD: usize = 12 + 12 + 1 + 1;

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

/// A planned prep job, stored as `plan.json` with `"kind": "prep"` before its fields
/// ([`JobKind::Prep`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrepPlan {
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

impl JobPlan for PrepPlan {
    const KIND: JobKind = JobKind::Prep;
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
    /// The job's files, or a step every job has (no plan, already committed, tasks missing...).
    #[error(transparent)]
    Job(#[from] JobError),
    /// The site has no session to plan.
    #[error("job {job}: site {site} has no session")]
    NoSessions {
        /// The job.
        job: JobId,
        /// The site.
        site: SiteId,
    },
    /// A session's points changed since the plan.
    #[error("job {job}: session {session} changed since the job was planned; plan a new job")]
    SessionChanged {
        /// The job.
        job: JobId,
        /// The session.
        session: SessionId,
    },
}

/// Plans preparing every session of `site` that needs it (as `lts prep` would) as job `job`.
pub fn plan_prep(
    lake: &Lake,
    site: &SiteId,
    cfg: &PrepConfig,
    job: &JobId,
) -> Result<PrepPlan, PrepJobError> {
    let files = lake.job_files(job);
    files.check_unplanned()?;
    let records = lake.sessions(Some(site)).map_err(StageError::from)?;
    if records.is_empty() {
        return Err(PrepJobError::NoSessions {
            job: job.clone(),
            site: site.clone(),
        });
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
        job: job.clone(),
        site: site.clone(),
        params: cfg.clone(),
        tasks,
        created_at: chrono::Utc::now().to_rfc3339(),
        plan_hash: 0,
    };
    plan.plan_hash = files.plan_hash(&plan)?;
    files.write_plan(&plan)?;
    Ok(plan)
}

/// Reads job `job`'s prep plan; refuses a job that does not exist and one of another kind.
pub fn read_prep_plan(lake: &Lake, job: &JobId) -> Result<PrepPlan, PrepJobError> {
    Ok(lake.job_files(job).read_plan()?)
}

fn encode(plan: &PrepPlan, task: &PrepTask, m: &PreparedMap) -> Vec<u8> {
    let n = m.len();
    let mut b = task_header(MAGIC, plan.plan_hash, task.index, n);
    b.reserve(n * RECORD);
    for p in m.xyz.iter().chain(&m.normal) {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b.extend(m.ground.iter().map(|g| *g as u8));
    b.extend(m.outlier.iter().map(|o| *o as u8));
    b
}

/// Reads a task's output; an error says what is wrong with it (missing, short, another plan's).
fn decode(files: &JobFiles, plan: &PrepPlan, task: &PrepTask) -> Result<PreparedMap, TaskProblem> {
    let got = files.read_task(task.index, MAGIC, plan.plan_hash, RECORD, None)?;
    let (n, b) = (got.records(), got.body());
    let f = |at: usize| f32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]);
    let vec3 = |base: usize, i: usize| {
        let at = base + 12 * i;
        [f(at), f(at + 4), f(at + 8)]
    };
    let (xyz0, nrm0, g0) = (0, 12 * n, 24 * n);
    Ok(PreparedMap {
        xyz: (0..n).map(|i| vec3(xyz0, i)).collect(),
        normal: (0..n).map(|i| vec3(nrm0, i)).collect(),
        ground: b[g0..g0 + n].iter().map(|v| *v != 0).collect(),
        outlier: b[g0 + n..g0 + 2 * n].iter().map(|v| *v != 0).collect(),
    })
}

/// Runs the share `index` of `count` workers of prep job `job`, skipping tasks whose output is
/// there and valid; `progress` counts the share's tasks.
pub fn run_prep_tasks(
    lake: &Lake,
    job: &JobId,
    index: usize,
    count: usize,
    progress: &dyn lts_core::Progress,
) -> Result<PrepJobReport, PrepJobError> {
    let start = std::time::Instant::now();
    let files = lake.job_files(job);
    files.check_worker(index, count)?;
    let plan: PrepPlan = files.read_plan()?;
    files.check_uncommitted()?;
    let mine = share(plan.tasks.len(), index, count);
    let mut report = PrepJobReport {
        sessions: Vec::new(),
        skipped: 0,
        prepared_version: None,
        seconds: 0.0,
    };
    progress.phase("tasks", Some(mine.len() as u64), lts_core::Unit::Items);
    for (done, &t) in mine.iter().enumerate() {
        let task = &plan.tasks[t];
        if decode(&files, &plan, task).is_ok() {
            report.skipped += 1;
        } else {
            let (m, pv) = compute_prep(lake, &plan.site, &task.session, &plan.params)?;
            if pv != task.points_version {
                return Err(PrepJobError::SessionChanged {
                    job: job.clone(),
                    session: task.session.clone(),
                });
            }
            files.write_task(t, &encode(&plan, task, &m.map))?;
            report.sessions.push(task.session.clone());
        }
        progress.position(done as u64 + 1);
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Publishes every task's prepared session of job `job` in one commit of the prepared table,
/// then the sessions table; refuses, naming them, while tasks are missing or damaged.
pub fn commit_prep(lake: &Lake, job: &JobId) -> Result<PrepJobReport, PrepJobError> {
    let start = std::time::Instant::now();
    let files = lake.job_files(job);
    let plan: PrepPlan = files.read_plan()?;
    files.check_uncommitted()?;
    let mut maps = Vec::new();
    let mut bad = Vec::new();
    for task in &plan.tasks {
        match decode(&files, &plan, task) {
            Ok(map) => {
                // What the worker chose is a function of the points and the parameters: the
                // same tilt and density, measured again here.
                let derived = crate::stage::derived_of(&map.xyz, &plan.params);
                let prepared = Prepared { map, derived };
                maps.push((task.session.clone(), prepared, task.points_version))
            }
            Err(problem) => bad.push(BadTask {
                index: task.index,
                session: task.session.clone(),
                problem,
            }),
        }
    }
    JobError::check_tasks(job, plan.tasks.len(), bad)?;
    let _lock = lake.lock_site(&plan.site).map_err(StageError::from)?;
    let refs: Vec<(SessionId, &Prepared, i64)> =
        maps.iter().map(|(s, m, v)| (s.clone(), m, *v)).collect();
    let version = if refs.is_empty() {
        None
    } else {
        Some(publish_prep(lake, &plan.site, &refs, &plan.params)?)
    };
    files.mark_committed("prepared_version", version)?;
    Ok(PrepJobReport {
        sessions: plan.tasks.iter().map(|t| t.session.clone()).collect(),
        skipped: 0,
        prepared_version: version,
        seconds: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{SceneParams, scene};
    use lts_lake::jobs::{COMMITTED_FILE, PLAN_FILE};

    /// Writes session `k` of `site`: a sampled 20 m scene seen from one sensor position.
    fn add_session(lake: &Lake, site: &SiteId, k: usize, replace: bool) -> SessionId {
        let session = SessionId::new(format!("s{k:02}")).expect("session id");
        let p = SceneParams {
            size_m: 20.0,
            points: 6000,
            ..SceneParams::default()
        };
        let xyz = scene(&p, 1 + k as u64 + if replace { 10 } else { 0 }).points;
        lts_lake::testing::commit_points_session(
            lake,
            site,
            &session,
            xyz,
            k as i64,
            [0.0, 0.0, 1.8],
            replace,
        )
        .expect("session");
        session
    }

    fn job(name: &str) -> JobId {
        JobId::new(name).expect("job id")
    }

    #[test]
    fn sharded_prep_equals_prep_bit_for_bit() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        let site = SiteId::new("lot").expect("site");
        let ids: Vec<SessionId> = (0..3)
            .map(|k| add_session(&lake, &site, k, false))
            .collect();
        let cfg = PrepConfig::default();
        let j = job("prep1");

        assert!(matches!(
            plan_prep(&lake, &SiteId::new("empty").expect("site"), &cfg, &job("e")),
            Err(PrepJobError::NoSessions { .. })
        ));
        let plan = plan_prep(&lake, &site, &cfg, &j).expect("plan");
        let planned: Vec<SessionId> = plan.tasks.iter().map(|t| t.session.clone()).collect();
        assert_eq!(planned, ids);
        let files = lake.job_files(&j);
        let on_disk: serde_json::Value = files.read_json(PLAN_FILE).expect("plan.json");
        assert_eq!(on_disk["kind"], "prep", "the plan's kind, as before");
        assert_eq!(files.plan_kind().expect("kind"), JobKind::Prep);
        assert_eq!(read_prep_plan(&lake, &j).expect("read back"), plan);
        assert!(matches!(
            plan_prep(&lake, &site, &cfg, &j),
            Err(PrepJobError::Job(JobError::AlreadyPlanned { .. }))
        ));
        assert!(matches!(
            run_prep_tasks(&lake, &j, 0, 0, &lts_core::NoProgress),
            Err(PrepJobError::Job(JobError::BadWorker { .. }))
        ));

        let rep = run_prep_tasks(&lake, &j, 1, 2, &lts_core::NoProgress).expect("worker 1");
        assert_eq!(rep.sessions, [ids[1].clone()]);
        match commit_prep(&lake, &j) {
            Err(PrepJobError::Job(e @ JobError::TasksMissing { .. })) => {
                let text = e.to_string();
                assert!(
                    text.contains(
                        "2 of 3 tasks are missing or damaged: 0 (s00: missing), 2 (s02: missing)"
                    ),
                    "{text}"
                );
            }
            other => panic!("{other:?}"),
        }
        run_prep_tasks(&lake, &j, 0, 2, &lts_core::NoProgress).expect("worker 0");
        let again = run_prep_tasks(&lake, &j, 0, 2, &lts_core::NoProgress).expect("worker 0 again");
        assert_eq!((again.sessions.len(), again.skipped), (0, 2));
        let done = commit_prep(&lake, &j).expect("commit");
        assert_eq!(done.sessions, ids);
        let version = done.prepared_version.expect("a prepared version");
        let marker: serde_json::Value = files.read_json(COMMITTED_FILE).expect("marker");
        assert_eq!(marker["prepared_version"], version);
        assert!(matches!(
            commit_prep(&lake, &j),
            Err(PrepJobError::Job(JobError::AlreadyCommitted { .. }))
        ));
        for id in &ids {
            let got = lake.read_prepared(&site, id).expect("prepared");
            let (prepared, _) = compute_prep(&lake, &site, id, &cfg).expect("prep");
            let want = &prepared.map;
            let bits =
                |v: &[[f32; 3]]| -> Vec<u32> { v.iter().flatten().map(|x| x.to_bits()).collect() };
            assert!(bits(&got.xyz) == bits(&want.xyz), "{id}: points differ");
            assert!(
                bits(&got.normal) == bits(&want.normal),
                "{id}: normals differ"
            );
            assert!(
                got.ground == want.ground && got.outlier == want.outlier,
                "{id}: flags differ"
            );
            let r = lake.session(&site, id).expect("catalog").expect("record");
            assert!(!needs_prep(&r, &cfg), "{id}");
            // The choices recorded at the commit are those the worker made.
            let stage: lts_lake::stages::PrepStage = r.stage("prep").expect("prep stage");
            assert_eq!(stage.density, prepared.derived.density, "{id}");
            assert_eq!(stage.chosen, prepared.derived.chosen, "{id}");
            assert_eq!(stage.chosen.len(), 2, "{id}: {:?}", stage.chosen);
        }
        // Every session is prepared: a new plan has no task, and commits nothing.
        let empty = plan_prep(&lake, &site, &cfg, &job("prep2")).expect("plan 2");
        assert!(empty.tasks.is_empty());
        let none = commit_prep(&lake, &job("prep2")).expect("commit 2");
        assert_eq!(none.prepared_version, None);

        // A session replaced after the plan is refused.
        add_session(&lake, &site, 0, true);
        let j4 = job("prep4");
        plan_prep(&lake, &site, &cfg, &j4).expect("plan 4");
        add_session(&lake, &site, 0, true);
        match run_prep_tasks(&lake, &j4, 0, 1, &lts_core::NoProgress) {
            Err(e @ PrepJobError::SessionChanged { .. }) => {
                assert!(
                    e.to_string().contains("changed since the job was planned"),
                    "{e}"
                )
            }
            other => panic!("{other:?}"),
        }

        // A job of another kind is refused, naming both kinds.
        let j5 = job("label1");
        lake.job_files(&j5)
            .write(PLAN_FILE, b"{\"kind\": \"label\", \"job\": \"label1\"}")
            .expect("plan");
        match read_prep_plan(&lake, &j5) {
            Err(PrepJobError::Job(e @ JobError::WrongKind { .. })) => {
                assert_eq!(e.to_string(), "job label1: a label job, not a prep job")
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            run_prep_tasks(&lake, &job("nope"), 0, 1, &lts_core::NoProgress),
            Err(PrepJobError::Job(JobError::NoSuchJob { .. }))
        ));
    }
}
