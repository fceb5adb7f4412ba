//! Export: a session's labels or predictions, or the site's long-term map, to a PLY, PCD or
//! Parquet file.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use lts_core::{MapLayer, ModelId, PointSet, ScalarKind, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::{LabelStage, RegisterStage};
use serde::{Deserialize, Serialize};

pub use crate::plans::map::MapLayers;

/// What an export writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportWhat {
    /// The automatic stability labels.
    #[default]
    Labels,
    /// A model's predictions.
    Prediction,
    /// The site's long-term map (`lts map`), one point per voxel.
    Map,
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

    /// `labels`, `prediction` or `map`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "labels" => Ok(ExportWhat::Labels),
            "prediction" => Ok(ExportWhat::Prediction),
            "map" => Ok(ExportWhat::Map),
            _ => Err(format!("{s:?}: want labels, prediction or map")),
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

/// One session's scores, or the site's map, to a file.
#[derive(Debug, Clone)]
pub struct ExportPlan {
    /// The site.
    pub site: SiteId,
    /// The session (not for the map).
    pub session: Option<SessionId>,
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
    /// With the map: its stable layer only, or both.
    pub layers: MapLayers,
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
    if plan.what == ExportWhat::Map {
        return export_map(lake, plan);
    }
    let site = &plan.site;
    let session = plan
        .session
        .as_ref()
        .context("export: name the session (--session), or export the map (--what map)")?;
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

/// The site's long-term map to a file: each voxel's point in world coordinates with its
/// stability, layer (0 stable, 1 latest) and the number of sessions that observed it.
fn export_map(lake: &Lake, plan: &ExportPlan) -> anyhow::Result<ExportReport> {
    let site = &plan.site;
    let (_, map) = lake
        .read_map(site, None)?
        .with_context(|| format!("site {site}: no map yet (run lts map --site {site} first)"))?;
    let frame = site_frame(lake, site, &map.sessions)?;
    let mut set = PointSet::default();
    let (mut score, mut layer, mut seen) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..map.len() {
        if !plan.layers.takes(map.layer[i]) {
            continue;
        }
        set.xyz.push(frame.to_world(map.xyz[i]));
        score.push(map.stability[i] as f64);
        layer.push(match map.layer[i] {
            MapLayer::Stable => 0.0,
            MapLayer::Latest => 1.0,
        });
        seen.push(map.n_sessions(i) as f64);
    }
    let points = set.len();
    write_fields(
        &plan.out,
        set,
        score,
        vec![
            ("layer", ScalarKind::U8, layer),
            ("n_sessions", ScalarKind::U16, seen),
        ],
    )?;
    Ok(ExportReport {
        points,
        out: plan.out.clone(),
    })
}

/// The local frame of a site's reference-frame coordinates: the reference session's.
pub fn site_frame(
    lake: &Lake,
    site: &SiteId,
    sessions: &[SessionId],
) -> anyhow::Result<lts_core::LocalFrame> {
    let records = lake.sessions(Some(site))?;
    let reference = sessions
        .iter()
        .find_map(|s| records.iter().find(|r| &r.session == s))
        .and_then(|r| r.stage::<RegisterStage>("register"))
        .map(|g| g.reference)
        .with_context(|| format!("site {site}: the map's sessions are not registered"))?;
    let rec = records
        .iter()
        .find(|r| r.session.as_str() == reference)
        .with_context(|| format!("site {site}: reference session {reference} is gone"))?;
    Ok(rec.local_frame())
}

/// Writes points with their score: `scalar_stability` in PLY, `stability` in PCD and Parquet.
pub fn write_scored(out: &Path, set: PointSet, score: Vec<f64>) -> anyhow::Result<()> {
    write_fields(out, set, score, Vec::new())
}

/// [`write_scored`] with more per-point integer fields (`scalar_<name>` in PLY, `<name>` in PCD
/// and Parquet).
fn write_fields(
    out: &Path,
    mut set: PointSet,
    score: Vec<f64>,
    extra: Vec<(&str, ScalarKind, Vec<f64>)>,
) -> anyhow::Result<()> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("ply") => {
            set.set_scalar("scalar_stability", ScalarKind::F32, score);
            for (name, kind, v) in extra {
                set.set_scalar(&format!("scalar_{name}"), kind, v);
            }
            lts_formats::ply::write_ply(out, &set, &Default::default())?;
        }
        Some("pcd") => {
            set.set_scalar("stability", ScalarKind::F32, score);
            for (name, kind, v) in extra {
                set.set_scalar(name, kind, v);
            }
            lts_formats::pcd::write_pcd(out, &set, lts_formats::pcd::PcdEncoding::Binary)?;
        }
        Some("parquet") => write_parquet(out, &set, &score, &extra)?,
        _ => anyhow::bail!(
            "--out {}: use a .ply, .pcd or .parquet file name",
            out.display()
        ),
    }
    Ok(())
}

fn write_parquet(
    out: &Path,
    set: &PointSet,
    score: &[f64],
    extra: &[(&str, ScalarKind, Vec<f64>)],
) -> anyhow::Result<()> {
    use arrow::array::{ArrayRef, Float32Array, Float64Array, Int32Array, RecordBatch};
    use arrow::datatypes::{DataType, Field, Schema};
    let mut fields = vec![
        Field::new("x", DataType::Float64, false),
        Field::new("y", DataType::Float64, false),
        Field::new("z", DataType::Float64, false),
        Field::new("stability", DataType::Float32, false),
    ];
    fields.extend(
        extra
            .iter()
            .map(|(name, _, _)| Field::new(*name, DataType::Int32, false)),
    );
    let schema = Arc::new(Schema::new(fields));
    let col = |k: usize| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(set.xyz.iter().map(|p| p[k])))
    };
    let mut columns = vec![
        col(0),
        col(1),
        col(2),
        Arc::new(Float32Array::from_iter_values(
            score.iter().map(|s| *s as f32),
        )) as ArrayRef,
    ];
    columns.extend(extra.iter().map(|(_, _, v)| {
        Arc::new(Int32Array::from_iter_values(v.iter().map(|x| *x as i32))) as ArrayRef
    }));
    let batch = RecordBatch::try_new(schema.clone(), columns)?;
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
