//! Throughput of training (submaps per second, forward and backward separately) and of tiled
//! inference (points per second) for a configuration, on a synthetic lot. The batches, the
//! initial parameters and the first prediction can be written out, so that another framework
//! can run the same network on the same batches (`lts bench model` does so with PyTorch).

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};

use crate::config::ModelConfig;
use crate::data::{Augment, Batch, make_submap, sample_members, tiles};
use crate::error::Result;
use crate::loss::weighted_rmse;
use crate::network::{BatchTensors, ModelKind, PointNet2};
use crate::optim::{Optimizer, OptimizerParams};
use crate::params::{ParamStore, Rng};

/// What [`run_model_bench`] measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    /// Trainable scalars.
    pub parameters: usize,
    /// Submaps per batch.
    pub batch: usize,
    /// Seconds to sample and group one batch (done by the loader thread during training).
    pub plan_s: f64,
    /// Seconds of one forward pass in training mode.
    pub forward_s: f64,
    /// Seconds of one backward pass and optimiser step.
    pub backward_s: f64,
    /// Training throughput, submaps per second (forward + backward + step).
    pub train_submaps_per_s: f64,
    /// Inference throughput on the whole lot in one pass scored as the configuration says,
    /// points per second (planning included); a configuration's `infer.rotations` passes take
    /// that many times as long.
    pub infer_points_per_s: f64,
    /// The same with the other scoring (`cover` for a `dense` configuration and back), on the
    /// same lot in the same run.
    pub infer_other_points_per_s: f64,
    /// Points of the lot scored.
    pub infer_points: usize,
}

/// What [`run_session_bench`] measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SessionBench {
    /// Points scored.
    pub points: usize,
    /// Side lengths of the synthetic lot, metres.
    pub size_m: [f32; 2],
    /// Passes (the configuration's `infer.rotations`).
    pub passes: usize,
    /// Seconds for all of them, planning included.
    pub seconds: f64,
}

/// Density of the benchmarks' lots (see [`crate::synthetic::dense_lot`]).
const BENCH_DENSITY: f32 = 10.0;

/// The lot on which inference is measured: 40 x 30 m at about 100 scored points per m^2.
fn infer_lot() -> crate::data::MapInput {
    crate::synthetic::dense_lot(7, 40.0, 30.0, BENCH_DENSITY)
}

/// Scores a synthetic lot of about `points` points (a 4:3 rectangle at the density of a map
/// voxelised at 5 cm) with an untrained network of `cfg`, in the configuration's passes and
/// scoring, on `dev`: the time a session of that size takes.
pub fn run_session_bench(cfg: &ModelConfig, points: usize, dev: &Device) -> Result<SessionBench> {
    // About 104 points per m^2 of cars and 800 per metre of wall at density 10: solve for
    // the width of a 4:3 lot.
    let (a, b) = (104.0 * 0.75f64, 800.0f64);
    let w = ((-b + (b * b + 4.0 * a * points as f64).sqrt()) / (2.0 * a)).max(10.0) as f32;
    let l = 0.75 * w;
    let map = crate::synthetic::dense_lot(11, w, l, BENCH_DENSITY);
    let dev = dev.clone();
    let mut ps = ParamStore::new(&dev, 1);
    let net = PointNet2::new(&mut ps, cfg, ModelKind::Regression)?;
    let t = Instant::now();
    let (scores, _) = crate::predict::predict_map(
        &net,
        cfg,
        &map,
        cfg.train.batch_size.max(4),
        &cfg.infer,
        &dev,
        &lts_core::NoProgress,
    )?;
    Ok(SessionBench {
        points: scores.len(),
        size_m: [w, l],
        passes: cfg.infer.rotations,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Measures `cfg` over `batches` training batches (after one warm-up batch) and one inference
/// pass over a 40 x 30 m synthetic lot at the density of a real map, with each scoring. With `dump`, that folder receives `config.json`, the
/// initial parameters (`params.safetensors`), every batch (`batch{b}.safetensors`, the warm-up
/// one as `batch0`) and the warm-up batch's prediction before any step (`pred0.safetensors`).
pub fn run_model_bench(
    cfg: &ModelConfig,
    batches: usize,
    dump: Option<&Path>,
    dev: &Device,
) -> Result<ModelBench> {
    let dev = dev.clone();
    let map = crate::synthetic::lot(7, 40.0, 30.0);
    let labels = map.target.clone().unwrap_or_default();
    let ts = tiles(&map, &cfg.submap);
    let mut rng = Rng::new(1);
    let mut ps = ParamStore::new(&dev, 1);
    let net = PointNet2::new(&mut ps, cfg, ModelKind::Regression)?;
    let mut opt = Optimizer::new(
        ps.trainable(),
        OptimizerParams {
            kind: cfg.train.optimizer,
            lr: cfg.train.lr,
            momentum: cfg.train.momentum,
            weight_decay: cfg.train.weight_decay,
        },
    );
    if let Some(dir) = dump {
        crate::model_dir::write_json(dir, crate::model_dir::CONFIG, cfg)?;
        ps.save(&dir.join("params.safetensors"))?;
    }
    let (mut plan_s, mut fwd, mut bwd) = (0.0, 0.0, 0.0);
    for b in 0..=batches {
        let t0 = Instant::now();
        let subs: Vec<_> = (0..cfg.train.batch_size)
            .map(|k| {
                let t = &ts[(b * cfg.train.batch_size + k) % ts.len()];
                let pts = sample_members(&t.members, cfg.submap.points, &mut rng);
                make_submap(&map, t, pts, Augment::NONE, &mut rng)
            })
            .collect();
        let n = subs.len();
        let batch = Batch::new(cfg, vec![0; n], subs);
        let y = batch.gather(&[labels.as_slice()]);
        let planned = Instant::now();
        // Writing the batch and the first prediction for another framework is not timed.
        if let Some(dir) = dump {
            dump_batch(
                &batch.plan,
                &batch.features,
                &y,
                &dir.join(format!("batch{b}.safetensors")),
                &dev,
            )?;
        }
        let t1 = Instant::now();
        let bt = BatchTensors::new(&batch.plan, &batch.features, &dev)?;
        let p = candle_nn::ops::sigmoid(&net.forward(&bt, true)?)?.squeeze(1)?;
        let rows = y.len();
        let loss = weighted_rmse(
            &p,
            &Tensor::from_vec(y, rows, &dev)?,
            &Tensor::ones(rows, candle_core::DType::F32, &dev)?,
        )?;
        let _ = loss.to_scalar::<f32>()?;
        let t2 = Instant::now();
        if b == 0
            && let Some(dir) = dump
        {
            let map = HashMap::from([("pred".to_owned(), p.detach())]);
            crate::params::save_tensors(&map, &dir.join("pred0.safetensors"))?;
        }
        let t2_step = Instant::now();
        opt.step(&loss.backward()?)?;
        let t3 = Instant::now();
        if b > 0 {
            plan_s += (planned - t0).as_secs_f64();
            fwd += (t2 - t1).as_secs_f64();
            bwd += (t3 - t2_step).as_secs_f64();
        }
    }
    let nb = batches.max(1) as f64;
    let lot = infer_lot();
    let one_pass = |scoring| -> Result<f64> {
        let t = Instant::now();
        let infer = crate::config::InferConfig {
            rotations: 1,
            scoring,
        };
        let batch = cfg.train.batch_size.max(4);
        let (scores, _) = crate::predict::predict_map(
            &net,
            cfg,
            &lot,
            batch,
            &infer,
            &dev,
            &lts_core::NoProgress,
        )?;
        Ok(scores.len() as f64 / t.elapsed().as_secs_f64())
    };
    let infer = one_pass(cfg.infer.scoring)?;
    let other = one_pass(match cfg.infer.scoring {
        crate::config::Scoring::Dense => crate::config::Scoring::Cover,
        crate::config::Scoring::Cover => crate::config::Scoring::Dense,
    })?;
    Ok(ModelBench {
        parameters: ps.count(),
        batch: cfg.train.batch_size,
        plan_s: plan_s / nb,
        forward_s: fwd / nb,
        backward_s: bwd / nb,
        train_submaps_per_s: cfg.train.batch_size as f64 / ((fwd + bwd) / nb),
        infer_points_per_s: infer,
        infer_other_points_per_s: other,
        infer_points: lot.xyz.len(),
    })
}

/// Writes one batch's network inputs (as [`BatchTensors::named`] names them) and targets.
fn dump_batch(
    plan: &crate::geometry::BatchPlan,
    features: &[[f32; crate::network::INPUT_CHANNELS]],
    y: &[f32],
    path: &Path,
    dev: &Device,
) -> Result<()> {
    let mut map = BatchTensors::new(plan, features, dev)?.named();
    map.insert("y".to_owned(), Tensor::from_slice(y, y.len(), dev)?);
    crate::params::save_tensors(&map, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dump_holds_what_another_framework_needs() -> Result<()> {
        let cfg = ModelConfig::tiny();
        let dir = tempfile::tempdir().map_err(|e| crate::ModelError::Data(e.to_string()))?;
        let b = run_model_bench(&cfg, 1, Some(dir.path()), &Device::Cpu)?;
        assert!(b.train_submaps_per_s > 0.0 && b.infer_points_per_s > 0.0);
        let json = std::fs::read(dir.path().join("config.json"))
            .map_err(|e| crate::ModelError::Data(e.to_string()))?;
        let back: ModelConfig =
            serde_json::from_slice(&json).map_err(|e| crate::ModelError::Data(e.to_string()))?;
        assert_eq!(back, cfg);
        let dev = Device::Cpu;
        let params = candle_core::safetensors::load(dir.path().join("params.safetensors"), &dev)?;
        assert!(params.contains_key("sa0.0.dense.weight") && params.contains_key("out.bias"));
        let rows = cfg.train.batch_size * cfg.submap.points;
        for k in 0..=1 {
            let t = candle_core::safetensors::load(
                dir.path().join(format!("batch{k}.safetensors")),
                &dev,
            )?;
            assert_eq!(
                t["features"].dims(),
                &[rows, crate::network::INPUT_CHANNELS]
            );
            assert_eq!(t["y"].dims(), &[rows]);
            let mut fine = rows;
            for (i, l) in cfg.sa.iter().enumerate() {
                let centroids = cfg.train.batch_size * l.centroids;
                assert_eq!(t[&format!("xyz{}", i + 1)].dims(), &[centroids, 3]);
                let group: Vec<u32> = t[&format!("group{i}")].to_vec1()?;
                assert_eq!(group.len(), centroids * l.neighbours);
                assert!(group.iter().all(|&g| (g as usize) < fine));
                let idx: Vec<u32> = t[&format!("interp_idx{i}")].to_vec1()?;
                assert_eq!(idx.len(), fine * 3);
                assert!(idx.iter().all(|&g| (g as usize) < centroids));
                fine = centroids;
            }
        }
        let pred = candle_core::safetensors::load(dir.path().join("pred0.safetensors"), &dev)?;
        let p: Vec<f32> = pred["pred"].to_vec1()?;
        assert_eq!(p.len(), rows);
        assert!(p.iter().all(|v| (0.0..=1.0).contains(v)));
        Ok(())
    }
}
