//! Labelling as a sharded job: [`plan_labels`] writes a deterministic list of tasks into the
//! lake (`_lts/jobs/<job>/`: one task per session and tile, the sessions' coverage maps, the
//! inputs' fingerprints, and what each row group of every session's prepared points holds);
//! [`run_tasks`] runs one worker's share of them anywhere (a Kubernetes Indexed Job, a Slurm
//! array, plain processes), each task into a file of its own name, so a retried task overwrites
//! only itself; [`commit_labels`] publishes every task's result in one commit of the labels
//! table (then the sessions table), and refuses, naming them, when tasks are missing.
//!
//! A task labels the points of one session inside one tile against every other session's
//! points inside the tile grown by a margin of the capped distance (plus 1 cm), with the
//! sessions' whole coverage maps: every nearest neighbour within the cap lies inside, so the
//! result equals the unsharded labelling bit for bit. A worker's share is whole tiles, a run of
//! the site's tiles in row order ([`tile_share`]), and it reads from the lake only the row groups
//! whose labelled points (their bounds in the reference frame, from the plan) reach its tiles
//! grown by the margin: its memory follows its part of the site, not the archive. It runs its
//! share tile by tile, building each other session's index of a grown tile once for all the
//! tile's tasks it has. The planner and the commit read one session at a time.

use std::collections::BTreeMap;

use lts_core::{JobId, SessionId, SiteId};
use lts_lake::jobs::{BadTask, JobError, JobFiles, JobKind, JobPlan, TaskProblem, task_header};
use lts_lake::{Lake, RowGroup};
use serde::{Deserialize, Serialize};

use crate::coverage::Coverage;
use crate::labels::{LabelParams, SessionLabels, merge_distances, observed_coverage};
use crate::nn::GridIndex;
use crate::stage::{
    LabelMode, LabelReport, LabelStageError, RunSessions, publish_sessions, run_sessions,
    to_reference,
};
use crate::tiled::{in_grown, margin_for, tile_of};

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

/// A planned labelling job, stored as `plan.json` with `"kind": "label"` before its fields
/// ([`JobKind::Label`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelPlan {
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
    /// Per session (index order), its prepared points' row groups in stored order and what each
    /// holds of the points it labels: what lets a worker read only the row groups near its
    /// tiles. Empty in plans written before it existed (a worker refuses them).
    #[serde(default)]
    pub row_groups: Vec<Vec<PlannedGroup>>,
    /// When it was planned.
    pub created_at: String,
    /// A hash of the plan's content, written into every task's output.
    pub plan_hash: u64,
}

impl JobPlan for LabelPlan {
    const KIND: JobKind = JobKind::Label;
}

/// One row group of a session's prepared points, as a worker reads it: where the points it
/// labels lie in the reference frame and where they start among the session's labelled points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedGroup {
    /// The row group.
    pub group: RowGroup,
    /// The session's labelled points (off the ground, not outliers) before it.
    pub kept_before: u64,
    /// Its labelled points.
    pub kept: u64,
    /// Least x, least y, greatest x, greatest y of its labelled points in the reference frame;
    /// none when it holds none.
    pub bounds: Option<[f32; 4]>,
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
    /// Labelled points of the sessions read from the lake to run them (those of the row groups
    /// near the share's tiles; 0 when nothing ran).
    pub points_read: u64,
    /// Labelled points of every session of the plan: what a worker would read without row
    /// groups.
    pub points_planned: u64,
    /// Seconds.
    pub seconds: f64,
}

/// Why a job step failed.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    /// The labelling refused.
    #[error(transparent)]
    Stage(#[from] LabelStageError),
    /// The job's files, or a step every job has (no plan, already committed, tasks missing...).
    #[error(transparent)]
    Job(#[from] JobError),
    /// The tile size is not a positive number of metres.
    #[error("job {job}: tile size {tile_size_m}: want a positive number of metres")]
    BadTileSize {
        /// The job.
        job: JobId,
        /// The tile size given.
        tile_size_m: f32,
    },
    /// The site's sessions or their inputs changed since the plan.
    #[error(
        "job {job}: site {site} changed since the job was planned (sessions then: {}; now: {}); plan a new job",
        list(.planned),
        list(.now)
    )]
    SiteChanged {
        /// The job.
        job: JobId,
        /// The site.
        site: SiteId,
        /// The sessions when planned.
        planned: Vec<SessionId>,
        /// The sessions now.
        now: Vec<SessionId>,
    },
    /// A task's tile holds another number of points than the plan says.
    #[error("job {job}: task {task}: {found} points in its tile, the plan says {planned}")]
    TilePoints {
        /// The job.
        job: JobId,
        /// The task's position in the plan.
        task: usize,
        /// Points found in its tile.
        found: usize,
        /// Points the plan says it has.
        planned: usize,
    },
    /// The plan has no row-group index (an earlier lts planned it).
    #[error(
        "job {job}: planned by an earlier lts, without the row groups its workers read; plan a new job"
    )]
    NoRowGroups {
        /// The job.
        job: JobId,
    },
    /// Every task's output is there, but some points of a session are in none.
    #[error("job {job}: session {session}: points no task labelled")]
    Unlabelled {
        /// The job.
        job: JobId,
        /// The session.
        session: SessionId,
    },
}

fn list(ids: &[SessionId]) -> String {
    ids.iter()
        .map(SessionId::as_str)
        .collect::<Vec<_>>()
        .join(", ")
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
        return Err(ShardError::BadTileSize {
            job: job.clone(),
            tile_size_m,
        });
    }
    params.validate().map_err(LabelStageError::from)?;
    let files = lake.job_files(job);
    files.check_unplanned()?;
    let _lock = lake.lock_site(site).map_err(LabelStageError::from)?;
    let run = run_sessions(lake, site, params, false)?;
    let mut tasks = Vec::new();
    let mut row_groups = Vec::with_capacity(run.len());
    // One session at a time: its coverage, its tasks and its row groups.
    for k in 0..run.len() {
        let (input, groups) = run.load_grouped(lake, k, params)?;
        let s = crate::labels::SessionInput {
            id: input.id.as_str(),
            points: &input.points,
            coverage_points: &input.points,
            sensor_positions: &input.sensors,
        };
        files.write_json(
            &coverage_file(k),
            &observed_coverage(&s, &input.observed, params),
        )?;
        let mut counts: BTreeMap<(i64, i64), usize> = BTreeMap::new();
        for p in &input.points {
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
        row_groups.push(groups);
    }
    let mut plan = LabelPlan {
        job: job.clone(),
        site: site.clone(),
        sessions: run.ids(),
        fingerprints: run.fingerprints(),
        params: *params,
        tile_size_m,
        margin_m: margin_for(params),
        tasks,
        row_groups,
        created_at: chrono::Utc::now().to_rfc3339(),
        plan_hash: 0,
    };
    plan.plan_hash = files.plan_hash(&plan)?;
    files.write_plan(&plan)?;
    Ok(plan)
}

/// Reads job `job`'s plan; refuses a job that does not exist and one of another kind.
pub fn read_plan(lake: &Lake, job: &JobId) -> Result<LabelPlan, ShardError> {
    Ok(lake.job_files(job).read_plan()?)
}

/// The site's sessions, checked against the plan: the same sessions with the same
/// fingerprints (nothing is read of their points).
fn checked_sessions(lake: &Lake, plan: &LabelPlan) -> Result<RunSessions, ShardError> {
    let run = run_sessions(lake, &plan.site, &plan.params, false)?;
    if run.ids() != plan.sessions || run.fingerprints() != plan.fingerprints {
        return Err(ShardError::SiteChanged {
            job: plan.job.clone(),
            site: plan.site.clone(),
            planned: plan.sessions.clone(),
            now: run.ids(),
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
fn decode(files: &JobFiles, plan: &LabelPlan, task: &LabelTask) -> Result<TaskOutput, TaskProblem> {
    let got = files.read_task(task.index, MAGIC, plan.plan_hash, RECORD, Some(task.points))?;
    let n = got.records();
    let mut out = TaskOutput {
        idx: Vec::with_capacity(n),
        state: SessionLabels {
            max_d: Vec::with_capacity(n),
            argmax: Vec::with_capacity(n),
            n_sessions: Vec::with_capacity(n),
        },
    };
    for r in got.body().chunks_exact(RECORD) {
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

/// The tasks of worker `index` of `count`: whole tiles, the plan's tiles in row order (y, then
/// x) cut into `count` runs of about as many points each, so that a worker's tiles lie
/// together and it reads only the row groups around them. Every task is in exactly one share.
pub fn tile_share(plan: &LabelPlan, index: usize, count: usize) -> Vec<usize> {
    let mut tiles: BTreeMap<(i64, i64), u64> = BTreeMap::new();
    for t in &plan.tasks {
        *tiles.entry((t.tile[1], t.tile[0])).or_default() += t.points as u64;
    }
    let total = tiles.values().sum::<u64>().max(1) as u128;
    let mut before = 0u64;
    let mut owner: BTreeMap<(i64, i64), usize> = BTreeMap::new();
    for (tile, n) in tiles {
        let w = (before as u128 * count as u128 / total) as usize;
        owner.insert(tile, w.min(count.saturating_sub(1)));
        before += n;
    }
    plan.tasks
        .iter()
        .filter(|t| owner.get(&(t.tile[1], t.tile[0])) == Some(&index))
        .map(|t| t.index)
        .collect()
}

/// What a worker holds of one session: the labelled points it read (those of the row groups
/// near its tiles), in the session's order, with their indices among the session's labelled
/// points, and those points by tile.
struct Part {
    idx: Vec<u32>,
    points: Vec<[f32; 3]>,
    /// For every tile, the positions (into `idx` and `points`) of its points, ascending.
    tiles: BTreeMap<[i64; 2], Vec<u32>>,
}

/// Reads of session `k` the row groups whose labelled points reach one of `boxes` (tiles grown
/// by the margin, as least x, least y, greatest x, greatest y), moved into the reference frame.
fn read_part(
    lake: &Lake,
    plan: &LabelPlan,
    run: &RunSessions,
    k: usize,
    boxes: &[[f32; 4]],
) -> Result<Part, ShardError> {
    let touches = |b: &[f32; 4]| {
        boxes
            .iter()
            .any(|g| b[0] <= g[2] && b[2] >= g[0] && b[1] <= g[3] && b[3] >= g[1])
    };
    let wanted: Vec<&PlannedGroup> = plan.row_groups[k]
        .iter()
        .filter(|g| g.bounds.as_ref().is_some_and(touches))
        .collect();
    let groups: Vec<RowGroup> = wanted.iter().map(|g| g.group.clone()).collect();
    let m = lake
        .read_prepared_groups(&plan.site, &plan.sessions[k], &groups)
        .map_err(LabelStageError::from)?;
    let t = run.pose(k);
    let mut part = Part {
        idx: Vec::new(),
        points: Vec::new(),
        tiles: BTreeMap::new(),
    };
    let mut row = 0usize;
    for g in wanted {
        let mut i = g.kept_before;
        for r in row..row + g.group.rows as usize {
            if !m.ground[r] && !m.outlier[r] {
                part.idx.push(i as u32);
                part.points.push(to_reference(&t, m.xyz[r]));
                i += 1;
            }
        }
        if i != g.kept_before + g.kept {
            return Err(LabelStageError::NotReady {
                site: plan.site.clone(),
                message: format!(
                    "session {}: row group {} of {} holds {} labelled points, the plan says {}",
                    plan.sessions[k],
                    g.group.index,
                    g.group.file,
                    i - g.kept_before,
                    g.kept
                ),
            }
            .into());
        }
        row += g.group.rows as usize;
    }
    for (pos, p) in part.points.iter().enumerate() {
        part.tiles
            .entry(tile_of(*p, plan.tile_size_m))
            .or_default()
            .push(pos as u32);
    }
    Ok(part)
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
    parts: &[Part],
    coverage: &[Coverage],
    cache: &mut TileIndices,
) -> TaskOutput {
    let size = plan.tile_size_m;
    let k = task.session;
    let mine: &[u32] = parts[k].tiles.get(&task.tile).map_or(&[], Vec::as_slice);
    let idx: Vec<u32> = mine.iter().map(|&p| parts[k].idx[p as usize]).collect();
    let query: Vec<[f32; 3]> = mine.iter().map(|&p| parts[k].points[p as usize]).collect();
    let (x0, y0) = (task.tile[0] as f32 * size, task.tile[1] as f32 * size);
    let m = plan.margin_m;
    let (lo, hi) = ([x0 - m, y0 - m], [x0 + size + m, y0 + size + m]);
    let ([tx0, ty0], [tx1, ty1]) = (
        tile_of([lo[0], lo[1], 0.0], size),
        tile_of([hi[0], hi[1], 0.0], size),
    );
    if cache.tile != Some(task.tile) {
        cache.tile = Some(task.tile);
        cache.by_session = (0..parts.len()).map(|_| None).collect();
    }
    let mut state = SessionLabels::new(query.len());
    for (j, part) in parts.iter().enumerate() {
        if j == k {
            continue;
        }
        let index = cache.by_session[j].get_or_insert_with(|| {
            // The points of the tiles the grown tile touches, in the session's order, then
            // those inside it: the same points, in the same order, as a filter of the whole
            // session.
            let mut cand: Vec<u32> = part
                .tiles
                .range([tx0, ty0]..=[tx1, ty1])
                .filter(|(t, _)| (ty0..=ty1).contains(&t[1]))
                .flat_map(|(_, v)| v.iter().copied())
                .collect();
            cand.sort_unstable();
            let near: Vec<[f32; 3]> = cand
                .into_iter()
                .map(|p| part.points[p as usize])
                .filter(|p| in_grown(*p, task.tile, size, m))
                .collect();
            GridIndex::build(&near, plan.params.max_distance_m, plan.params.nn_cell_m)
        });
        merge_distances(&mut state, index, &coverage[j], &query, j as i32);
    }
    TaskOutput { idx, state }
}

/// Runs the share `index` of `count` workers of job `job` ([`tile_share`]), skipping the tasks
/// whose output is already there and valid. `progress` counts the share's tasks.
pub fn run_tasks(
    lake: &Lake,
    job: &JobId,
    index: usize,
    count: usize,
    progress: &dyn lts_core::Progress,
) -> Result<TaskReport, ShardError> {
    let start = std::time::Instant::now();
    let files = lake.job_files(job);
    files.check_worker(index, count)?;
    let plan: LabelPlan = files.read_plan()?;
    files.check_uncommitted()?;
    if plan.row_groups.len() != plan.sessions.len() {
        return Err(ShardError::NoRowGroups { job: job.clone() });
    }
    let share: Vec<&LabelTask> = tile_share(&plan, index, count)
        .into_iter()
        .map(|t| &plan.tasks[t])
        .collect();
    progress.phase("tasks", Some(share.len() as u64), lts_core::Unit::Items);
    let mut report = TaskReport {
        ran: Vec::new(),
        skipped: Vec::new(),
        points: 0,
        points_read: 0,
        points_planned: plan.row_groups.iter().flatten().map(|g| g.kept).sum(),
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
        let run = checked_sessions(lake, &plan)?;
        let coverage: Vec<Coverage> = (0..plan.sessions.len())
            .map(|k| files.read_json(&coverage_file(k)))
            .collect::<Result<_, JobError>>()?;
        let (size, m) = (plan.tile_size_m, plan.margin_m);
        let mut boxes: Vec<[f32; 4]> = todo
            .iter()
            .map(|t| {
                let (x0, y0) = (t.tile[0] as f32 * size, t.tile[1] as f32 * size);
                [x0 - m, y0 - m, x0 + size + m, y0 + size + m]
            })
            .collect();
        boxes.dedup();
        let parts: Vec<Part> = (0..plan.sessions.len())
            .map(|k| read_part(lake, &plan, &run, k, &boxes))
            .collect::<Result<_, _>>()?;
        report.points_read = parts.iter().map(|p| p.idx.len() as u64).sum();
        // A tile's tasks one after the other, so that each session's index of the tile is
        // built once for all of them.
        let mut todo = todo;
        todo.sort_by_key(|t| (t.tile, t.session));
        let mut cache = TileIndices::default();
        for t in todo {
            let out = run_task(&plan, t, &parts, &coverage, &mut cache);
            if out.idx.len() != t.points {
                return Err(ShardError::TilePoints {
                    job: job.clone(),
                    task: t.index,
                    found: out.idx.len(),
                    planned: t.points,
                });
            }
            files.write_task(t.index, &encode(&plan, t, &out))?;
            report.points += t.points as u64;
            report.ran.push(t.index);
            progress.position((report.ran.len() + report.skipped.len()) as u64);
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
    let files = lake.job_files(job);
    let plan: LabelPlan = files.read_plan()?;
    files.check_uncommitted()?;
    let _lock = lake.lock_site(&plan.site).map_err(LabelStageError::from)?;
    let run = checked_sessions(lake, &plan)?;
    // Every task's output is checked before anything is written.
    let bad: Vec<BadTask> = plan
        .tasks
        .iter()
        .filter_map(|t| {
            decode(&files, &plan, t).err().map(|problem| BadTask {
                index: t.index,
                session: plan.sessions[t.session].clone(),
                problem,
            })
        })
        .collect();
    JobError::check_tasks(job, plan.tasks.len(), bad)?;
    // Then one session at a time: its tasks' results in its own order.
    let mut state = |k: usize, n: usize| -> Result<SessionLabels, ShardError> {
        let mut s = SessionLabels::new(n);
        let mut filled = vec![false; n];
        let mut bad = Vec::new();
        for t in plan.tasks.iter().filter(|t| t.session == k) {
            let bad_task = |problem| BadTask {
                index: t.index,
                session: plan.sessions[k].clone(),
                problem,
            };
            let out = match decode(&files, &plan, t) {
                Ok(out) => out,
                Err(problem) => {
                    bad.push(bad_task(problem));
                    continue;
                }
            };
            for (m, &i) in out.idx.iter().enumerate() {
                let i = i as usize;
                if i >= n || filled[i] {
                    bad.push(bad_task(TaskProblem::Misplaced { point: i }));
                    break;
                }
                filled[i] = true;
                s.max_d[i] = out.state.max_d[m];
                s.argmax[i] = out.state.argmax[m];
                s.n_sessions[i] = out.state.n_sessions[m];
            }
        }
        JobError::check_tasks(job, plan.tasks.len(), bad)?;
        if filled.iter().any(|f| !f) {
            return Err(ShardError::Unlabelled {
                job: job.clone(),
                session: plan.sessions[k].clone(),
            });
        }
        Ok(s)
    };
    let (version, points) = publish_sessions(
        lake,
        &plan.site,
        &run,
        &plan.params,
        LabelMode::Sharded,
        &mut state,
    )?;
    files.mark_committed("labels_version", Some(version))?;
    Ok(LabelReport {
        sessions: plan.sessions.clone(),
        mode: LabelMode::Sharded,
        added: Vec::new(),
        points,
        labels_version: version,
        seconds: start.elapsed().as_secs_f64(),
        tiles: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::label_site;
    use crate::testutil::bits;
    use lts_lake::jobs::{COMMITTED_FILE, PLAN_FILE};
    use lts_lake::stages::LabelStage;

    fn add_session(lake: &Lake, site: &SiteId, k: usize) -> SessionId {
        crate::testutil::add_session(lake, site, k, &[[0.0, 0.0]])
    }

    fn job(name: &str) -> JobId {
        JobId::new(name).expect("job id")
    }

    #[test]
    fn sharded_labels_equal_a_full_run_bit_for_bit() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        let site = SiteId::new("lot").expect("site");
        let ids: Vec<SessionId> = (0..3).map(|k| add_session(&lake, &site, k)).collect();
        let params = LabelParams::default();
        let j = job("relabel");

        assert!(matches!(
            plan_labels(&lake, &site, &params, 0.0, &j),
            Err(ShardError::BadTileSize { .. })
        ));
        let plan = plan_labels(&lake, &site, &params, 4.0, &j).expect("plan");
        assert_eq!(plan.sessions, ids);
        assert!(plan.tasks.len() > 6, "{} tasks", plan.tasks.len());
        let files = lake.job_files(&j);
        let on_disk: serde_json::Value = files.read_json(PLAN_FILE).expect("plan.json");
        assert_eq!(on_disk["kind"], "label", "the plan's kind, as before");
        assert_eq!(files.plan_kind().expect("kind"), JobKind::Label);
        assert_eq!(read_plan(&lake, &j).expect("read back"), plan);
        assert!(matches!(
            plan_labels(&lake, &site, &params, 4.0, &j),
            Err(ShardError::Job(JobError::AlreadyPlanned { .. }))
        ));
        assert!(matches!(
            read_plan(&lake, &job("nope")),
            Err(ShardError::Job(JobError::NoSuchJob { .. }))
        ));
        assert!(matches!(
            run_tasks(&lake, &j, 2, 2, &lts_core::NoProgress),
            Err(ShardError::Job(JobError::BadWorker { .. }))
        ));

        // Nothing run: the commit names every task.
        match commit_labels(&lake, &j) {
            Err(ShardError::Job(JobError::TasksMissing { tasks, bad, .. })) => {
                assert_eq!((tasks, bad.len()), (plan.tasks.len(), plan.tasks.len()));
                assert!(matches!(bad[0].problem, TaskProblem::Missing));
            }
            other => panic!("{other:?}"),
        }
        let first = run_tasks(&lake, &j, 0, 2, &lts_core::NoProgress).expect("worker 0");
        assert_eq!(first.skipped.len(), 0);
        let again = run_tasks(&lake, &j, 0, 2, &lts_core::NoProgress).expect("worker 0 again");
        assert_eq!((again.ran.len(), again.skipped.len()), (0, first.ran.len()));
        match commit_labels(&lake, &j) {
            Err(ShardError::Job(e @ JobError::TasksMissing { .. })) => {
                let text = e.to_string();
                assert!(text.contains("tasks are missing or damaged"), "{text}");
            }
            other => panic!("{other:?}"),
        }
        run_tasks(&lake, &j, 1, 2, &lts_core::NoProgress).expect("worker 1");
        let rep = commit_labels(&lake, &j).expect("commit");
        assert_eq!(rep.mode, LabelMode::Sharded);
        assert_eq!(rep.mode.to_string(), "sharded");
        assert_eq!(rep.sessions, ids);
        let sharded = rep.labels_version;
        assert!(matches!(
            commit_labels(&lake, &j),
            Err(ShardError::Job(JobError::AlreadyCommitted { .. }))
        ));
        assert!(matches!(
            run_tasks(&lake, &j, 0, 1, &lts_core::NoProgress),
            Err(ShardError::Job(JobError::AlreadyCommitted { .. }))
        ));
        let marker: serde_json::Value = files.read_json(COMMITTED_FILE).expect("committed.json");
        assert_eq!(marker["labels_version"], sharded);
        let rec = lake.session(&site, &ids[0]).expect("catalog").expect("s00");
        let stage: LabelStage = rec.stage("label").expect("label stage");
        assert_eq!(stage.labels_version, sharded);

        let m = lake
            .read_labels(&site, &ids[0], &ids, Some(sharded))
            .expect("labels");
        assert!(
            m.label.iter().any(|l| *l > 0.5) && m.label.iter().any(|l| *l < 0.1),
            "the moved car is dynamic, the facades stable"
        );
        let full = label_site(&lake, &site, &params, true).expect("full run");
        assert_eq!(full.mode, LabelMode::Full);
        assert_eq!(format!("{} labelling", full.mode), "full labelling");
        assert_eq!(
            serde_json::to_value(&full).expect("json")["mode"],
            "full",
            "the report serializes the mode as before"
        );
        assert!(
            bits(&lake, &site, &ids, sharded) == bits(&lake, &site, &ids, full.labels_version),
            "sharded labels differ from the full run"
        );
        let modes: Vec<String> = lake
            .label_commits()
            .expect("commits")
            .iter()
            .filter_map(|(_, m)| {
                m.get("lts.mode")
                    .and_then(|v| v.as_str())
                    .map(str::to_owned)
            })
            .collect();
        assert_eq!(modes, ["sharded", "full"]);

        // A plan of a site that changed since is refused.
        let j2 = job("stale");
        plan_labels(&lake, &site, &params, 4.0, &j2).expect("plan 2");
        add_session(&lake, &site, 3);
        match run_tasks(&lake, &j2, 0, 1, &lts_core::NoProgress) {
            Err(e @ ShardError::SiteChanged { .. }) => {
                let text = e.to_string();
                assert!(
                    text.contains("changed since the job was planned (sessions then: s00, s01, s02; now: s00, s01, s02, s03)"),
                    "{text}"
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn workers_read_only_the_row_groups_near_their_tiles() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        let site = SiteId::new("street").expect("site");
        // A long site: 36 copies of the test scene along y, 133 k points a session, so three
        // row groups a session, each a stretch of the street.
        let copies: Vec<[f32; 2]> = (0..36).map(|i| [0.0, 20.0 * i as f32]).collect();
        let ids: Vec<SessionId> = (0..3)
            .map(|k| crate::testutil::add_session(&lake, &site, k, &copies))
            .collect();
        let params = LabelParams::default();
        let j = job("street");
        let plan = plan_labels(&lake, &site, &params, 25.0, &j).expect("plan");
        assert!(
            plan.row_groups.iter().all(|g| g.len() == 3),
            "{:?}",
            plan.row_groups
        );
        let planned: u64 = plan.row_groups.iter().flatten().map(|g| g.kept).sum();

        // Three workers: whole tiles each, every task in exactly one share.
        let shares: Vec<Vec<usize>> = (0..3).map(|w| tile_share(&plan, w, 3)).collect();
        let mut all: Vec<usize> = shares.iter().flatten().copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..plan.tasks.len()).collect::<Vec<_>>());
        for (a, b) in [(0, 1), (0, 2), (1, 2)] {
            assert!(shares[a].iter().all(|&t| {
                shares[b]
                    .iter()
                    .all(|&u| plan.tasks[t].tile != plan.tasks[u].tile)
            }));
        }
        let reads: Vec<u64> = (0..3)
            .map(|w| {
                let rep = run_tasks(&lake, &j, w, 3, &lts_core::NoProgress).expect("worker");
                assert_eq!(rep.points_planned, planned);
                assert_eq!(rep.ran.len(), shares[w].len());
                rep.points_read
            })
            .collect();
        println!("points read: {reads:?} of {planned}");
        assert!(reads.iter().all(|&r| r <= planned), "{reads:?}");
        assert!(
            reads.iter().any(|&r| (r as f64) < 0.6 * planned as f64),
            "no worker left row groups out: {reads:?} of {planned}"
        );
        let sharded = commit_labels(&lake, &j).expect("commit").labels_version;
        let full = label_site(&lake, &site, &params, true).expect("full run");
        assert!(
            bits(&lake, &site, &ids, sharded) == bits(&lake, &site, &ids, full.labels_version),
            "sharded labels differ from the full run"
        );

        // A plan without the row-group index (an earlier lts) is refused, named.
        let mut old = plan.clone();
        old.row_groups.clear();
        let j2 = job("old");
        let files = lake.job_files(&j2);
        old.job = j2.clone();
        old.plan_hash = files.plan_hash(&old).expect("hash");
        files.write_plan(&old).expect("write plan");
        match run_tasks(&lake, &j2, 0, 1, &lts_core::NoProgress) {
            Err(e @ ShardError::NoRowGroups { .. }) => {
                assert!(e.to_string().contains("plan a new job"), "{e}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn modes_print_and_serialize_as_words() {
        for (m, s) in [
            (LabelMode::Full, "full"),
            (LabelMode::Incremental, "incremental"),
            (LabelMode::Sharded, "sharded"),
        ] {
            assert_eq!(m.to_string(), s);
            assert_eq!(m.as_str(), s);
            assert_eq!(serde_json::to_value(m).expect("json"), s);
            assert_eq!(
                serde_json::from_value::<LabelMode>(s.into()).expect("mode"),
                m
            );
        }
    }
}
