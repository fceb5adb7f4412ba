//! `lts predict`: a trained model scores a session of the lake or a point-cloud file.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context as _;
use lts_core::{ModelId, PointSet, PredictionMap, SessionId, SiteId};
use lts_model::data::MapInput;
use lts_model::model_dir::TrainedModel;
use lts_prep::stage::{PrepConfig, prepare_points};

use crate::cli::PredictArgs;
use crate::commands::Context;
use crate::commands::export::write_scored;
use crate::progress::new_bar;

/// The model's id in the lake: `--model-id`, else the folder's name.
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

/// The commit metadata of predictions made by `model` in `rotations` passes (default: the
/// model's): its threshold, kind and pass count.
pub fn prediction_meta(
    model: &TrainedModel,
    rotations: Option<usize>,
) -> HashMap<String, serde_json::Value> {
    HashMap::from([
        (
            "lts.threshold".to_owned(),
            serde_json::json!(model.info.threshold),
        ),
        (
            "lts.rotations".to_owned(),
            serde_json::json!(model.passes(rotations)),
        ),
        (
            "lts.kind".to_owned(),
            serde_json::json!(model.info.kind.to_string()),
        ),
    ])
}

/// Reads a point-cloud file and prepares it like a session (sensor unknown: normals upwards).
fn load_file(path: &Path) -> anyhow::Result<(MapInput, lts_core::LocalFrame)> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let set: PointSet = match ext.as_deref() {
        Some("ply") => lts_formats::ply::read_ply(path)?,
        Some("pcd") => lts_formats::pcd::read_pcd(path)?.points,
        Some("bin") => PointSet {
            xyz: lts_formats::kitti::read_kitti_bin(path)?.points,
            scalars: Vec::new(),
        },
        _ => anyhow::bail!(
            "--input {}: use a .ply, .pcd or KITTI .bin file",
            path.display()
        ),
    };
    let finite: Vec<[f64; 3]> = set
        .xyz
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    if finite.len() < 16 {
        anyhow::bail!(
            "--input {}: {} finite points, too few to score",
            path.display(),
            finite.len()
        );
    }
    let frame = lts_core::LocalFrame::around(finite[0]);
    let xyz: Vec<[f32; 3]> = finite.iter().map(|p| frame.to_local(*p)).collect();
    let prepared = prepare_points(xyz, None, &PrepConfig::default())
        .with_context(|| format!("preparing {}", path.display()))?;
    let kept = prepared.kept();
    let map = MapInput {
        name: path.display().to_string(),
        xyz: kept.iter().map(|&i| prepared.xyz[i]).collect(),
        normal: kept.iter().map(|&i| prepared.normal[i]).collect(),
        ground: (0..prepared.len())
            .filter(|&i| prepared.ground[i] && !prepared.outlier[i])
            .map(|i| prepared.xyz[i])
            .collect(),
        target: None,
    };
    Ok((map, frame))
}

pub fn run(ctx: &Context, a: PredictArgs) -> anyhow::Result<()> {
    let model = TrainedModel::load(&a.model, &lts_model::device())?;
    let bar = new_bar(ctx.quiet);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] scoring {bar:30} {pos}/{len} submaps ({per_sec})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let rotations = a.rotations.map(|r| r as usize);
    let start = std::time::Instant::now();
    let mut progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    match (&a.site, &a.session, &a.input) {
        (Some(site), Some(session), _) => {
            let site = SiteId::new(site).context("--site")?;
            let session = SessionId::new(session).context("--session")?;
            let lake = ctx.open_lake()?;
            let map = lts_model::dataset::load_session(&lake, &site, &session, false)?;
            let (score, votes) = model.predict(&map, a.batch, rotations, &mut progress)?;
            bar.finish_and_clear();
            let n = score.len();
            let rate = n as f64 / start.elapsed().as_secs_f64().max(1e-9);
            match &a.out {
                Some(out) => {
                    let rec = lake.session(&site, &session)?.context("session vanished")?;
                    let frame = rec.local_frame();
                    let set = PointSet {
                        xyz: map.xyz.iter().map(|p| frame.to_world(*p)).collect(),
                        scalars: Vec::new(),
                    };
                    write_scored(out, set, score.iter().map(|&s| s as f64).collect())?;
                    println!(
                        "scored {n} points of {site}/{session} ({rate:.0} points/s): {}",
                        out.display()
                    );
                }
                None => {
                    let id = model_id(&a.model, a.model_id.as_deref())?;
                    let mut meta = prediction_meta(&model, rotations);
                    meta.insert(
                        "lts.model_dir".into(),
                        serde_json::json!(a.model.display().to_string()),
                    );
                    let pm = PredictionMap {
                        xyz: map.xyz,
                        score,
                        votes,
                    };
                    let v = lake.write_predictions(&site, &session, &id, &pm, &meta)?;
                    println!(
                        "scored {n} points of {site}/{session} ({rate:.0} points/s) with model {id}: predictions table version {v}"
                    );
                }
            }
        }
        (_, _, Some(input)) => {
            let (map, frame) = load_file(input)?;
            let (score, _) = model.predict(&map, a.batch, rotations, &mut progress)?;
            bar.finish_and_clear();
            let out = a
                .out
                .clone()
                .context("--input needs --out FILE for the scored points")?;
            let set = PointSet {
                xyz: map.xyz.iter().map(|p| frame.to_world(*p)).collect(),
                scalars: Vec::new(),
            };
            let n = score.len();
            write_scored(&out, set, score.iter().map(|&s| s as f64).collect())?;
            println!(
                "scored {n} off-ground points of {} ({:.0} points/s): {}",
                input.display(),
                n as f64 / start.elapsed().as_secs_f64().max(1e-9),
                out.display()
            );
        }
        _ => anyhow::bail!("give --site and --session, or --input"),
    }
    Ok(())
}
