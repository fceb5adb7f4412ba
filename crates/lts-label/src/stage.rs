//! The label stage on the lake: one commit of the labels table per run, incremental when
//! sessions were only added since the last run.

use std::collections::HashMap;

use lts_core::{LabelMap, SessionId, SiteId};
use lts_lake::stages::{LabelStage, PrepStage, RegisterStage};
use lts_lake::{Lake, SessionRecord};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::coverage::Box2;
use crate::labels::{
    LabelParams, PreparedSession, SessionInput, SessionLabels, label_all_prepared,
};
use crate::tiled::{TileOptions, TileStats, label_tiled};

/// Why labelling could not run.
#[derive(Debug, thiserror::Error)]
pub enum LabelStageError {
    /// The lake refused.
    #[error(transparent)]
    Lake(#[from] lts_lake::LakeError),
    /// The algorithm refused.
    #[error(transparent)]
    Label(#[from] crate::labels::LabelError),
    /// A temporary file of the tiled run could not be written or read back.
    #[error("labelling's temporary files: {0}")]
    Spill(String),
    /// The site is not ready.
    #[error("site {site}: {message}")]
    NotReady {
        /// Site.
        site: SiteId,
        /// Why.
        message: String,
    },
}

/// How a labelling run computed its labels; printed (and stored as `lts.mode` in the labels
/// table's commit) as `full`, `incremental` or `sharded`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelMode {
    /// Every session against every other.
    Full,
    /// The sessions added since the last run against the others, the rest updated.
    Incremental,
    /// A sharded job's tasks, committed at once (see [`crate::shard`]).
    Sharded,
}

impl LabelMode {
    /// The mode's name: `full`, `incremental`, `sharded`.
    pub const fn as_str(self) -> &'static str {
        match self {
            LabelMode::Full => "full",
            LabelMode::Incremental => "incremental",
            LabelMode::Sharded => "sharded",
        }
    }
}

impl std::fmt::Display for LabelMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// What a labelling run did.
#[derive(Debug, Clone, Serialize)]
pub struct LabelReport {
    /// Sessions used, in index order.
    pub sessions: Vec<SessionId>,
    /// How the labels were computed.
    pub mode: LabelMode,
    /// Sessions added incrementally (empty for a full run).
    pub added: Vec<SessionId>,
    /// Points labelled per session.
    pub points: Vec<u64>,
    /// The labels table version written.
    pub labels_version: i64,
    /// Seconds.
    pub seconds: f64,
    /// The tiles the run went through (absent for a sharded job's commit).
    pub tiles: Option<TileStats>,
}

/// One session's inputs in the reference frame.
pub(crate) struct Input {
    pub(crate) id: SessionId,
    /// Off-ground, non-outlier points: what is labelled, and the nearest-neighbour targets.
    pub(crate) points: Vec<[f32; 3]>,
    /// Every non-outlier point, ground included: where the session saw something. A new
    /// building stands where the other sessions saw only ground; those sessions covered the place.
    pub(crate) observed: Vec<[f32; 3]>,
    pub(crate) sensors: Vec<[f32; 3]>,
}

/// What the labels table stores of one session: its points with their labels and distances.
fn label_map(s: &SessionLabels, input: &Input, params: &LabelParams) -> LabelMap {
    LabelMap {
        xyz: input.points.clone(),
        label: s.label(params.lambda),
        max_d: s.max_d.clone(),
        argmax: s.argmax.clone(),
        n_sessions: s.n_sessions.clone(),
    }
}

fn fingerprint(r: &SessionRecord, prep: &PrepStage, reg: &RegisterStage) -> String {
    let m: Vec<String> = reg
        .reference_from_session
        .iter()
        .map(|v| format!("{v:e}"))
        .collect();
    format!(
        "points={} prepared={} ref={} T={}",
        r.points_version,
        prep.prepared_version,
        reg.reference,
        m.join(",")
    )
}

/// A point of a session's frame in the reference frame, as every labelling path computes it.
pub(crate) fn to_reference(t: &lts_core::Pose, p: [f32; 3]) -> [f32; 3] {
    let q = t * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    [q.x as f32, q.y as f32, q.z as f32]
}

/// The points of prepared points `m` in the reference frame (`t`, reference from session): the
/// kept ones (off-ground, non-outlier: what is labelled) and the observed ones (every
/// non-outlier, ground included: where the session saw something).
fn reference_points(t: &lts_core::Pose, m: &lts_core::PreparedMap) -> ReferencePoints {
    let to_ref = |i: usize| to_reference(t, m.xyz[i]);
    let kept = m.kept().into_par_iter().map(to_ref).collect();
    let observed: Vec<usize> = (0..m.len()).filter(|&i| !m.outlier[i]).collect();
    let observed = observed.into_par_iter().map(to_ref).collect();
    ReferencePoints {
        kept,
        observed,
        read: m.len(),
    }
}

/// Some of a session's points in the reference frame (see [`RunSessions::chunks`]).
pub(crate) struct ReferencePoints {
    /// Off-ground, non-outlier points: what is labelled, and the nearest-neighbour targets.
    pub(crate) kept: Vec<[f32; 3]>,
    /// Every non-outlier point, ground included.
    pub(crate) observed: Vec<[f32; 3]>,
    /// Prepared points read for these (outliers included).
    pub(crate) read: usize,
}

/// Session `r`'s sensor positions in the reference frame (`reg`), before [`viewpoints`]. A PLY
/// file has no viewpoint: ingest records the world origin as its sensor pose, which is no
/// viewpoint at all (unless poses were given with --poses), and is left out.
fn sensor_positions(
    lake: &Lake,
    r: &SessionRecord,
    reg: &RegisterStage,
) -> Result<Vec<[f32; 3]>, LabelStageError> {
    let t = reg.pose();
    let origin = r.local_frame().origin;
    let ply = !r.sources.is_empty() && r.sources.iter().all(|s| s.format == "ply");
    let no_viewpoint = |p: &lts_core::Pose| {
        let w = p.translation.vector + nalgebra::Vector3::new(origin[0], origin[1], origin[2]);
        ply && w.norm() < 1e-6 && p.rotation.angle() < 1e-9
    };
    Ok(lake
        .read_poses(&r.site, &r.session, None)?
        .iter()
        .filter(|p| !no_viewpoint(&p.local_from_sensor))
        .map(|p| {
            let q = t * p.local_from_sensor;
            let v = q.translation.vector;
            [v.x as f32, v.y as f32, v.z as f32]
        })
        .collect())
}

/// Session `r`'s inputs in the reference frame, from its prepared points `m`.
fn input_from(
    lake: &Lake,
    r: &SessionRecord,
    reg: &RegisterStage,
    sensor_range_m: f32,
    m: &lts_core::PreparedMap,
) -> Result<Input, LabelStageError> {
    let ReferencePoints { kept, observed, .. } = reference_points(&reg.pose(), m);
    let sensors = viewpoints(
        sensor_positions(lake, r, reg)?,
        extend_box(None, &kept),
        sensor_range_m,
    );
    Ok(Input {
        id: r.session.clone(),
        points: kept,
        observed,
        sensors,
    })
}

fn load_input(
    lake: &Lake,
    r: &SessionRecord,
    reg: &RegisterStage,
    sensor_range_m: f32,
) -> Result<Input, LabelStageError> {
    let m = lake.read_prepared(&r.site, &r.session)?;
    input_from(lake, r, reg, sensor_range_m, &m)
}

/// `bounds` (x, y) grown by the points of `points` in order, NaN coordinates skipped after the
/// first point's: the box [`viewpoints`] measures distances to, the same whether the points
/// come at once or in parts.
pub(crate) fn extend_box(mut bounds: Option<Box2>, points: &[[f32; 3]]) -> Option<Box2> {
    for p in points {
        let (lo, hi) = bounds.get_or_insert(([p[0], p[1]], [p[0], p[1]]));
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    bounds
}

/// The sensor positions that can have seen the points bounded by `bounds` (x, y; from
/// [`extend_box`], `None` for no points): those within `range` of the box. A map saved without
/// a viewpoint (a world-frame PLY, a PCD with `VIEWPOINT 0 0 0`) has its "sensor" at the world
/// origin, kilometres away: such positions are not viewpoints, and without any the coverage is
/// the points' own, with no range limit.
fn viewpoints(sensors: Vec<[f32; 3]>, bounds: Option<Box2>, range: f32) -> Vec<[f32; 3]> {
    let Some((lo, hi)) = bounds else {
        return sensors;
    };
    let seen = |s: &[f32; 3]| {
        let dx = (lo[0] - s[0]).max(s[0] - hi[0]).max(0.0);
        let dy = (lo[1] - s[1]).max(s[1] - hi[1]).max(0.0);
        dx.hypot(dy) <= range
    };
    let kept: Vec<[f32; 3]> = sensors.iter().copied().filter(seen).collect();
    if kept.len() < sensors.len() {
        tracing::info!(
            "{} of {} sensor positions lie farther than {range} m from the session's points: \
             taken as a map without viewpoints",
            sensors.len() - kept.len(),
            sensors.len()
        );
    }
    kept
}

struct Previous {
    sessions: Vec<String>,
    fingerprints: Vec<String>,
    params: Value,
}

/// The previous run for `site`: its sessions (in index order), fingerprints and parameters.
fn previous_run(lake: &Lake, site: &SiteId) -> Result<Option<Previous>, LabelStageError> {
    let commits = lake.label_commits()?;
    let last = commits
        .iter()
        .rev()
        .find(|(_, m)| m.get("lts.site").and_then(|v| v.as_str()) == Some(site.as_str()));
    let Some((_, m)) = last else {
        return Ok(None);
    };
    let strings = |k: &str| -> Vec<String> {
        m.get(k)
            .and_then(|v| v.as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|s| s.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default()
    };
    Ok(Some(Previous {
        sessions: strings("lts.sessions"),
        fingerprints: strings("lts.fingerprints"),
        params: m.get("lts.params").cloned().unwrap_or(Value::Null),
    }))
}

/// The sessions a labelling run of a site uses, in index order (the previous run's order,
/// then new sessions by recording time), not yet read.
pub(crate) struct RunSessions {
    ready: Vec<(SessionRecord, PrepStage, RegisterStage)>,
    prev: Option<Previous>,
    params_json: Value,
}

impl RunSessions {
    /// The session ids, in index order.
    pub(crate) fn ids(&self) -> Vec<SessionId> {
        self.ready
            .iter()
            .map(|(r, _, _)| r.session.clone())
            .collect()
    }

    /// Every session's fingerprint, in index order.
    pub(crate) fn fingerprints(&self) -> Vec<String> {
        self.ready
            .iter()
            .map(|(r, p, g)| fingerprint(r, p, g))
            .collect()
    }

    /// Reads session `k`'s inputs in the reference frame.
    pub(crate) fn load(
        &self,
        lake: &Lake,
        k: usize,
        params: &LabelParams,
    ) -> Result<Input, LabelStageError> {
        let (r, _, g) = &self.ready[k];
        load_input(lake, r, g, params.sensor_range_m)
    }

    /// Session `k`'s points in the reference frame, a chunk of whole row groups of at most
    /// `rows` prepared points (at least one row group) at a time, in the order [`Self::load`]
    /// gives them.
    pub(crate) fn chunks<'a>(
        &self,
        lake: &'a Lake,
        k: usize,
        rows: usize,
    ) -> Result<impl Iterator<Item = Result<ReferencePoints, LabelStageError>> + 'a, LabelStageError>
    {
        let (r, _, g) = &self.ready[k];
        let t = g.pose();
        let chunks = lake.prepared_chunks(&r.site, &r.session, rows)?;
        Ok(chunks.map(move |m| Ok(reference_points(&t, &m?))))
    }

    /// Session `k`'s viewpoints in the reference frame, given the box of its kept points
    /// ([`extend_box`]), as [`Self::load`] finds them.
    pub(crate) fn viewpoints(
        &self,
        lake: &Lake,
        k: usize,
        bounds: Option<Box2>,
        params: &LabelParams,
    ) -> Result<Vec<[f32; 3]>, LabelStageError> {
        let (r, _, g) = &self.ready[k];
        Ok(viewpoints(
            sensor_positions(lake, r, g)?,
            bounds,
            params.sensor_range_m,
        ))
    }

    /// Reads session `k`'s inputs in the reference frame through its row groups, and what each
    /// row group holds of them (see [`crate::shard::PlannedGroup`]).
    pub(crate) fn load_grouped(
        &self,
        lake: &Lake,
        k: usize,
        params: &LabelParams,
    ) -> Result<(Input, Vec<crate::shard::PlannedGroup>), LabelStageError> {
        let (r, _, g) = &self.ready[k];
        let groups = lake.prepared_row_groups(&r.site, &r.session)?;
        let m = lake.read_prepared_groups(&r.site, &r.session, &groups)?;
        let input = input_from(lake, r, g, params.sensor_range_m, &m)?;
        let mut planned = Vec::with_capacity(groups.len());
        let (mut row, mut kept_before) = (0usize, 0u64);
        for group in groups {
            let rows = row..row + group.rows as usize;
            let kept = rows
                .clone()
                .filter(|&i| !m.ground[i] && !m.outlier[i])
                .count() as u64;
            let pts = &input.points[kept_before as usize..(kept_before + kept) as usize];
            let bounds = pts.iter().fold(None, |b: Option<[f32; 4]>, p| {
                let [x0, y0, x1, y1] = b.unwrap_or([p[0], p[1], p[0], p[1]]);
                Some([x0.min(p[0]), y0.min(p[1]), x1.max(p[0]), y1.max(p[1])])
            });
            planned.push(crate::shard::PlannedGroup {
                group,
                kept_before,
                kept,
                bounds,
            });
            row = rows.end;
            kept_before += kept;
        }
        Ok((input, planned))
    }

    /// Session `k`'s `reference_from_session`.
    pub(crate) fn pose(&self, k: usize) -> lts_core::Pose {
        self.ready[k].2.pose()
    }

    /// The number of sessions.
    pub(crate) fn len(&self) -> usize {
        self.ready.len()
    }

    /// The labelling parameters' JSON, as the commit records them.
    pub(crate) fn params_json(&self) -> &Value {
        &self.params_json
    }

    /// How many leading sessions keep their stored labels: the previous run's sessions, when
    /// they come first here with the same inputs and parameters and sessions were added after
    /// them. `None`: everything is computed.
    pub(crate) fn reusable(&self) -> Option<usize> {
        let p = self.prev.as_ref()?;
        let fingerprints = self.fingerprints();
        let same = p.params == self.params_json
            && !p.sessions.is_empty()
            && p.sessions.len() < self.ready.len()
            && p.fingerprints.len() == p.sessions.len()
            && p.sessions
                .iter()
                .zip(&p.fingerprints)
                .zip(self.ready.iter().zip(&fingerprints))
                .all(|((s, f), ((r, _, _), g))| s == r.session.as_str() && f == g);
        same.then_some(p.sessions.len())
    }

    /// Reads every session's inputs at once (the repair's recompute).
    fn load_all(self, lake: &Lake, params: &LabelParams) -> Result<RunInputs, LabelStageError> {
        let inputs: Vec<Input> = (0..self.ready.len())
            .map(|k| self.load(lake, k, params))
            .collect::<Result<_, _>>()?;
        Ok(RunInputs {
            ids: self.ids(),
            inputs,
        })
    }
}

/// The sessions of a labelling run with their inputs in the reference frame, all in memory.
pub(crate) struct RunInputs {
    pub(crate) ids: Vec<SessionId>,
    pub(crate) inputs: Vec<Input>,
}

impl RunInputs {
    /// The inputs as the labelling functions take them.
    pub(crate) fn as_inputs(&self) -> Vec<SessionInput<'_>> {
        self.inputs
            .iter()
            .map(|i| SessionInput {
                id: i.id.as_str(),
                points: &i.points,
                coverage_points: &i.points,
                sensor_positions: &i.sensors,
            })
            .collect()
    }
}

/// Finds the sessions a labelling run of `site` uses (the caller holds the site lock): at least
/// two prepared, registered sessions, in index order.
pub(crate) fn run_sessions(
    lake: &Lake,
    site: &SiteId,
    params: &LabelParams,
    force_full: bool,
) -> Result<RunSessions, LabelStageError> {
    let records = lake.sessions(Some(site))?;
    let mut ready: Vec<(SessionRecord, PrepStage, RegisterStage)> = Vec::new();
    for r in &records {
        let (Some(prep), Some(reg)) = (
            r.stage::<PrepStage>("prep"),
            r.stage::<RegisterStage>("register"),
        ) else {
            tracing::warn!(
                "session {}: not prepared and registered; left out of the labels",
                r.session
            );
            continue;
        };
        if !reg.converged {
            tracing::warn!(
                "session {}: its registration failed; left out of the labels",
                r.session
            );
            continue;
        }
        ready.push((r.clone(), prep, reg));
    }
    if ready.len() < 2 {
        return Err(LabelStageError::NotReady {
            site: site.clone(),
            message: format!(
                "labelling needs at least two prepared and registered sessions, the site has {} (of {} sessions)",
                ready.len(),
                records.len()
            ),
        });
    }
    let params_json = serde_json::to_value(params).unwrap_or(Value::Null);
    let prev = if force_full {
        None
    } else {
        previous_run(lake, site)?
    };
    // Index order: the previous run's order, then new sessions by recording time.
    let mut order: Vec<usize> = Vec::new();
    if let Some(p) = &prev {
        for id in &p.sessions {
            if let Some(k) = ready.iter().position(|(r, _, _)| r.session.as_str() == id) {
                order.push(k);
            }
        }
    }
    let mut rest: Vec<usize> = (0..ready.len()).filter(|k| !order.contains(k)).collect();
    rest.sort_by_key(|&k| (ready[k].0.recorded_at, ready[k].0.session.clone()));
    order.extend(rest);
    let ready = order.into_iter().map(|k| ready[k].clone()).collect();
    Ok(RunSessions {
        ready,
        prev,
        params_json,
    })
}

/// Reads what a labelling run of `site` needs, every session at once (the caller holds the
/// site lock).
pub(crate) fn run_inputs(
    lake: &Lake,
    site: &SiteId,
    params: &LabelParams,
    force_full: bool,
) -> Result<RunInputs, LabelStageError> {
    run_sessions(lake, site, params, force_full)?.load_all(lake, params)
}

/// The commit info of a labelling run.
fn commit_meta(
    site: &SiteId,
    ids: &[SessionId],
    fingerprints: Vec<String>,
    params_json: &Value,
    params: &LabelParams,
    mode: LabelMode,
    added: &[SessionId],
) -> HashMap<String, Value> {
    let mut meta: HashMap<String, Value> = HashMap::new();
    meta.insert("lts.site".into(), Value::from(site.as_str()));
    meta.insert(
        "lts.sessions".into(),
        Value::from(ids.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
    );
    meta.insert("lts.fingerprints".into(), Value::from(fingerprints));
    meta.insert("lts.lambda".into(), Value::from(params.lambda as f64));
    meta.insert("lts.params".into(), params_json.clone());
    meta.insert("lts.mode".into(), Value::from(mode.as_str()));
    meta.insert(
        "lts.added".into(),
        Value::from(added.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
    );
    meta
}

/// Commits the labels files `writer` wrote (one commit of the labels table), then records the
/// label stage of every session in the sessions table; returns the labels version.
fn commit_run(
    lake: &Lake,
    site: &SiteId,
    ids: &[SessionId],
    writer: lts_lake::LabelsWriter<'_>,
    meta: &HashMap<String, Value>,
    params: &LabelParams,
    points: &[u64],
) -> Result<i64, LabelStageError> {
    let version = writer.commit(meta)?;
    let done_at = chrono::Utc::now().to_rfc3339();
    lake.update_sessions(site, ids, |r| {
        if let Some(k) = ids.iter().position(|s| s == &r.session) {
            r.set_stage(
                "label",
                &LabelStage {
                    done_at: done_at.clone(),
                    labels_version: version,
                    sessions: ids.iter().map(|s| s.to_string()).collect(),
                    lambda: params.lambda as f64,
                    points: points[k],
                },
            );
        }
    })?;
    Ok(version)
}

/// Writes the labels of a run one session at a time, so that one session is in memory at once:
/// session `k`'s inputs are read, `state(k, n)` gives the state of its `n` labelled points, its
/// labels files are written; then one commit of the labels table and the label stage of every
/// session in the sessions table.
pub(crate) fn publish_sessions<E: From<LabelStageError>>(
    lake: &Lake,
    site: &SiteId,
    run: &RunSessions,
    params: &LabelParams,
    mode: LabelMode,
    state: &mut dyn FnMut(usize, usize) -> Result<SessionLabels, E>,
) -> Result<(i64, Vec<u64>), E> {
    let ids = run.ids();
    let mut writer = lake
        .labels_writer(site, &ids)
        .map_err(LabelStageError::from)?;
    let mut points = Vec::with_capacity(ids.len());
    for k in 0..ids.len() {
        let input = run.load(lake, k, params)?;
        let s = state(k, input.points.len())?;
        let map = label_map(&s, &input, params);
        points.push(map.len() as u64);
        writer.write(k, &map).map_err(LabelStageError::from)?;
    }
    let meta = commit_meta(
        site,
        &ids,
        run.fingerprints(),
        run.params_json(),
        params,
        mode,
        &[],
    );
    let version = commit_run(lake, site, &ids, writer, &meta, params, &points)?;
    Ok((version, points))
}

/// Labels every prepared, registered session of `site`; incremental when the only change since
/// the last run is sessions added after it (same parameters, same inputs for the others).
/// `force_full` recomputes everything (the result is the same, bit for bit).
pub fn label_site(
    lake: &Lake,
    site: &SiteId,
    params: &LabelParams,
    force_full: bool,
) -> Result<LabelReport, LabelStageError> {
    label_site_tiled(
        lake,
        site,
        params,
        force_full,
        &TileOptions::default(),
        &lts_core::NoProgress,
    )
}

/// [`label_site`] with the tiles of `options`, reporting to `progress`. The site is labelled
/// tile by tile ([`crate::tiled`]): memory follows a chunk of a session and one tile's
/// neighbourhood across the sessions, not the sessions' size or the archive's; the labels are those of the whole-site
/// computation, bit for bit.
pub fn label_site_tiled(
    lake: &Lake,
    site: &SiteId,
    params: &LabelParams,
    force_full: bool,
    options: &TileOptions,
    progress: &dyn lts_core::Progress,
) -> Result<LabelReport, LabelStageError> {
    let start = std::time::Instant::now();
    params.validate()?;
    let _lock = lake.lock_site(site)?;
    let run = run_sessions(lake, site, params, force_full)?;
    let ids = run.ids();
    let mut writer = lake.labels_writer(site, &ids)?;
    let done = label_tiled(lake, site, &run, params, options, &mut writer, progress)?;
    let added = match done.mode {
        LabelMode::Incremental => ids[done.kept..].to_vec(),
        _ => Vec::new(),
    };
    let meta = commit_meta(
        site,
        &ids,
        run.fingerprints(),
        &run.params_json,
        params,
        done.mode,
        &added,
    );
    let version = commit_run(lake, site, &ids, writer, &meta, params, &done.points)?;
    Ok(LabelReport {
        sessions: ids,
        mode: done.mode,
        added,
        points: done.points,
        labels_version: version,
        seconds: start.elapsed().as_secs_f64(),
        tiles: Some(done.stats),
    })
}

/// A site's labels: the session ids in index order and one map per session.
pub type StoredLabels = (Vec<SessionId>, Vec<LabelMap>);

/// The labels of `site` as its last labelling run stored them, computed again from scratch (a
/// full run over the same sessions, in the same index order, with the same parameters): the
/// session ids and one map per session, as [`Lake::write_labels`] takes them. `None` when the
/// site was never labelled. The stored labels are not read, so damaged labels files can be
/// rebuilt ([`Lake::restore_labels`]). Fails when a session of that run is no longer prepared
/// and registered.
pub fn recompute_stored_labels(
    lake: &Lake,
    site: &SiteId,
) -> Result<Option<StoredLabels>, LabelStageError> {
    let Some(prev) = previous_run(lake, site)? else {
        return Ok(None);
    };
    let params: LabelParams =
        serde_json::from_value(prev.params.clone()).map_err(|e| LabelStageError::NotReady {
            site: site.clone(),
            message: format!("the last labelling run's parameters do not read back: {e}"),
        })?;
    params.validate()?;
    let run = run_inputs(lake, site, &params, false)?;
    let n = prev.sessions.len();
    let same = run.ids.len() >= n
        && run.ids[..n]
            .iter()
            .zip(&prev.sessions)
            .all(|(a, b)| a.as_str() == b);
    if !same {
        return Err(LabelStageError::NotReady {
            site: site.clone(),
            message: format!(
                "the sessions of the last labelling run ({}) are no longer all prepared and registered",
                prev.sessions.join(", ")
            ),
        });
    }
    let as_inputs = run.as_inputs();
    let prepared: Vec<PreparedSession> = as_inputs[..n]
        .iter()
        .zip(&run.inputs[..n])
        .map(|(s, i)| PreparedSession::with_observed(s, &i.observed, &params))
        .collect();
    let states = label_all_prepared(&as_inputs[..n], &prepared);
    let maps = states
        .iter()
        .zip(&run.inputs[..n])
        .map(|(s, i)| label_map(s, i, &params))
        .collect();
    Ok(Some((run.ids[..n].to_vec(), maps)))
}
