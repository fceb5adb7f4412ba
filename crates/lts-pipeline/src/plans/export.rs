//! Export: a session's labels or predictions to a PLY, PCD or Parquet file.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use lts_core::{ModelId, PointSet, ScalarKind, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::{LabelStage, RegisterStage};
use serde::{Deserialize, Serialize};

/// What an export writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportWhat {
    /// The automatic stability labels.
    #[default]
    Labels,
    /// A model's predictions.
    Prediction,
}

/// The frame of exported coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportFrame {
    /// The site's reference session (all sessions aligned).
    #[default]
    Reference,
    /// The session's own world frame, as ingested.
    Session,
}

impl std::str::FromStr for ExportWhat {
    type Err = String;

    /// `labels` or `prediction`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "labels" => Ok(ExportWhat::Labels),
            "prediction" => Ok(ExportWhat::Prediction),
            _ => Err(format!("{s:?}: want labels or prediction")),
        }
    }
}

impl std::str::FromStr for ExportFrame {
    type Err = String;

    /// `reference` or `session`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "reference" => Ok(ExportFrame::Reference),
            "session" => Ok(ExportFrame::Session),
            _ => Err(format!("{s:?}: want reference or session")),
        }
    }
}

/// One session's scores to a file.
#[derive(Debug, Clone)]
pub struct ExportPlan {
    /// The site.
    pub site: SiteId,
    /// The session.
    pub session: SessionId,
    /// Output file: .ply, .pcd or .parquet.
    pub out: PathBuf,
    /// Coordinates in the reference frame or the session's own.
    pub frame: ExportFrame,
    /// Labels or predictions.
    pub what: ExportWhat,
    /// Keep only points scored below the threshold (a map of the long-term stable points).
    pub stable_only: bool,
    /// Threshold for `stable_only` (default 0.5).
    pub threshold: Option<f64>,
    /// With predictions: which model's (default: the only one).
    pub model_id: Option<ModelId>,
}

/// What an export wrote.
#[derive(Debug, Clone)]
pub struct ExportReport {
    /// Points written.
    pub points: usize,
    /// The file.
    pub out: PathBuf,
}

/// Writes the plan's file (atomically).
pub fn export(lake: &Lake, plan: &ExportPlan) -> anyhow::Result<ExportReport> {
    let (site, session) = (&plan.site, &plan.session);
    let rec = lake
        .session(site, session)?
        .with_context(|| format!("session {session}: not a session of site {site}"))?;
    let (xyz, values) = if plan.what == ExportWhat::Prediction {
        let models = lake.prediction_models(site, session)?;
        let id = match (&plan.model_id, models.as_slice()) {
            (Some(m), _) => m.clone(),
            (None, [one]) => one.clone(),
            (None, []) => anyhow::bail!(
                "predictions: session {site}/{session} has no predictions (run lts predict --site {site} --session {session} first)"
            ),
            (None, many) => anyhow::bail!(
                "predictions: {site}/{session} has predictions of several models ({}); choose one with --model-id",
                many.iter()
                    .map(|m| m.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        let p = lake.read_predictions(site, session, &id)?;
        if p.is_empty() {
            anyhow::bail!("model {id}: no predictions of {site}/{session} by that model");
        }
        (p.xyz, p.score)
    } else {
        let stage: LabelStage = rec.stage("label").with_context(|| {
            format!("session {session}: not labelled yet (run lts label --site {site})")
        })?;
        let ids: Vec<SessionId> = stage
            .sessions
            .iter()
            .filter_map(|s| SessionId::new(s).ok())
            .collect();
        let labels = lake.read_labels(site, session, &ids, None)?;
        (labels.xyz, labels.label)
    };
    let frame = rec.local_frame();
    let to_session = match plan.frame {
        ExportFrame::Reference => None,
        ExportFrame::Session => {
            let reg: RegisterStage = rec
                .stage("register")
                .with_context(|| format!("frame session: {session} has no registration"))?;
            Some(reg.pose().inverse())
        }
    };
    let threshold = plan.threshold.unwrap_or(0.5);
    let mut set = PointSet::default();
    let mut score = Vec::new();
    for (p, l) in xyz.iter().zip(&values) {
        if plan.stable_only && (*l as f64) >= threshold {
            continue;
        }
        let local = match &to_session {
            Some(t) => {
                let q = t * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                [q.x as f32, q.y as f32, q.z as f32]
            }
            None => *p,
        };
        set.xyz.push(frame.to_world(local));
        score.push(*l as f64);
    }
    let points = set.len();
    write_scored(&plan.out, set, score)?;
    Ok(ExportReport {
        points,
        out: plan.out.clone(),
    })
}

/// Writes points with their score: `scalar_stability` in PLY, `stability` in PCD and Parquet.
pub fn write_scored(out: &Path, mut set: PointSet, score: Vec<f64>) -> anyhow::Result<()> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("ply") => {
            set.set_scalar("scalar_stability", ScalarKind::F32, score);
            lts_formats::ply::write_ply(out, &set, &Default::default())?;
        }
        Some("pcd") => {
            set.set_scalar("stability", ScalarKind::F32, score);
            lts_formats::pcd::write_pcd(out, &set, lts_formats::pcd::PcdEncoding::Binary)?;
        }
        Some("parquet") => write_parquet(out, &set, &score)?,
        _ => anyhow::bail!(
            "--out {}: use a .ply, .pcd or .parquet file name",
            out.display()
        ),
    }
    Ok(())
}

fn write_parquet(out: &Path, set: &PointSet, score: &[f64]) -> anyhow::Result<()> {
    use arrow::array::{ArrayRef, Float32Array, Float64Array, RecordBatch};
    use arrow::datatypes::{DataType, Field, Schema};
    let schema = Arc::new(Schema::new(vec![
        Field::new("x", DataType::Float64, false),
        Field::new("y", DataType::Float64, false),
        Field::new("z", DataType::Float64, false),
        Field::new("stability", DataType::Float32, false),
    ]));
    let col = |k: usize| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(set.xyz.iter().map(|p| p[k])))
    };
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            col(0),
            col(1),
            col(2),
            Arc::new(Float32Array::from_iter_values(
                score.iter().map(|s| *s as f32),
            )),
        ],
    )?;
    lts_core::atomic::write_atomic(out, |w| {
        let mut pw =
            parquet::arrow::ArrowWriter::try_new(w, schema, None).map_err(std::io::Error::other)?;
        pw.write(&batch).map_err(std::io::Error::other)?;
        pw.close().map_err(std::io::Error::other)?;
        Ok(())
    })
    .with_context(|| out.display().to_string())?;
    Ok(())
}
