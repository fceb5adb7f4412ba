//! `lts export`.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context as _;
use lts_core::{PointSet, ScalarKind, SessionId, SiteId};
use lts_lake::stages::{LabelStage, RegisterStage};

use crate::cli::{ExportArgs, ExportFrame, ExportWhat};
use crate::commands::Context;

pub fn run(ctx: &Context, a: ExportArgs) -> anyhow::Result<()> {
    let site = SiteId::new(&a.site).context("--site")?;
    let session = SessionId::new(&a.session).context("--session")?;
    let lake = ctx.open_lake()?;
    let rec = lake
        .session(&site, &session)?
        .with_context(|| format!("--session {session}: not a session of site {site}"))?;
    let (xyz, values, default_threshold) = if a.what == ExportWhat::Prediction {
        let models = lake.prediction_models(&site, &session)?;
        let id = match (&a.model_id, models.as_slice()) {
            (Some(m), _) => lts_core::ModelId::new(m).context("--model-id")?,
            (None, [one]) => one.clone(),
            (None, []) => anyhow::bail!(
                "--what prediction: session {site}/{session} has no predictions (run lts predict --site {site} --session {session} first)"
            ),
            (None, many) => anyhow::bail!(
                "--what prediction: {site}/{session} has predictions of several models ({}); choose one with --model-id",
                many.iter()
                    .map(|m| m.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        let p = lake.read_predictions(&site, &session, &id)?;
        if p.is_empty() {
            anyhow::bail!("--model-id {id}: no predictions of {site}/{session} by that model");
        }
        (p.xyz, p.score, 0.5)
    } else {
        let stage: LabelStage = rec.stage("label").with_context(|| {
            format!("--session {session}: not labelled yet (run lts label --site {site})")
        })?;
        let ids: Vec<SessionId> = stage
            .sessions
            .iter()
            .filter_map(|s| SessionId::new(s).ok())
            .collect();
        let labels = lake.read_labels(&site, &session, &ids, None)?;
        (labels.xyz, labels.label, 0.5)
    };
    let frame = rec.local_frame();
    let to_session = match a.frame {
        ExportFrame::Reference => None,
        ExportFrame::Session => {
            let reg: RegisterStage = rec
                .stage("register")
                .with_context(|| format!("--frame session: {session} has no registration"))?;
            Some(reg.pose().inverse())
        }
    };
    let threshold = a.threshold.unwrap_or(default_threshold);
    let mut set = PointSet::default();
    let mut score = Vec::new();
    for (p, l) in xyz.iter().zip(&values) {
        if a.stable_only && (*l as f64) >= threshold {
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
    let n = set.len();
    write_scored(&a.out, set, score)?;
    println!(
        "wrote {} points of {site}/{session} to {}",
        n,
        a.out.display()
    );
    Ok(())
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
