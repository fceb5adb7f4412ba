//! Predict: a trained model scores a session of the lake or a point-cloud file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use lts_core::{ModelId, PointSet, PredictionMap, Progress, SessionId, SiteId};
use lts_lake::Lake;
use lts_model::config::{InferConfig, Scoring};
use lts_model::data::MapInput;
use lts_model::model_dir::TrainedModel;
use lts_prep::stage::PrepConfig;

use crate::plans::export::write_scored;

/// What to score.
#[derive(Debug, Clone)]
pub enum PredictInput {
    /// A session of the lake: its prepared points, in the reference frame.
    Session {
        /// The site.
        site: SiteId,
        /// The session.
        session: SessionId,
    },
    /// A point-cloud file (.ply, .pcd, .bin), prepared first; its off-ground points are scored.
    File(PathBuf),
}

/// A model, what it scores, and where the scores go.
#[derive(Debug, Clone)]
pub struct PredictPlan {
    /// A model folder written by `lts train`.
    pub model: PathBuf,
    /// Further model folders scored with it as an ensemble: every point's score is the mean of
    /// the models' scores (each with its own rotations and scoring). Models trained alike from
    /// different seeds disagree most where they are unsure; on a place none of them saw their
    /// mean is steadier than a single draw, though not better than the best member. An ensemble
    /// writes to a file only (the predictions table holds one model's scores per model id).
    pub ensemble: Vec<PathBuf>,
    /// What to score.
    pub input: PredictInput,
    /// Write the scored points to this .ply, .pcd or .parquet; None: a session's predictions go
    /// to the lake's predictions table (a file input needs a file).
    pub out: Option<PathBuf>,
    /// The model's id in the lake (default: the folder's name).
    pub model_id: Option<String>,
    /// Submaps per forward pass.
    pub batch: usize,
    /// Passes at different headings (default: the model's).
    pub rotations: Option<usize>,
    /// How a tile's points reach the network (default: the model's `infer.scoring`).
    pub scoring: Option<Scoring>,
}

/// Where the scores went.
#[derive(Debug, Clone)]
pub enum PredictOutput {
    /// A file.
    File(PathBuf),
    /// The predictions table, at this version, under this model id.
    Table {
        /// The model id.
        model_id: ModelId,
        /// The predictions table's version after the commit.
        version: i64,
    },
}

/// What a prediction did.
#[derive(Debug, Clone)]
pub struct PredictReport {
    /// Models averaged (1 without an ensemble).
    pub models: usize,
    /// The models' mean threshold (the one model's threshold without an ensemble).
    pub threshold: f64,
    /// Points scored.
    pub points: usize,
    /// Points per second, loading and writing included.
    pub points_per_s: f64,
    /// Where the scores went.
    pub output: PredictOutput,
}

/// The model's id in the lake: `given`, else the folder's name.
pub fn model_id(dir: &Path, given: Option<&str>) -> anyhow::Result<ModelId> {
    let name = match given {
        Some(n) => n.to_owned(),
        None => dir
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "model".into()),
    };
    ModelId::new(&name).with_context(|| {
        format!("model id {name:?} (from the folder name; choose one with --model-id)")
    })
}

/// The commit metadata of predictions made by `model` as `infer` says: its threshold, kind,
/// pass count and scoring.
pub fn prediction_meta(
    model: &TrainedModel,
    infer: &InferConfig,
) -> HashMap<String, serde_json::Value> {
    HashMap::from([
        (
            "lts.scoring".to_owned(),
            serde_json::json!(infer.scoring.as_str()),
        ),
        (
            "lts.threshold".to_owned(),
            serde_json::json!(model.info.threshold),
        ),
        (
            "lts.rotations".to_owned(),
            serde_json::json!(infer.rotations),
        ),
        (
            "lts.kind".to_owned(),
            serde_json::json!(model.info.kind.to_string()),
        ),
    ])
}

/// Reads a recording and prepares it as `lts ingest` and `lts prep` (default parameters) would
/// make it a session of a new site: the same readers, frame, point order, sensor poses for the
/// normals and preparation, so that a session's own recording is scored as the session is
/// (MCAP, PLY, PCD, KITTI .bin).
/// With the map, its frame and, when prep found the recording's frame tilted, the pose that
/// levels it (the network scores it levelled, as a session of the lake).
pub fn load_file(
    path: &Path,
) -> anyhow::Result<(MapInput, lts_core::LocalFrame, Option<lts_core::Pose>)> {
    let opts = lts_ingest::IngestOptions::new(SiteId::new("input")?, SessionId::new("input")?);
    let rec = lts_ingest::read_recording(&[path.to_path_buf()], &opts, &lts_core::NoProgress)
        .with_context(|| format!("reading {}", path.display()))?;
    if rec.map.len() < 16 {
        anyhow::bail!(
            "{}: {} finite points, too few to score",
            path.display(),
            rec.map.len()
        );
    }
    let prepared =
        lts_prep::stage::prepare_session_map(rec.map, &rec.poses, &PrepConfig::default())
            .with_context(|| format!("preparing {}", path.display()))?;
    let map = lts_model::dataset::map_input(
        path.display().to_string(),
        &prepared.map,
        &lts_core::Pose::identity(),
    );
    let levelling = prepared
        .derived
        .level
        .map(|l| lts_core::pose::levelling(l.up));
    Ok((map, rec.frame, levelling))
}

/// Every point's mean score over `models` (each with its own rotations and scoring unless the
/// plan overrides them) and the first model's votes.
fn mean_scores(
    models: &[TrainedModel],
    map: &MapInput,
    plan: &PredictPlan,
    progress: &dyn Progress,
) -> lts_model::Result<(Vec<f32>, Vec<u32>)> {
    let mut sum: Option<(Vec<f32>, Vec<u32>)> = None;
    for m in models {
        let infer = m.infer(plan.rotations, plan.scoring);
        let (score, votes) = m.predict(map, plan.batch, &infer, progress)?;
        match &mut sum {
            None => sum = Some((score, votes)),
            Some((acc, _)) => acc.iter_mut().zip(&score).for_each(|(a, b)| *a += b),
        }
    }
    let (mut score, votes) = sum.unwrap_or_default();
    let n = models.len() as f32;
    score.iter_mut().for_each(|a| *a /= n);
    Ok((score, votes))
}

/// Scores the plan's input with its model (or the mean of an ensemble's); `progress` counts
/// submaps.
pub fn predict(
    lake: &Lake,
    plan: &PredictPlan,
    progress: &dyn Progress,
) -> anyhow::Result<PredictReport> {
    let models = std::iter::once(&plan.model)
        .chain(&plan.ensemble)
        .map(|dir| TrainedModel::load(dir, &lts_model::device()))
        .collect::<Result<Vec<_>, _>>()?;
    let model = &models[0];
    if models.len() > 1 && plan.out.is_none() {
        anyhow::bail!(
            "an ensemble of {} models writes its scores to a file only: give --out FILE",
            models.len()
        );
    }
    if let Some(m) = models.iter().find(|m| m.info.kind != model.info.kind) {
        anyhow::bail!(
            "{}: a {} model cannot be averaged with {}, a {} model",
            m.dir.display(),
            m.info.kind,
            model.dir.display(),
            model.info.kind
        );
    }
    let start = std::time::Instant::now();
    let (map, frame, session, levelling) = match &plan.input {
        PredictInput::Session { site, session } => {
            let (map, levelling) = lts_model::dataset::read_session(lake, site, session, false)?;
            let rec = lake
                .session(site, session)?
                .with_context(|| format!("{site}/{session}: not a session of the lake"))?;
            (map, rec.local_frame(), Some((site, session)), levelling)
        }
        PredictInput::File(path) => {
            let (map, frame, levelling) = load_file(path)?;
            (map, frame, None, levelling)
        }
    };
    let infer = model.infer(plan.rotations, plan.scoring);
    // Scored levelled where the frame is tilted; the scores go out with the points as read.
    let levelled = lts_model::dataset::levelled(&map, levelling.as_ref());
    let scored = mean_scores(&models, &levelled, plan, progress);
    drop(levelled);
    progress.finish();
    let (score, votes) = scored?;
    let points = score.len();
    let output = match (&plan.out, session) {
        (Some(out), _) => {
            let set = PointSet {
                xyz: map.xyz.iter().map(|p| frame.to_world(*p)).collect(),
                scalars: Vec::new(),
            };
            write_scored(out, set, score.iter().map(|&s| s as f64).collect())?;
            PredictOutput::File(out.clone())
        }
        (None, Some((site, session))) => {
            let id = model_id(&plan.model, plan.model_id.as_deref())?;
            let mut meta = prediction_meta(model, &infer);
            // Where the model is and how it ran, so that `lts verify --repair` can score the
            // session again.
            let dir = plan
                .model
                .canonicalize()
                .unwrap_or_else(|_| plan.model.clone());
            meta.insert(
                "lts.model_dir".into(),
                serde_json::json!(dir.display().to_string()),
            );
            meta.insert("lts.batch".into(), serde_json::json!(plan.batch));
            let pm = PredictionMap {
                xyz: map.xyz,
                score,
                votes,
            };
            let version = lake.write_predictions(site, session, &id, &pm, &meta)?;
            PredictOutput::Table {
                model_id: id,
                version,
            }
        }
        (None, None) => anyhow::bail!("a file input needs an output file for the scored points"),
    };
    Ok(PredictReport {
        models: models.len(),
        threshold: models.iter().map(|m| m.info.threshold).sum::<f64>() / models.len() as f64,
        points,
        points_per_s: points as f64 / start.elapsed().as_secs_f64().max(1e-9),
        output,
    })
}
