//! Training: shuffled submaps prepared by a loader thread while the network trains, DenseWeight
//! weighted RMSE (regression) or class-weighted NLL (classifier), validation on held-out maps,
//! checkpoints to resume from, the best weights kept, and the G-mean-optimal threshold on the
//! training data stored with the model.

use std::path::Path;
use std::sync::mpsc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use lts_core::{Progress, Unit};

use crate::config::ModelConfig;
use crate::data::{
    Augment, Batch, MapInput, Tile, make_submap, sample_members, thin_members, training_tiles,
};
use crate::error::{ModelError, Result};
use crate::loss::{class_weights, dense_weights, weighted_nll, weighted_rmse};
use crate::model_dir::{
    self, CONFIG, EpochRecord, INFO, LOG, ModelInfo, STATE, TrainState, WEIGHTS, checkpoint_files,
    is_checkpoint_file,
};
use crate::network::{BatchTensors, ModelKind, PointNet2};
use crate::optim::{Optimizer, OptimizerParams};
use crate::params::{ParamStore, Rng, save_tensors};

/// How to train.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Regression (LTS-NET) or the classifier baseline.
    pub kind: ModelKind,
    /// Continue from the folder's last checkpoint when there is one.
    pub resume: bool,
    /// Where the tensors live.
    pub device: Device,
    /// Submaps per forward pass during validation and threshold selection.
    pub eval_batch: usize,
    /// Validate every this many epochs (and after the last).
    pub validate_every: usize,
}

/// Binary truth from labels: at or above `threshold` is dynamic.
pub fn binarise(labels: &[f32], threshold: f32) -> Vec<bool> {
    labels.iter().map(|&l| l >= threshold).collect()
}

fn targets(m: &MapInput) -> Result<&[f32]> {
    m.target
        .as_deref()
        .filter(|t| t.len() == m.xyz.len())
        .ok_or_else(|| ModelError::Data(format!("{}: no labels for its points", m.name)))
}

/// ROC AUC and RMSE of `scores` against `labels` binarised at `thr`.
fn score_metrics(scores: &[f32], labels: &[f32], thr: f32) -> (f64, f64) {
    let truth = binarise(labels, thr);
    let auc = lts_eval::RocCurve::new(scores, &truth)
        .map(|r| r.auc())
        .unwrap_or(f64::NAN);
    let rmse = lts_eval::rmse(scores, labels).unwrap_or(f64::NAN);
    (auc, rmse)
}

/// A training submap's random augmentation under `t` (the scale and tilt draw nothing when
/// off, so a configuration without them trains exactly as before they existed).
fn augment(t: &crate::config::TrainConfig, rng: &mut Rng) -> Augment {
    let yaw = if t.rotate {
        (rng.uniform() * std::f64::consts::TAU) as f32
    } else {
        0.0
    };
    let mut sym = |a: f32| {
        if a > 0.0 {
            (rng.uniform() as f32 * 2.0 - 1.0) * a
        } else {
            0.0
        }
    };
    let scale = 1.0 + sym(t.scale_jitter);
    let tilt = [sym(t.tilt_deg.to_radians()), sym(t.tilt_deg.to_radians())];
    Augment {
        yaw,
        jitter: (t.jitter_m, t.jitter_clip_m),
        scale,
        tilt,
    }
}

/// Scores every map with `net` (tiled inference in `rotations` passes, scored as the
/// configuration says) and returns all scores
/// and all labels, map after map.
fn score_maps(
    net: &PointNet2,
    cfg: &ModelConfig,
    maps: &[MapInput],
    rotations: usize,
    opts: &TrainOptions,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (mut scores, mut labels) = (Vec::new(), Vec::new());
    for m in maps {
        let (s, _) = crate::predict::predict_map(
            net,
            cfg,
            m,
            opts.eval_batch,
            &crate::config::InferConfig {
                rotations,
                scoring: cfg.infer.scoring,
            },
            &opts.device,
            &lts_core::NoProgress,
        )?;
        scores.extend(s);
        labels.extend_from_slice(targets(m)?);
    }
    Ok((scores, labels))
}

struct Prepared {
    batch: Batch,
    target: Vec<f32>,
    weight: Vec<f32>,
}

fn remove_if_present(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(ModelError::Io {
            path: path.display().to_string(),
            source: e,
        }),
        _ => Ok(()),
    }
}

/// Removes every checkpoint in `out` but the one of epoch `keep`.
fn remove_checkpoints(out: &Path, keep: Option<usize>) -> Result<()> {
    let kept = keep.map(checkpoint_files);
    let entries = std::fs::read_dir(out).map_err(|e| ModelError::Io {
        path: out.display().to_string(),
        source: e,
    })?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if is_checkpoint_file(&name) && !kept.as_ref().is_some_and(|k| k.contains(&name)) {
            remove_if_present(&entry.path())?;
        }
    }
    Ok(())
}

/// Trains a model on `train` (validating on `val`) into the folder `out`.
pub fn train(
    cfg: &ModelConfig,
    train: &[MapInput],
    val: &[MapInput],
    out: &Path,
    opts: &TrainOptions,
    progress: &dyn Progress,
) -> Result<ModelInfo> {
    cfg.validate().map_err(|m| ModelError::Config {
        path: out.join(CONFIG).display().to_string(),
        message: m,
    })?;
    if train.is_empty() {
        return Err(ModelError::Data("no labelled map to train on".into()));
    }
    for m in train.iter().chain(val) {
        targets(m)?;
    }
    std::fs::create_dir_all(out).map_err(|e| ModelError::Io {
        path: out.display().to_string(),
        source: e,
    })?;
    let t = &cfg.train;
    let thr = t.label_threshold;

    // Per-point sample weights over the whole training set.
    let all_labels: Vec<f32> = train
        .iter()
        .flat_map(|m| m.target.iter().flatten().copied())
        .collect();
    let weights: Vec<Vec<f32>> = match opts.kind {
        ModelKind::Regression => {
            let w = dense_weights(&all_labels, t.dense_weight_alpha, t.dense_weight_eps);
            let mut off = 0;
            train
                .iter()
                .map(|m| {
                    let n = m.xyz.len();
                    off += n;
                    w[off - n..off].to_vec()
                })
                .collect()
        }
        ModelKind::Classifier => {
            let cw = class_weights(&binarise(&all_labels, thr));
            progress.line(&format!(
                "class weights: stable {:.3}, dynamic {:.3}",
                cw[0], cw[1]
            ));
            train
                .iter()
                .map(|m| targets(m).map(|l| l.iter().map(|&v| cw[(v >= thr) as usize]).collect()))
                .collect::<Result<_>>()?
        }
    };
    let tiles = training_tiles(train, &cfg.submap);
    let pairs: Vec<(usize, usize)> = tiles
        .iter()
        .enumerate()
        .flat_map(|(m, ts)| (0..ts.len()).map(move |k| (m, k)))
        .collect();
    if pairs.is_empty() {
        return Err(ModelError::Data(format!(
            "no submap of the training maps has {} points or more",
            cfg.submap.min_points
        )));
    }
    progress.line(&format!(
        "{} training submaps from {} map(s), {} points each",
        pairs.len(),
        train.len(),
        cfg.submap.points
    ));

    let mut ps = ParamStore::new(&opts.device, t.seed);
    let net = PointNet2::new(&mut ps, cfg, opts.kind)?;
    let mut opt = Optimizer::new(
        ps.trainable(),
        OptimizerParams {
            kind: t.optimizer,
            lr: t.lr,
            momentum: t.momentum,
            weight_decay: t.weight_decay,
        },
    );
    let mut state = TrainState {
        epochs_done: 0,
        steps: 0,
        best: None,
        history: Vec::new(),
    };
    let resumed = match opts.resume && out.join(STATE).is_file() {
        true => {
            let s: TrainState = model_dir::read_json(out, STATE)?;
            let [last, optimizer] = checkpoint_files(s.epochs_done);
            (out.join(&last).is_file() && out.join(&optimizer).is_file())
                .then_some((s, last, optimizer))
        }
        false => None,
    };
    match resumed {
        Some((s, last, optimizer)) => {
            ps.load(&out.join(last))?;
            let map = candle_core::safetensors::load(out.join(optimizer), &opts.device)?;
            opt.restore(&map, s.steps);
            state = s;
            progress.line(&format!("resuming after epoch {}", state.epochs_done));
        }
        // A fresh start: what a previous training left must not describe the new weights
        // (a model.json beside half-trained weights) if this one is interrupted.
        None => {
            for name in [INFO, STATE, WEIGHTS, LOG] {
                remove_if_present(&out.join(name))?;
            }
            remove_checkpoints(out, None)?;
        }
    }
    model_dir::write_json(out, CONFIG, cfg)?;

    let label_refs: Vec<&[f32]> = train.iter().map(targets).collect::<Result<_>>()?;
    let weight_refs: Vec<&[f32]> = weights.iter().map(Vec::as_slice).collect();
    // The time left in all, from the batches of this run so far (validation included).
    let run_start = Instant::now();
    let batches_per_epoch = pairs.len().div_ceil(t.batch_size.max(1));
    let epochs_to_run = t.epochs - state.epochs_done.min(t.epochs);
    let batches_to_run = batches_per_epoch * epochs_to_run;
    let mut batches_run = 0usize;
    for epoch in state.epochs_done + 1..=t.epochs {
        let e_start = Instant::now();
        let lr = t.lr
            * t.lr_decay
                .powi(((epoch - 1) / t.lr_decay_every.max(1)) as i32);
        opt.set_lr(lr);
        let mut order = pairs.clone();
        let mut rng = Rng::new(t.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9));
        rng.shuffle(&mut order);
        let chunks: Vec<Vec<(usize, usize)>> =
            order.chunks(t.batch_size).map(|c| c.to_vec()).collect();
        let n_batches = chunks.len();
        progress.phase(
            &format!("epoch {epoch}/{}", t.epochs),
            Some(n_batches as u64),
            Unit::Items,
        );
        let (mut loss_sum, mut seen) = (0f64, 0usize);
        let result: Result<()> = std::thread::scope(|scope| {
            let (tx, rx) = mpsc::sync_channel::<Prepared>(t.prefetch.max(1));
            let tiles = &tiles;
            let label_refs = &label_refs;
            let weight_refs = &weight_refs;
            scope.spawn(move || {
                for (b, chunk) in chunks.into_iter().enumerate() {
                    let mut rng = Rng::new(
                        t.seed ^ ((epoch as u64) << 32) ^ (b as u64).wrapping_mul(0x2545_F491),
                    );
                    let mut maps = Vec::with_capacity(chunk.len());
                    let mut subs = Vec::with_capacity(chunk.len());
                    for (m, k) in chunk {
                        let tile: &Tile = &tiles[m][k];
                        let thinned;
                        let members: &[u32] = if t.density_min < 1.0 {
                            let keep = t.density_min + (1.0 - t.density_min) * rng.uniform() as f32;
                            thinned = thin_members(&tile.members, keep, &mut rng);
                            &thinned
                        } else {
                            &tile.members
                        };
                        let pts = sample_members(members, cfg.submap.points, &mut rng);
                        let aug = augment(t, &mut rng);
                        subs.push(make_submap(&train[m], tile, pts, aug, &mut rng));
                        maps.push(m);
                    }
                    let batch = Batch::new(cfg, maps, subs);
                    let target = batch.gather(label_refs);
                    let weight = batch.gather(weight_refs);
                    if tx
                        .send(Prepared {
                            batch,
                            target,
                            weight,
                        })
                        .is_err()
                    {
                        return;
                    }
                }
            });
            let mut b_start = Instant::now();
            for (done, p) in rx.into_iter().enumerate() {
                let bt = BatchTensors::new(&p.batch.plan, &p.batch.features, &opts.device)?;
                let y = net.forward(&bt, true)?;
                let rows = p.target.len();
                let w = Tensor::from_vec(p.weight, rows, &opts.device)?;
                let loss = match opts.kind {
                    ModelKind::Regression => {
                        let pred = candle_nn::ops::sigmoid(&y)?.squeeze(1)?;
                        let target = Tensor::from_vec(p.target, rows, &opts.device)?;
                        weighted_rmse(&pred, &target, &w)?
                    }
                    ModelKind::Classifier => {
                        let cls: Vec<u32> = p.target.iter().map(|&l| (l >= thr) as u32).collect();
                        let target = Tensor::from_vec(cls, rows, &opts.device)?;
                        weighted_nll(&y, &target, &w)?
                    }
                };
                let grads = loss.backward()?;
                opt.step(&grads)?;
                let l = loss.to_scalar::<f32>()? as f64;
                if !l.is_finite() {
                    return Err(ModelError::Data(format!(
                        "the training loss became {l} in epoch {epoch}; lower the learning rate"
                    )));
                }
                loss_sum += l * p.batch.submaps.len() as f64;
                seen += p.batch.submaps.len();
                let rate = p.batch.submaps.len() as f64 / b_start.elapsed().as_secs_f64().max(1e-9);
                b_start = Instant::now();
                progress.position(done as u64 + 1);
                batches_run += 1;
                let per_batch = run_start.elapsed().as_secs_f64() / batches_run as f64;
                let left = per_batch * batches_to_run.saturating_sub(batches_run) as f64;
                if batches_run == 2.min(batches_to_run) {
                    // Said once, early (the first batch also warms the allocator up).
                    progress.line(&format!(
                        "{:.2} s per batch of {} submaps: an epoch of {batches_per_epoch} batches takes about {}, the {} epochs to run about {}",
                        per_batch,
                        t.batch_size,
                        lts_core::progress::duration_words(per_batch * batches_per_epoch as f64),
                        epochs_to_run,
                        lts_core::progress::duration_words(per_batch * batches_to_run as f64)
                    ));
                }
                progress.status(&format!(
                    "loss {l:.4}, {rate:.2} submaps/s, about {} left in all",
                    lts_core::progress::duration_words(left)
                ));
            }
            Ok(())
        });
        result?;
        let mut record = EpochRecord {
            epoch,
            loss: loss_sum / seen.max(1) as f64,
            lr,
            submaps_per_s: seen as f64 / e_start.elapsed().as_secs_f64().max(1e-9),
            val_auc: None,
            val_rmse: None,
            seconds: 0.0,
        };
        let validate =
            !val.is_empty() && (epoch % opts.validate_every.max(1) == 0 || epoch == t.epochs);
        if validate {
            // One pass is enough to rank the epochs; the kept weights' threshold (below) is
            // found with the passes inference will use.
            let (s_all, l_all) = score_maps(&net, cfg, val, 1, opts)?;
            let (auc, rmse) = score_metrics(&s_all, &l_all, thr);
            record.val_auc = Some(auc);
            record.val_rmse = Some(rmse);
        }
        record.seconds = e_start.elapsed().as_secs_f64();
        // Selection: validation AUC where there is validation, else the negated training loss.
        let metric = match (val.is_empty(), record.val_auc) {
            (false, Some(a)) if a.is_finite() => Some(a),
            (false, _) => None,
            (true, _) => Some(-record.loss),
        };
        if let Some(mv) = metric
            && state.best.is_none_or(|(_, b)| mv > b)
        {
            state.best = Some((epoch, mv));
            ps.save(&out.join(WEIGHTS))?;
        }
        state.epochs_done = epoch;
        state.steps = opt.steps();
        state.history.push(record.clone());
        // Checkpoint: weights and optimiser under this epoch's names, then the state that points
        // at them, then the older checkpoints go.
        let [last, optimizer] = checkpoint_files(epoch);
        ps.save(&out.join(last))?;
        let (om, _) = opt.state();
        save_tensors(&om, &out.join(optimizer))?;
        let log: String = state
            .history
            .iter()
            .filter_map(|r| serde_json::to_string(r).ok())
            .map(|l| l + "\n")
            .collect();
        lts_core::atomic::write_bytes_atomic(&out.join(LOG), log.as_bytes()).map_err(|e| {
            ModelError::Io {
                path: out.join(LOG).display().to_string(),
                source: e,
            }
        })?;
        model_dir::write_json(out, STATE, &state)?;
        remove_checkpoints(out, Some(epoch))?;
        progress.line(&record.summary_line());
    }
    if !out.join(WEIGHTS).is_file() {
        ps.save(&out.join(WEIGHTS))?;
    }

    // The kept weights, scored on the training maps: threshold and training metrics.
    ps.load(&out.join(WEIGHTS))?;
    let (s_all, l_all) = score_maps(&net, cfg, train, cfg.infer.rotations, opts)?;
    // One ROC curve of the training scores gives both the threshold and the AUC.
    let roc = lts_eval::RocCurve::new(&s_all, &binarise(&l_all, thr)).ok();
    let threshold = roc.as_ref().map_or(0.5, |r| r.gmean_optimal().threshold);
    let train_auc = roc.as_ref().map_or(f64::NAN, |r| r.auc());
    let train_rmse = lts_eval::rmse(&s_all, &l_all).unwrap_or(f64::NAN);
    let info = ModelInfo {
        kind: opts.kind,
        threshold: if threshold.is_finite() {
            threshold
        } else {
            0.5
        },
        label_threshold: thr,
        trained_on: train.iter().map(|m| m.name.clone()).collect(),
        validated_on: val.iter().map(|m| m.name.clone()).collect(),
        epochs: state.epochs_done,
        best_epoch: state.best.map_or(state.epochs_done, |b| b.0),
        parameters: ps.count(),
        train_auc: Some(train_auc).filter(|v| v.is_finite()),
        train_rmse: Some(train_rmse).filter(|v| v.is_finite()),
        train_seconds: state.history.iter().map(|r| r.seconds).sum::<f64>(),
        created_at: chrono::Utc::now().to_rfc3339(),
        lts_version: env!("CARGO_PKG_VERSION").to_owned(),
    };
    model_dir::write_json(out, INFO, &info)?;
    Ok(info)
}
