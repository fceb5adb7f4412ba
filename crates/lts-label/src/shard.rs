//! Labelling as a sharded job: [`plan_labels`] writes a deterministic list of tasks into the
//! lake (`_lts/jobs/<job>/`: one task per session and tile, the sessions' coverage maps, and the
//! inputs' fingerprints); [`run_tasks`] runs one worker's share of them anywhere (a Kubernetes
//! Indexed Job, a Slurm array, plain processes), each task into a file of its own name, so a
//! retried task overwrites only itself; [`commit_labels`] publishes every task's result in one
//! commit of the labels table (then the sessions table), and refuses, naming them, when tasks
//! are missing.
//!
//! A task labels the points of one session inside one tile against every other session's
//! points inside the tile grown by a margin of the capped distance (plus 1 cm), with the
//! sessions' whole coverage maps: every nearest neighbour within the cap lies inside, so the
//! result equals the unsharded labelling bit for bit. A worker reads the sessions whole from the
//! lake (it does not prune row groups), sorts their points into tiles once, and runs its share
//! tile by tile, building each other session's index of a grown tile once for all the tile's
//! tasks it has.

use std::collections::BTreeMap;

use lts_core::{JobId, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::jobs::{
    COMMITTED_FILE, JobFileError, JobFiles, PLAN_FILE, TASK_HEADER, check_task_header, fnv1a,
    share, task_file, task_header,
};
use serde::{Deserialize, Serialize};

use crate::coverage::Coverage;
use crate::labels::{LabelParams, SessionLabels, merge_distances, observed_coverage};
use crate::nn::GridIndex;
use crate::stage::{LabelReport, LabelStageError, RunInputs, publish, run_inputs};

const MAGIC: &[u8; 8] = b"LTSTASK1";
/// Bytes of one labelled point in a task's output.
const RECORD: usize = 4 + 4 + 4 + 2;

/// One task: the points of session `session` (index into the plan's sessions) in tile `tile`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelTask {
    /// Position in the plan (the task's file name).
    pub index: usize,
    /// Index of the session whose points it labels.
    pub session: usize,
    /// Tile (ix, iy): x in [ix, ix + 1) * tile size, likewise y, in the reference frame.
    pub tile: [i64; 2],
    /// Points it labels.
    pub points: usize,
}

/// A planned labelling job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelPlan {
    /// Always `label`.
    pub kind: String,
    /// The job.
    pub job: JobId,
    /// The site.
    pub site: SiteId,
    /// The sessions, in index order (as a run of `lts label` would order them).
    pub sessions: Vec<SessionId>,
    /// Each session's input fingerprint when planned: a task or commit refuses a site that
    /// changed since.
    pub fingerprints: Vec<String>,
    /// The labelling parameters.
    pub params: LabelParams,
    /// Tile edge, metres.
    pub tile_size_m: f32,
    /// How far around its tile a task reads the other sessions, metres.
    pub margin_m: f32,
    /// The tasks, in order (session, then tile row, then column).
    pub tasks: Vec<LabelTask>,
    /// When it was planned.
    pub created_at: String,
    /// A hash of the plan's content, written into every task's output.
    pub plan_hash: u64,
}

/// What a worker did.
#[derive(Debug, Clone, Serialize)]
pub struct TaskReport {
    /// Tasks of this worker's share that it ran now.
    pub ran: Vec<usize>,
    /// Tasks of its share whose output was already there (a retried worker skips them).
    pub skipped: Vec<usize>,
    /// Points labelled now.
    pub points: u64,
    /// Seconds.
    pub seconds: f64,
}

/// Why a job step failed.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    /// The labelling refused.
    #[error(transparent)]
    Stage(#[from] LabelStageError),
    /// A file of the job.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The job cannot go on.
    #[error("job {job}: {message}")]
    Job {
        /// The job.
        job: JobId,
        /// Why.
        message: String,
    },
}

impl From<JobFileError> for ShardError {
    fn from(e: JobFileError) -> Self {
        ShardError::File {
            path: e.path,
            message: e.message,
        }
    }
}

fn tile_of(p: [f32; 3], size: f32) -> [i64; 2] {
    [(p[0] / size).floor() as i64, (p[1] / size).floor() as i64]
}

fn coverage_file(k: usize) -> String {
    format!("coverage/{k:04}.json")
}

/// Plans labelling `site` as job `job`: one task per session and `tile_size_m` tile that holds
/// points of it. Writes the coverage maps, then the plan (last: a folder without a plan is no
/// job). The job must not exist yet.
pub fn plan_labels(
    lake: &Lake,
    site: &SiteId,
    params: &LabelParams,
    tile_size_m: f32,
    job: &JobId,
) -> Result<LabelPlan, ShardError> {
    if !(tile_size_m.is_finite() && tile_size_m > 0.0) {
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!("tile size {tile_size_m}: want a positive number of metres"),
        });
    }
    params.validate().map_err(LabelStageError::from)?;
    let files = lake.job_files(job);
    if files.exists(PLAN_FILE)? {
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!(
                "already planned in {}; choose another name",
                files.location("")
            ),
        });
    }
    let _lock = lake.lock_site(site).map_err(LabelStageError::from)?;
    let run = run_inputs(lake, site, params, false)?;
    let inputs = run.as_inputs();
    for (k, (s, i)) in inputs.iter().zip(&run.inputs).enumerate() {
        let cov = observed_coverage(s, &i.observed, params);
        files.write_json(&coverage_file(k), &cov)?;
    }
    let mut tasks = Vec::new();
    for (k, s) in inputs.iter().enumerate() {
        let mut counts: BTreeMap<(i64, i64), usize> = BTreeMap::new();
        for p in s.points {
            let [ix, iy] = tile_of(*p, tile_size_m);
            *counts.entry((iy, ix)).or_default() += 1;
        }
        for ((iy, ix), n) in counts {
            tasks.push(LabelTask {
                index: tasks.len(),
                session: k,
                tile: [ix, iy],
                points: n,
            });
        }
    }
    let mut plan = LabelPlan {
        kind: "label".into(),
        job: job.clone(),
        site: site.clone(),
        sessions: run.ids.clone(),
        fingerprints: run.fingerprints(),
        params: *params,
        tile_size_m,
        margin_m: params.max_distance_m + 0.01,
        tasks,
        created_at: chrono::Utc::now().to_rfc3339(),
        plan_hash: 0,
    };
    let bytes = serde_json::to_vec(&plan).map_err(|e| ShardError::File {
        path: files.location(PLAN_FILE),
        message: e.to_string(),
    })?;
    plan.plan_hash = fnv1a(&bytes);
    files.write_json(PLAN_FILE, &plan)?;
    Ok(plan)
}

/// Reads job `job`'s plan.
pub fn read_plan(lake: &Lake, job: &JobId) -> Result<LabelPlan, ShardError> {
    let files = lake.job_files(job);
    if !files.exists(PLAN_FILE)? {
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!("no such job ({} is missing)", files.location(PLAN_FILE)),
        });
    }
    Ok(files.read_json(PLAN_FILE)?)
}

/// The site's inputs, checked against the plan: the same sessions with the same fingerprints.
fn checked_inputs(lake: &Lake, plan: &LabelPlan) -> Result<RunInputs, ShardError> {
    let run = run_inputs(lake, &plan.site, &plan.params, false)?;
    if run.ids != plan.sessions || run.fingerprints() != plan.fingerprints {
        return Err(ShardError::Job {
            job: plan.job.clone(),
            message: format!(
                "site {} changed since the job was planned (sessions then: {}; now: {}); plan a new job",
                plan.site,
                plan.sessions
                    .iter()
                    .map(|s| s.to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                run.ids
                    .iter()
                    .map(|s| s.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    Ok(run)
}

/// One task's result: per labelled point, its index among the session's points and its state.
struct TaskOutput {
    idx: Vec<u32>,
    state: SessionLabels,
}

fn encode(plan: &LabelPlan, task: &LabelTask, out: &TaskOutput) -> Vec<u8> {
    let n = out.idx.len();
    let mut b = task_header(MAGIC, plan.plan_hash, task.index, n);
    b.reserve(n * RECORD);
    for i in 0..n {
        b.extend_from_slice(&out.idx[i].to_le_bytes());
        b.extend_from_slice(&out.state.max_d[i].to_le_bytes());
        b.extend_from_slice(&out.state.argmax[i].to_le_bytes());
        b.extend_from_slice(&out.state.n_sessions[i].to_le_bytes());
    }
    b
}

/// Reads a task's output; an error says what is wrong with it (missing, short, another plan's).
fn decode(files: &JobFiles, plan: &LabelPlan, task: &LabelTask) -> Result<TaskOutput, String> {
    let b = files.read(&task_file(task.index)).map_err(|e| e.message)?;
    let n = check_task_header(&b, MAGIC, plan.plan_hash, task.index)?;
    if n != task.points || b.len() != TASK_HEADER + n * RECORD {
        return Err(format!(
            "holds {} bytes for {n} points; the plan says {} points",
            b.len(),
            task.points
        ));
    }
    let mut out = TaskOutput {
        idx: Vec::with_capacity(n),
        state: SessionLabels {
            max_d: Vec::with_capacity(n),
            argmax: Vec::with_capacity(n),
            n_sessions: Vec::with_capacity(n),
        },
    };
    for r in b[TASK_HEADER..].chunks_exact(RECORD) {
        let f4 = |o: usize| [r[o], r[o + 1], r[o + 2], r[o + 3]];
        out.idx.push(u32::from_le_bytes(f4(0)));
        out.state.max_d.push(f32::from_le_bytes(f4(4)));
        out.state.argmax.push(i32::from_le_bytes(f4(8)));
        out.state
            .n_sessions
            .push(u16::from_le_bytes([r[12], r[13]]));
    }
    Ok(out)
}

/// Each session's points by tile: for every tile, the indices of its points in ascending order.
type Tiles = BTreeMap<[i64; 2], Vec<u32>>;

/// Sorts every session's points into tiles of `size` once, so that a task reads its tile and
/// its margin from the few tiles they touch rather than from the whole sessions.
fn tiles_of(run: &RunInputs, size: f32) -> Vec<Tiles> {
    use rayon::prelude::*;
    run.inputs
        .par_iter()
        .map(|input| {
            let mut tiles = Tiles::new();
            for (i, p) in input.points.iter().enumerate() {
                tiles.entry(tile_of(*p, size)).or_default().push(i as u32);
            }
            tiles
        })
        .collect()
}

/// The other sessions' indices over one grown tile, kept while a worker runs that tile's tasks
/// (the index of session j over a tile is the same for every session's task of the tile).
#[derive(Default)]
struct TileIndices {
    tile: Option<[i64; 2]>,
    by_session: Vec<Option<GridIndex>>,
}

/// Runs one task: session `task.session`'s points in its tile against the other sessions.
fn run_task(
    plan: &LabelPlan,
    task: &LabelTask,
    run: &RunInputs,
    tiles: &[Tiles],
    coverage: &[Coverage],
    cache: &mut TileIndices,
) -> TaskOutput {
    let size = plan.tile_size_m;
    let k = task.session;
    let pts = &run.inputs[k].points;
    let idx: Vec<u32> = tiles[k].get(&task.tile).cloned().unwrap_or_default();
    let query: Vec<[f32; 3]> = idx.iter().map(|&i| pts[i as usize]).collect();
    let (x0, y0) = (task.tile[0] as f32 * size, task.tile[1] as f32 * size);
    let m = plan.margin_m;
    let (lo, hi) = ([x0 - m, y0 - m], [x0 + size + m, y0 + size + m]);
    let ([tx0, ty0], [tx1, ty1]) = (
        tile_of([lo[0], lo[1], 0.0], size),
        tile_of([hi[0], hi[1], 0.0], size),
    );
    if cache.tile != Some(task.tile) {
        cache.tile = Some(task.tile);
        cache.by_session = (0..run.inputs.len()).map(|_| None).collect();
    }
    let mut state = SessionLabels::new(query.len());
    for (j, input) in run.inputs.iter().enumerate() {
        if j == k {
            continue;
        }
        let index = cache.by_session[j].get_or_insert_with(|| {
            // The points of the tiles the grown tile touches, in the session's order, then
            // those inside it: the same points, in the same order, as a filter of the whole
            // session.
            let mut cand: Vec<u32> = tiles[j]
                .range([tx0, ty0]..=[tx1, ty1])
                .filter(|(t, _)| (ty0..=ty1).contains(&t[1]))
                .flat_map(|(_, v)| v.iter().copied())
                .collect();
            cand.sort_unstable();
            let near: Vec<[f32; 3]> = cand
                .into_iter()
                .map(|i| input.points[i as usize])
                .filter(|p| p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1])
                .collect();
            GridIndex::build(&near, plan.params.max_distance_m, plan.params.nn_cell_m)
        });
        merge_distances(&mut state, index, &coverage[j], &query, j as i32);
    }
    TaskOutput { idx, state }
}

/// Runs the share `index` of `count` workers of job `job`: every task whose position modulo
/// `count` is `index`, skipping those whose output is already there and valid. `on_task` is
/// called after each task with (tasks done, tasks of the share).
pub fn run_tasks(
    lake: &Lake,
    job: &JobId,
    index: usize,
    count: usize,
    on_task: &mut dyn FnMut(usize, usize),
) -> Result<TaskReport, ShardError> {
    let start = std::time::Instant::now();
    if count == 0 || index >= count {
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!("worker {index} of {count}: want 0 <= index < count"),
        });
    }
    let plan = read_plan(lake, job)?;
    let files = lake.job_files(job);
    if files.exists(COMMITTED_FILE)? {
        return Err(ShardError::Job {
            job: job.clone(),
            message: "already committed".into(),
        });
    }
    let share: Vec<&LabelTask> = share(plan.tasks.len(), index, count)
        .into_iter()
        .map(|t| &plan.tasks[t])
        .collect();
    let mut report = TaskReport {
        ran: Vec::new(),
        skipped: Vec::new(),
        points: 0,
        seconds: 0.0,
    };
    let todo: Vec<&LabelTask> = share
        .iter()
        .copied()
        .filter(|t| {
            let done = decode(&files, &plan, t).is_ok();
            if done {
                report.skipped.push(t.index);
            }
            !done
        })
        .collect();
    if !todo.is_empty() {
        let run = checked_inputs(lake, &plan)?;
        let coverage: Vec<Coverage> = (0..plan.sessions.len())
            .map(|k| files.read_json(&coverage_file(k)))
            .collect::<Result<_, JobFileError>>()?;
        let tiles = tiles_of(&run, plan.tile_size_m);
        // A tile's tasks one after the other, so that each session's index of the tile is
        // built once for all of them.
        let mut todo = todo;
        todo.sort_by_key(|t| (t.tile, t.session));
        let mut cache = TileIndices::default();
        for t in todo {
            let out = run_task(&plan, t, &run, &tiles, &coverage, &mut cache);
            if out.idx.len() != t.points {
                return Err(ShardError::Job {
                    job: job.clone(),
                    message: format!(
                        "task {}: {} points in its tile, the plan says {}",
                        t.index,
                        out.idx.len(),
                        t.points
                    ),
                });
            }
            files.write(&task_file(t.index), &encode(&plan, t, &out))?;
            report.points += t.points as u64;
            report.ran.push(t.index);
            on_task(report.ran.len() + report.skipped.len(), share.len());
        }
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// Publishes every task's result of job `job` in one commit of the labels table (then the
/// sessions table), as `lts label` would have written them. Refuses, naming them, when tasks are
/// missing or damaged, and when the site changed since the plan.
pub fn commit_labels(lake: &Lake, job: &JobId) -> Result<LabelReport, ShardError> {
    let start = std::time::Instant::now();
    let plan = read_plan(lake, job)?;
    let files = lake.job_files(job);
    if files.exists(COMMITTED_FILE)? {
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!("already committed ({})", files.location(COMMITTED_FILE)),
        });
    }
    let _lock = lake.lock_site(&plan.site).map_err(LabelStageError::from)?;
    let run = checked_inputs(lake, &plan)?;
    let mut states: Vec<SessionLabels> = run
        .inputs
        .iter()
        .map(|i| SessionLabels::new(i.points.len()))
        .collect();
    let mut filled: Vec<Vec<bool>> = run
        .inputs
        .iter()
        .map(|i| vec![false; i.points.len()])
        .collect();
    let mut bad: Vec<String> = Vec::new();
    for t in &plan.tasks {
        match decode(&files, &plan, t) {
            Ok(out) => {
                let (s, f) = (&mut states[t.session], &mut filled[t.session]);
                for (n, &i) in out.idx.iter().enumerate() {
                    let i = i as usize;
                    if i >= f.len() || f[i] {
                        bad.push(format!("{} (point {i} out of place)", t.index));
                        break;
                    }
                    f[i] = true;
                    s.max_d[i] = out.state.max_d[n];
                    s.argmax[i] = out.state.argmax[n];
                    s.n_sessions[i] = out.state.n_sessions[n];
                }
            }
            Err(why) => bad.push(format!("{} ({why})", t.index)),
        }
    }
    if !bad.is_empty() {
        let shown: Vec<&str> = bad.iter().take(10).map(String::as_str).collect();
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!(
                "{} of {} tasks are missing or damaged: {}{}; run their workers again",
                bad.len(),
                plan.tasks.len(),
                shown.join(", "),
                if bad.len() > shown.len() { ", ..." } else { "" }
            ),
        });
    }
    if let Some(k) = filled.iter().position(|f| f.iter().any(|x| !x)) {
        return Err(ShardError::Job {
            job: job.clone(),
            message: format!("session {}: points no task labelled", plan.sessions[k]),
        });
    }
    let (version, points) = publish(
        lake,
        &plan.site,
        &run,
        &states,
        &plan.params,
        "sharded",
        &[],
    )?;
    files.write_json(
        COMMITTED_FILE,
        &serde_json::json!({ "labels_version": version, "at": chrono::Utc::now().to_rfc3339() }),
    )?;
    Ok(LabelReport {
        sessions: plan.sessions.clone(),
        mode: "sharded".into(),
        added: Vec::new(),
        points,
        labels_version: version,
        seconds: start.elapsed().as_secs_f64(),
    })
}
