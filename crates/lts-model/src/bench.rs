//! Throughput of training (submaps per second, forward and backward separately) and of tiled
//! inference (points per second) for a configuration, on a synthetic lot.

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
    /// Inference throughput on the whole lot, points per second (planning included).
    pub infer_points_per_s: f64,
}

/// Measures `cfg` over `batches` training batches (after one warm-up batch) and one inference
/// pass over a 40 x 30 m synthetic lot.
pub fn run_model_bench(cfg: &ModelConfig, batches: usize) -> Result<ModelBench> {
    let dev = Device::Cpu;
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
        opt.step(&loss.backward()?)?;
        let t3 = Instant::now();
        if b > 0 {
            plan_s += (t1 - t0).as_secs_f64();
            fwd += (t2 - t1).as_secs_f64();
            bwd += (t3 - t2).as_secs_f64();
        }
    }
    let nb = batches.max(1) as f64;
    let t = Instant::now();
    let (scores, _) = crate::predict::predict_map(
        &net,
        cfg,
        &map,
        cfg.train.batch_size.max(4),
        &dev,
        &mut |_, _| {},
    )?;
    let infer = t.elapsed().as_secs_f64();
    Ok(ModelBench {
        parameters: ps.count(),
        batch: cfg.train.batch_size,
        plan_s: plan_s / nb,
        forward_s: fwd / nb,
        backward_s: bwd / nb,
        train_submaps_per_s: cfg.train.batch_size as f64 / ((fwd + bwd) / nb),
        infer_points_per_s: scores.len() as f64 / infer,
    })
}
