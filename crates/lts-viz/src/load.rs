//! Reading a site from the lake into what the viewer shows.

use chrono::{DateTime, Utc};
use lts_core::{MapLayer, ModelId, Pose, PredictionMap, SessionId, SiteId};
use lts_lake::stages::{LabelStage, PrepStage, RegisterStage};
use lts_lake::{HistoryQuery, HistoryRow, Lake, SessionRecord};

use crate::VizError;

/// What [`load_site`] reads.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// Only this session (the history still covers every session).
    pub session: Option<SessionId>,
    /// Tile side of the history, metres.
    pub tile_m: f64,
    /// Labels at or above this count as unstable in the history.
    pub threshold: f64,
    /// Keep at most this many points per layer (see [`crate::decimate`]), so that a large
    /// archive is not held whole in memory; None keeps every point.
    pub max_points: Option<usize>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            session: None,
            tile_m: 10.0,
            threshold: 0.5,
            max_points: None,
        }
    }
}

/// The frame a session's layers are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame {
    /// The site's reference session (registered, or the reference itself).
    Reference,
    /// The session's own local frame (not registered yet, or the registration failed).
    Session,
}

/// What a point layer holds.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum LayerKind {
    /// Kept (off-ground, non-outlier) points with their labels.
    Labels,
    /// Points without a value: kept points of an unlabelled session, or all points of an
    /// unprepared one.
    Points,
    /// Ground points.
    Ground,
    /// Statistical outliers.
    Outliers,
    /// A model's predictions.
    Prediction(ModelId),
    /// The site's long-term map, one of its layers (`lts map`).
    Map(MapLayer),
}

impl LayerKind {
    /// The entity path below `site/<session>/`.
    pub fn entity_suffix(&self) -> String {
        match self {
            LayerKind::Labels => "labels".into(),
            LayerKind::Points => "points".into(),
            LayerKind::Ground => "ground".into(),
            LayerKind::Outliers => "outliers".into(),
            LayerKind::Prediction(m) => format!("prediction/{m}"),
            LayerKind::Map(l) => l.as_str().into(),
        }
    }
}

/// One set of points of a session.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    /// What it is.
    pub kind: LayerKind,
    /// Positions (site-local metres, in the session's [`Frame`]).
    pub xyz: Vec<[f32; 3]>,
    /// A value in `[0, 1]` per point (label or score) that colours it; None: a neutral colour.
    pub values: Option<Vec<f32>>,
    /// Points the lake holds for the layer (more than `xyz` holds when decimated at load).
    pub total: usize,
}

impl Layer {
    /// A layer of all its points.
    pub fn new(kind: LayerKind, xyz: Vec<[f32; 3]>, values: Option<Vec<f32>>) -> Self {
        let total = xyz.len();
        Self {
            kind,
            xyz,
            values,
            total,
        }
    }

    /// Keeps at most `max` points, as [`crate::decimate`] picks them (`total` is unchanged).
    pub fn decimate(&mut self, max: Option<usize>) {
        if max.is_some_and(|m| m < self.xyz.len()) {
            let idx = crate::decimate::indices(self.xyz.len(), max);
            self.xyz = crate::decimate::select(&self.xyz, &idx);
            if let Some(v) = &mut self.values {
                *v = crate::decimate::select(v, &idx);
            }
        }
    }
}

/// One line of what a job did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobLine {
    /// A warning (a stage missing or failed) rather than information.
    pub warning: bool,
    /// The text.
    pub text: String,
}

impl JobLine {
    fn info(text: String) -> Self {
        Self {
            warning: false,
            text,
        }
    }

    fn warn(text: String) -> Self {
        Self {
            warning: true,
            text,
        }
    }
}

/// One session as the viewer shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionData {
    /// The session.
    pub id: SessionId,
    /// Its position among all sessions of the site in time order (0 = first recorded).
    pub index: usize,
    /// When it was recorded.
    pub recorded_at: DateTime<Utc>,
    /// The frame of its layers and trajectory.
    pub frame: Frame,
    /// Its point layers.
    pub layers: Vec<Layer>,
    /// Sensor positions, in scan order.
    pub trajectory: Vec<[f32; 3]>,
    /// What each job did, in stage order (ingest, prep, register, label, predict, label runs).
    pub jobs: Vec<JobLine>,
}

/// A site as the viewer shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteData {
    /// The site.
    pub site: SiteId,
    /// World coordinates of the site's local origin (positions are relative to it).
    pub origin: [f64; 3],
    /// The reference session, when the site is registered.
    pub reference: Option<String>,
    /// Sessions shown, in time order.
    pub sessions: Vec<SessionData>,
    /// Every session of the site in the lake, in time order, with its recording time (the
    /// history covers them all, also when only one is shown).
    pub site_sessions: Vec<(SessionId, DateTime<Utc>)>,
    /// Per tile and labelled session, in time order within a tile.
    pub history: Vec<HistoryRow>,
    /// Tile side of the history, metres.
    pub tile_m: f64,
    /// The site's long-term map, its stable and latest layers, when `lts map` has run.
    pub map: Vec<Layer>,
    /// What is missing or doubtful (no labels yet, a failed registration...), one line each.
    pub warnings: Vec<String>,
}

impl SiteData {
    /// The session with this id, if shown.
    pub fn session(&self, id: &str) -> Option<&SessionData> {
        self.sessions.iter().find(|s| s.id.as_str() == id)
    }
}

fn apply(t: &Pose, p: [f32; 3]) -> [f32; 3] {
    let q = t * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    [q.x as f32, q.y as f32, q.z as f32]
}

fn thousands(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(' ');
        }
        out.push(c);
    }
    out
}

fn ingest_line(r: &SessionRecord) -> JobLine {
    let bytes: u64 = r.sources.iter().map(|s| s.size_bytes).sum();
    let names: Vec<&str> = r
        .sources
        .iter()
        .map(|s| {
            std::path::Path::new(&s.path)
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or(s.path.as_str())
        })
        .collect();
    let shown = if names.len() > 3 {
        format!("{}, ... ({} files)", names[..3].join(", "), names.len())
    } else {
        names.join(", ")
    };
    let mut text = format!(
        "{} ingest: {} points from {} scans ({} input points{}), {} ({:.1} MB), recorded {}",
        r.session,
        thousands(r.num_points),
        r.num_scans,
        thousands(r.num_input_points),
        r.voxel_m
            .map(|v| format!(", {v} m voxels"))
            .unwrap_or_default(),
        shown,
        bytes as f64 / 1e6,
        r.recorded_at.to_rfc3339(),
    );
    if !r.skipped.is_empty() {
        text.push_str(&format!(
            "; {} clouds skipped ({})",
            r.skipped.len(),
            r.skipped[0].reason
        ));
    }
    JobLine {
        warning: !r.skipped.is_empty(),
        text,
    }
}

fn prep_line(r: &SessionRecord, p: &PrepStage) -> JobLine {
    let n = r.num_points.max(1) as f64;
    JobLine::info(format!(
        "{} prep: {} ground points ({:.1} %), {} outliers ({:.2} %), {} kept; done {}",
        r.session,
        thousands(p.ground_points),
        100.0 * p.ground_points as f64 / n,
        thousands(p.outliers),
        100.0 * p.outliers as f64 / n,
        thousands(r.num_points.saturating_sub(p.ground_points + p.outliers)),
        p.done_at,
    ))
}

fn register_line(r: &SessionRecord, g: &RegisterStage) -> JobLine {
    let pose = g.pose();
    let t = pose.translation.vector;
    let (_, _, yaw) = pose.rotation.euler_angles();
    let text = format!(
        "{} register to {}: {}, rmse {:.1} mm, inliers {:.1} %, offset ({:.3}, {:.3}, {:.3}) m, yaw {:.3} deg, {}; done {}",
        r.session,
        g.reference,
        g.method,
        g.rmse_m * 1000.0,
        g.inlier_ratio * 100.0,
        t.x,
        t.y,
        t.z,
        yaw.to_degrees(),
        if g.converged {
            "converged"
        } else {
            "NOT converged (shown in its own frame)"
        },
        g.done_at,
    );
    if g.converged {
        JobLine::info(text)
    } else {
        JobLine::warn(text)
    }
}

fn label_line(r: &SessionRecord, l: &LabelStage) -> JobLine {
    JobLine::info(format!(
        "{} label: {} points, lambda {}, against {} other sessions, labels version {}; done {}",
        r.session,
        thousands(l.points),
        l.lambda,
        l.sessions.len().saturating_sub(1),
        l.labels_version,
        l.done_at,
    ))
}

fn prediction_line(r: &SessionRecord, model: &ModelId, p: &PredictionMap) -> JobLine {
    let mean = if p.is_empty() {
        f64::NAN
    } else {
        p.score.iter().map(|&v| v as f64).sum::<f64>() / p.len() as f64
    };
    let unstable = p.score.iter().filter(|&&v| v >= 0.5).count();
    JobLine::info(format!(
        "{} predict with model {}: {} points, mean score {:.3}, {:.1} % at or above 0.5",
        r.session,
        model,
        thousands(p.len() as u64),
        mean,
        100.0 * unstable as f64 / p.len().max(1) as f64,
    ))
}

/// The labelling runs of `site`: (labels version, sessions, line).
fn label_runs(lake: &Lake, site: &SiteId) -> Result<Vec<(i64, Vec<String>, JobLine)>, VizError> {
    let commits = lake.label_commits()?;
    let strings = |m: &serde_json::Map<String, serde_json::Value>, k: &str| -> Vec<String> {
        m.get(k)
            .and_then(|v| v.as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|s| s.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default()
    };
    Ok(commits
        .iter()
        .filter(|(_, m)| m.get("lts.site").and_then(|v| v.as_str()) == Some(site.as_str()))
        .map(|(v, m)| {
            let sessions = strings(m, "lts.sessions");
            let added = strings(m, "lts.added");
            let mode = m.get("lts.mode").and_then(|v| v.as_str()).unwrap_or("?");
            let lambda = m
                .get("lts.lambda")
                .and_then(|v| v.as_f64())
                .map(|l| format!(", lambda {l}"))
                .unwrap_or_default();
            let text = format!(
                "label run (labels version {v}): {mode} over {} sessions [{}]{}{lambda}",
                sessions.len(),
                sessions.join(", "),
                if added.is_empty() {
                    String::new()
                } else {
                    format!(", added [{}]", added.join(", "))
                },
            );
            (*v, sessions, JobLine::info(text))
        })
        .collect())
}

/// Reads `site` from the lake: every session (or only `opts.session`) with its layers in the
/// reference frame where it is registered, its trajectory and its job lines, and the per-tile
/// history of the labels.
///
/// Missing stages are not errors: a session without labels shows its kept points in a neutral
/// colour, one not registered shows in its own frame, one not prepared shows its raw points; each
/// case adds a line to [`SiteData::warnings`] and a warning to the session's jobs.
pub fn load_site(lake: &Lake, site: &SiteId, opts: &LoadOptions) -> Result<SiteData, VizError> {
    if !(opts.tile_m.is_finite() && opts.tile_m > 0.0) {
        return Err(VizError::Invalid(format!(
            "tile size {}: must be a positive number of metres",
            opts.tile_m
        )));
    }
    let records = lake.sessions(Some(site))?;
    if records.is_empty() {
        return Err(VizError::UnknownSite(site.clone()));
    }
    if let Some(s) = &opts.session
        && !records.iter().any(|r| &r.session == s)
    {
        return Err(VizError::SessionNotFound {
            site: site.clone(),
            session: s.clone(),
        });
    }
    let runs = label_runs(lake, site)?;
    let order: Vec<&str> = records.iter().map(|r| r.session.as_str()).collect();
    let mut warnings = Vec::new();
    let mut reference = None;
    let mut sessions = Vec::new();
    for (index, r) in records.iter().enumerate() {
        if opts.session.as_ref().is_some_and(|s| s != &r.session) {
            continue;
        }
        let mut jobs = vec![ingest_line(r)];
        let warn = |jobs: &mut Vec<JobLine>, warnings: &mut Vec<String>, text: String| {
            jobs.push(JobLine::warn(text.clone()));
            warnings.push(text);
        };
        let prep = r.stage::<PrepStage>("prep");
        let reg = r.stage::<RegisterStage>("register");
        let label = r.stage::<LabelStage>("label");
        let mut layers = Vec::new();
        let mut frame = Frame::Session;
        let mut pose = Pose::identity();
        if let Some(p) = &prep {
            jobs.push(prep_line(r, p));
        }
        match &reg {
            Some(g) => {
                jobs.push(register_line(r, g));
                if g.converged {
                    frame = Frame::Reference;
                    pose = g.pose();
                    reference.get_or_insert_with(|| g.reference.clone());
                } else {
                    warnings.push(format!(
                        "session {}: registration did not converge; shown in its own frame",
                        r.session
                    ));
                }
            }
            None => warn(
                &mut jobs,
                &mut warnings,
                format!(
                    "session {}: not registered yet (lts register); shown in its own frame",
                    r.session
                ),
            ),
        }
        if prep.is_some() {
            let m = lake.read_prepared(&r.site, &r.session)?;
            let pick = |f: &dyn Fn(usize) -> bool| -> Vec<[f32; 3]> {
                (0..m.len())
                    .filter(|&i| f(i))
                    .map(|i| apply(&pose, m.xyz[i]))
                    .collect()
            };
            let ground = pick(&|i| m.ground[i]);
            let outliers = pick(&|i| !m.ground[i] && m.outlier[i]);
            match (&label, frame) {
                (Some(l), Frame::Reference) => {
                    jobs.push(label_line(r, l));
                    let ids: Vec<SessionId> = l
                        .sessions
                        .iter()
                        .filter_map(|s| SessionId::new(s).ok())
                        .collect();
                    let labels = lake.read_labels(&r.site, &r.session, &ids, None)?;
                    layers.push(Layer::new(
                        LayerKind::Labels,
                        labels.xyz,
                        Some(labels.label),
                    ));
                }
                _ => {
                    if label.is_none() {
                        warn(
                            &mut jobs,
                            &mut warnings,
                            format!(
                                "session {}: no labels yet (lts label); points shown in a neutral colour",
                                r.session
                            ),
                        );
                    }
                    layers.push(Layer::new(
                        LayerKind::Points,
                        m.kept()
                            .into_iter()
                            .map(|i| apply(&pose, m.xyz[i]))
                            .collect(),
                        None,
                    ));
                }
            }
            layers.push(Layer::new(LayerKind::Ground, ground, None));
            layers.push(Layer::new(LayerKind::Outliers, outliers, None));
        } else {
            warn(
                &mut jobs,
                &mut warnings,
                format!(
                    "session {}: not prepared yet (lts prep); raw points shown in a neutral colour",
                    r.session
                ),
            );
            let raw = lake.read_points(&r.site, &r.session, None)?;
            layers.push(Layer::new(LayerKind::Points, raw.xyz, None));
        }
        for model in lake.prediction_models(&r.site, &r.session)? {
            let p = lake.read_predictions(&r.site, &r.session, &model)?;
            jobs.push(prediction_line(r, &model, &p));
            layers.push(Layer::new(
                LayerKind::Prediction(model),
                p.xyz,
                Some(p.score),
            ));
        }
        // A labelling run is told at the time of the latest session it used.
        for (_, ids, line) in &runs {
            let last = ids
                .iter()
                .filter_map(|s| order.iter().position(|o| o == s))
                .max();
            if last == Some(index) {
                jobs.push(line.clone());
            }
        }
        for l in &mut layers {
            l.decimate(opts.max_points);
        }
        let trajectory = lake
            .read_poses(&r.site, &r.session, None)?
            .iter()
            .map(|p| {
                let v = (pose * p.local_from_sensor).translation.vector;
                [v.x as f32, v.y as f32, v.z as f32]
            })
            .collect();
        sessions.push(SessionData {
            id: r.session.clone(),
            index,
            recorded_at: r.recorded_at,
            frame,
            layers,
            trajectory,
            jobs,
        });
    }
    let history = lake.label_history(
        site,
        &HistoryQuery {
            tile_m: opts.tile_m,
            bbox: None,
            threshold: opts.threshold,
        },
    )?;
    let mut map = Vec::new();
    if records.iter().any(|r| r.session.as_str() == "map") {
        warnings.push(
            "a session is named map: its entity site/map also holds the long-term map".into(),
        );
    }
    if let Some((_, m)) = lake.read_map(site, None)? {
        for kind in [MapLayer::Stable, MapLayer::Latest] {
            let pick = |i: &usize| m.layer[*i] == kind;
            let idx: Vec<usize> = (0..m.len()).filter(pick).collect();
            let mut layer = Layer::new(
                LayerKind::Map(kind),
                idx.iter().map(|&i| m.xyz[i]).collect(),
                Some(idx.iter().map(|&i| m.stability[i]).collect()),
            );
            layer.decimate(opts.max_points);
            map.push(layer);
        }
    }
    Ok(SiteData {
        site: site.clone(),
        origin: records[0].origin,
        reference,
        sessions,
        site_sessions: records
            .iter()
            .map(|r| (r.session.clone(), r.recorded_at))
            .collect(),
        history,
        tile_m: opts.tile_m,
        map,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimating_a_layer_keeps_values_with_their_points_and_the_total() {
        let xyz: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let values: Vec<f32> = (0..10).map(|i| i as f32 / 10.0).collect();
        let mut l = Layer::new(LayerKind::Labels, xyz, Some(values));
        l.decimate(Some(4));
        assert_eq!(l.total, 10);
        let kept: Vec<f32> = l.xyz.iter().map(|p| p[0]).collect();
        assert_eq!(kept, vec![0.0, 2.0, 5.0, 7.0]);
        assert_eq!(l.values.unwrap(), vec![0.0, 0.2, 0.5, 0.7]);
        let mut all = Layer::new(LayerKind::Ground, vec![[0.0; 3]; 3], None);
        all.decimate(None);
        all.decimate(Some(3));
        assert_eq!((all.xyz.len(), all.total), (3, 3));
    }

    #[test]
    fn thousands_groups_digits() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(1000), "1 000");
        assert_eq!(thousands(1234567), "1 234 567");
    }
}
