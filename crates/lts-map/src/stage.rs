//! The map stage on the lake: the site's map rebuilt from its current labels (or a model's
//! predictions) and committed once, when they changed.
//!
//! A new session changes the labels of the old ones too (a car that has left is dynamic in
//! every session that saw it), so an update fuses every session's labels as the labels table
//! now has them: one read per session, the voxels seen so far and one session in memory.

use std::collections::HashMap;
use std::time::Instant;

use lts_core::{LongTermMap, MapLayer, ModelId, Progress, SessionId, SiteId, Unit};
use lts_lake::Lake;
use lts_lake::stages::RegisterStage;
use serde::Serialize;
use serde_json::{Value, json};

use crate::fuse::{Fuser, MapError, MapParams};

/// Why the map could not be built.
#[derive(Debug, thiserror::Error)]
pub enum MapStageError {
    /// The lake refused.
    #[error(transparent)]
    Lake(#[from] lts_lake::LakeError),
    /// Fusing refused.
    #[error(transparent)]
    Map(#[from] MapError),
    /// The site has nothing to map yet.
    #[error("site {site}: {message}")]
    NotReady {
        /// Site.
        site: SiteId,
        /// Why, and what to run first.
        message: String,
    },
}

/// Where a map's stability comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MapSource {
    /// The automatic labels of the site's last labelling run.
    Labels,
    /// A trained model's predictions of each registered session.
    Predictions(ModelId),
}

impl MapSource {
    /// `labels` or `predictions:MODEL`, as the commit info records it.
    pub fn describe(&self) -> String {
        match self {
            MapSource::Labels => "labels".into(),
            MapSource::Predictions(m) => format!("predictions:{m}"),
        }
    }
}

/// What a map run did.
#[derive(Debug, Clone, Serialize)]
pub struct MapReport {
    /// The sessions fused, in time order.
    pub sessions: Vec<SessionId>,
    /// `labels` or `predictions:MODEL`.
    pub source: String,
    /// Points read.
    pub points: u64,
    /// Voxels kept.
    pub voxels: usize,
    /// Of which long-term stable.
    pub stable: usize,
    /// Of which the latest state of the rest.
    pub latest: usize,
    /// The maps table version that holds this map.
    pub maps_version: i64,
    /// True when the map was already up to date and nothing was written.
    pub up_to_date: bool,
    /// Seconds.
    pub seconds: f64,
}

/// The sessions to fuse, in time order, with the label index list to read them with.
struct Inputs {
    sessions: Vec<SessionId>,
    label_ids: Vec<SessionId>,
    /// The labels table version read (the site's last labelling commit).
    labels_version: Option<i64>,
    fingerprint: Value,
}

fn label_inputs(lake: &Lake, site: &SiteId) -> Result<Inputs, MapStageError> {
    let Some((version, label_ids)) = lake.last_label_run(site)? else {
        return Err(MapStageError::NotReady {
            site: site.clone(),
            message: format!("no labels yet (run lts label --site {site} first)"),
        });
    };
    let sessions = in_time_order(lake, site, &label_ids)?;
    Ok(Inputs {
        fingerprint: json!({ "labels_version": version, "sessions": ids(&sessions) }),
        sessions,
        label_ids,
        labels_version: Some(version),
    })
}

fn prediction_inputs(lake: &Lake, site: &SiteId, model: &ModelId) -> Result<Inputs, MapStageError> {
    let mut with = Vec::new();
    for r in lake.sessions(Some(site))? {
        let registered = r
            .stage::<RegisterStage>("register")
            .is_some_and(|g| g.converged);
        if registered && lake.prediction_models(site, &r.session)?.contains(model) {
            with.push(r.session.clone());
        } else {
            tracing::warn!(
                "session {}: no predictions by model {model}; left out of the map",
                r.session
            );
        }
    }
    if with.is_empty() {
        return Err(MapStageError::NotReady {
            site: site.clone(),
            message: format!(
                "no registered session has predictions by model {model} (run lts predict first)"
            ),
        });
    }
    let sessions = in_time_order(lake, site, &with)?;
    let version = lake.table_version(&lts_lake::schema::PREDICTIONS)?;
    Ok(Inputs {
        fingerprint: json!({ "predictions_version": version, "sessions": ids(&sessions) }),
        sessions,
        label_ids: Vec::new(),
        labels_version: None,
    })
}

fn ids(s: &[SessionId]) -> Vec<String> {
    s.iter().map(|s| s.as_str().to_owned()).collect()
}

/// `sessions` by recording time (then id), each checked to be a session of the site.
fn in_time_order(
    lake: &Lake,
    site: &SiteId,
    sessions: &[SessionId],
) -> Result<Vec<SessionId>, MapStageError> {
    let records = lake.sessions(Some(site))?;
    let mut timed = Vec::with_capacity(sessions.len());
    for s in sessions {
        let r = records
            .iter()
            .find(|r| &r.session == s)
            .ok_or_else(|| MapStageError::NotReady {
                site: site.clone(),
                message: format!(
                    "the labels name session {s}, which the catalog no longer has (run lts label --site {site} again)"
                ),
            })?;
        timed.push((r.recorded_at, s.clone()));
    }
    timed.sort();
    Ok(timed.into_iter().map(|(_, s)| s).collect())
}

/// Builds or updates the map of `site` in one commit of the maps table; nothing is written when
/// the last map was made from the same source, sessions and parameters (unless `force`).
pub fn map_site(
    lake: &Lake,
    site: &SiteId,
    source: &MapSource,
    params: &MapParams,
    force: bool,
    progress: &dyn Progress,
) -> Result<MapReport, MapStageError> {
    let start = Instant::now();
    params.validate()?;
    let _lock = lake.lock_site(site)?;
    let inputs = match source {
        MapSource::Labels => label_inputs(lake, site)?,
        MapSource::Predictions(m) => prediction_inputs(lake, site, m)?,
    };
    let fingerprint = json!({
        "source": source.describe(),
        "inputs": inputs.fingerprint,
        "params": serde_json::to_value(params).unwrap_or(Value::Null),
    });
    if !force
        && let Some(last) = lake.map_commits(site)?.pop()
        && last.info.get("lts.fingerprint") == Some(&fingerprint)
    {
        // Up to date: what the last commit recorded is the report.
        let count = |k: &str| last.info.get(k).and_then(Value::as_u64).unwrap_or(0);
        let (stable, latest) = (count("lts.stable") as usize, count("lts.latest") as usize);
        return Ok(MapReport {
            sessions: last.sessions,
            source: source.describe(),
            points: count("lts.points"),
            voxels: stable + latest,
            stable,
            latest,
            maps_version: last.version,
            up_to_date: true,
            seconds: start.elapsed().as_secs_f64(),
        });
    }
    let (map, points) = fuse_sessions(
        lake,
        site,
        source,
        &inputs.sessions,
        &inputs.label_ids,
        inputs.labels_version,
        params,
        progress,
    )?;
    let (stable, latest) = layer_counts(&map);
    let mut meta: HashMap<String, Value> = HashMap::new();
    meta.insert("lts.fingerprint".into(), fingerprint);
    meta.insert("lts.source".into(), Value::from(source.describe()));
    meta.insert(
        "lts.params".into(),
        serde_json::to_value(params).unwrap_or(Value::Null),
    );
    meta.insert("lts.points".into(), Value::from(points));
    meta.insert("lts.stable".into(), Value::from(stable));
    meta.insert("lts.latest".into(), Value::from(latest));
    let version = lake.write_map(site, &map, &meta)?;
    Ok(report(&map, source, version, points, start))
}

/// The site's current map fused again from what its commit records (source, labels version,
/// sessions, parameters): for `lts verify --repair`, which writes it back only when it hashes as
/// the damaged file was written.
pub fn rebuild_map(lake: &Lake, site: &SiteId) -> Result<LongTermMap, MapStageError> {
    let not = |message: String| MapStageError::NotReady {
        site: site.clone(),
        message,
    };
    let commit = lake
        .map_commits(site)?
        .pop()
        .ok_or_else(|| not("no map commit".into()))?;
    let params =
        commit_params(&commit).ok_or_else(|| not("the map commit records no parameters".into()))?;
    let source = match commit.info.get("lts.source").and_then(Value::as_str) {
        Some("labels") => MapSource::Labels,
        Some(p) if p.starts_with("predictions:") => MapSource::Predictions(
            ModelId::new(&p["predictions:".len()..])
                .map_err(|e| not(format!("the map commit's model: {e}")))?,
        ),
        other => return Err(not(format!("the map commit's source {other:?} is unknown"))),
    };
    let (ids, version) = match source {
        MapSource::Labels => {
            let version = commit
                .info
                .get("lts.fingerprint")
                .and_then(|f| f.pointer("/inputs/labels_version"))
                .and_then(Value::as_i64)
                .ok_or_else(|| not("the map commit records no labels version".into()))?;
            let ids: Vec<SessionId> = lake
                .label_commits()?
                .into_iter()
                .find(|(v, _)| *v == version)
                .map(|(_, m)| lts_lake::listed_sessions(&m))
                .ok_or_else(|| not(format!("labels version {version} is gone from the log")))?;
            (ids, Some(version))
        }
        MapSource::Predictions(_) => (Vec::new(), None),
    };
    let (map, _) = fuse_sessions(
        lake,
        site,
        &source,
        &commit.sessions,
        &ids,
        version,
        &params,
        &lts_core::NoProgress,
    )?;
    Ok(map)
}

/// The parameters a map commit records.
pub fn commit_params(commit: &lts_lake::MapCommit) -> Option<MapParams> {
    commit
        .info
        .get("lts.params")
        .and_then(|v| serde_json::from_value(v.clone()).ok())
}

/// Fuses `sessions` (in time order) from `source`: labels read at `labels_version` with the
/// labelling run's index list `label_ids`, or a model's predictions. Returns the map and the
/// points read.
#[allow(clippy::too_many_arguments)] // where the scores come from, and how they are fused
fn fuse_sessions(
    lake: &Lake,
    site: &SiteId,
    source: &MapSource,
    sessions: &[SessionId],
    label_ids: &[SessionId],
    labels_version: Option<i64>,
    params: &MapParams,
    progress: &dyn Progress,
) -> Result<(LongTermMap, u64), MapStageError> {
    let mut fuser = Fuser::new(*params, sessions.len())?;
    let mut points = 0u64;
    progress.phase("fusing sessions", Some(sessions.len() as u64), Unit::Items);
    for s in sessions {
        progress.status(s.as_str());
        let (xyz, score) = match source {
            MapSource::Labels => {
                let l = lake.read_labels(site, s, label_ids, labels_version)?;
                (l.xyz, l.label)
            }
            MapSource::Predictions(m) => {
                let p = lake.read_predictions(site, s, m)?;
                (p.xyz, p.score)
            }
        };
        points += xyz.len() as u64;
        fuser.add(s, &xyz, &score)?;
        progress.inc(1);
    }
    progress.finish();
    Ok((fuser.finish(), points))
}

fn layer_counts(m: &LongTermMap) -> (usize, usize) {
    let stable = m.layer.iter().filter(|l| **l == MapLayer::Stable).count();
    (stable, m.len() - stable)
}

fn report(
    map: &LongTermMap,
    source: &MapSource,
    version: i64,
    points: u64,
    start: Instant,
) -> MapReport {
    let (stable, latest) = layer_counts(map);
    MapReport {
        sessions: map.sessions.clone(),
        source: source.describe(),
        points,
        voxels: map.len(),
        stable,
        latest,
        maps_version: version,
        up_to_date: false,
        seconds: start.elapsed().as_secs_f64(),
    }
}
