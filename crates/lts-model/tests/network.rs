//! The network as a whole: gradients reach every parameter, a small network overfits a small
//! labelled submap, training resumes where it stopped, and inference scores every point.

use candle_core::{Device, Tensor};
use lts_core::NoProgress;
use lts_model::config::{ModelConfig, Scoring};
use lts_model::data::{Augment, Batch, MapInput, make_submap, sample_members, tiles};
use lts_model::geometry::DensePlan;
use lts_model::loss::weighted_rmse;
use lts_model::model_dir::TrainedModel;
use lts_model::network::{BatchTensors, DenseQueries, ModelKind, PointNet2};
use lts_model::optim::{Optimizer, OptimizerParams};
use lts_model::params::{ParamStore, Rng};
use lts_model::train::{TrainOptions, train};

fn scene(seed: u64, w: f32, l: f32) -> MapInput {
    lts_model::synthetic::lot(seed, w, l)
}

fn one_batch(cfg: &ModelConfig, map: &MapInput, n: usize) -> (Batch, Vec<f32>) {
    let t = tiles(map, &cfg.submap);
    let mut rng = Rng::new(5);
    let tile = t.iter().max_by_key(|t| t.members.len()).expect("a tile");
    let subs: Vec<_> = (0..n)
        .map(|_| {
            let pts = sample_members(&tile.members, cfg.submap.points, &mut rng);
            make_submap(map, tile, pts, Augment::NONE, &mut rng)
        })
        .collect();
    let b = Batch::new(cfg, vec![0; n], subs);
    let labels = map.target.as_ref().expect("labels");
    let y = b.gather(&[labels.as_slice()]);
    (b, y)
}

#[test]
fn every_parameter_receives_a_gradient() -> lts_model::Result<()> {
    let cfg = ModelConfig::tiny();
    let map = scene(1, 12.0, 8.0);
    let (b, y) = one_batch(&cfg, &map, 2);
    for kind in [ModelKind::Regression, ModelKind::Classifier] {
        let mut ps = ParamStore::new(&Device::Cpu, 3);
        let net = PointNet2::new(&mut ps, &cfg, kind)?;
        let t = BatchTensors::new(&b.plan, &b.features, &Device::Cpu)?;
        let out = net.forward(&t, true)?;
        let rows = y.len();
        let loss = match kind {
            ModelKind::Regression => {
                let p = candle_nn::ops::sigmoid(&out)?.squeeze(1)?;
                weighted_rmse(
                    &p,
                    &Tensor::new(y.as_slice(), &Device::Cpu)?,
                    &Tensor::ones(rows, candle_core::DType::F32, &Device::Cpu)?,
                )?
            }
            ModelKind::Classifier => {
                let cls: Vec<u32> = y.iter().map(|&v| (v >= 0.5) as u32).collect();
                lts_model::loss::weighted_nll(
                    &out,
                    &Tensor::new(cls.as_slice(), &Device::Cpu)?,
                    &Tensor::ones(rows, candle_core::DType::F32, &Device::Cpu)?,
                )?
            }
        };
        let grads = loss.backward()?;
        let mut missing = Vec::new();
        for (name, var) in ps.trainable() {
            match grads.get(var.as_tensor()) {
                Some(g) => {
                    let s = g.abs()?.sum_all()?.to_scalar::<f32>()?;
                    if s.is_nan() || s <= 0.0 {
                        missing.push(format!("{name} (zero)"));
                    }
                }
                None => missing.push(format!("{name} (none)")),
            }
        }
        assert!(missing.is_empty(), "{kind}: no gradient for {missing:?}");
    }
    Ok(())
}

#[test]
fn a_small_network_overfits_a_small_submap() -> lts_model::Result<()> {
    let mut cfg = ModelConfig::tiny();
    cfg.submap.size_m = 8.0;
    let map = scene(2, 8.0, 8.0);
    let (b, y) = one_batch(&cfg, &map, 1);
    let mut ps = ParamStore::new(&Device::Cpu, 1);
    let net = PointNet2::new(&mut ps, &cfg, ModelKind::Regression)?;
    let mut opt = Optimizer::new(
        ps.trainable(),
        OptimizerParams {
            kind: lts_model::config::OptimizerKind::Adamw,
            lr: 0.01,
            momentum: 0.0,
            weight_decay: 0.0,
        },
    );
    let t = BatchTensors::new(&b.plan, &b.features, &Device::Cpu)?;
    let target = Tensor::new(y.as_slice(), &Device::Cpu)?;
    let w = Tensor::ones(y.len(), candle_core::DType::F32, &Device::Cpu)?;
    for _ in 0..150 {
        let p = candle_nn::ops::sigmoid(&net.forward(&t, true)?)?.squeeze(1)?;
        let loss = weighted_rmse(&p, &target, &w)?;
        opt.step(&loss.backward()?)?;
    }
    // In inference mode (running batch-norm statistics), on the same submap.
    let s = net.scores(&t)?;
    let rmse = lts_eval::rmse(&s, &y).expect("rmse");
    assert!(rmse < 0.05, "RMSE after overfitting: {rmse}");
    // Scored as queries of the dense path, the submap's own points get the same scores: the
    // interpolation to them is the one their plan holds, and every later step is per point.
    let plan = DensePlan::new(&b.plan, &[b.submaps[0].xyz.as_slice()]);
    let q = DenseQueries::new(&b.features, &plan.interp_idx, &plan.interp_w, &Device::Cpu)?;
    let dense = net.scores_at(&net.encode(&t)?, &q)?;
    let worst = s
        .iter()
        .zip(&dense)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-5,
        "dense scores of the input points differ by {worst}"
    );
    Ok(())
}

/// ROC AUC of `scores` against `labels` >= 0.5, by the rank-sum formula (ties averaged).
fn auc(scores: &[f32], labels: &[f32]) -> f64 {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let mut ranks = vec![0.0f64; scores.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && scores[order[j + 1]] == scores[order[i]] {
            j += 1;
        }
        for k in i..=j {
            ranks[order[k]] = (i + j) as f64 / 2.0 + 1.0;
        }
        i = j + 1;
    }
    let pos: Vec<usize> = (0..labels.len()).filter(|&i| labels[i] >= 0.5).collect();
    let (np, nn) = (pos.len() as f64, (labels.len() - pos.len()) as f64);
    let sum: f64 = pos.iter().map(|&i| ranks[i]).sum();
    (sum - np * (np + 1.0) / 2.0) / (np * nn)
}

/// Pearson correlation of two score lists.
fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (
        a.iter().map(|&v| v as f64).sum::<f64>() / n,
        b.iter().map(|&v| v as f64).sum::<f64>() / n,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (x as f64 - ma, y as f64 - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    sab / (saa * sbb).sqrt()
}

#[test]
fn dense_scoring_ranks_points_as_scoring_every_point_does() -> lts_model::Result<()> {
    // A trained tiny model on lots dense enough that a tile holds several submaps' worth of
    // points, so that the two scorings differ: `cover` runs every point through the network,
    // `dense` runs a sample of each tile and interpolates to the rest.
    let mut cfg = ModelConfig::tiny();
    cfg.train.epochs = 6;
    let trainm = vec![lts_model::synthetic::dense_lot(3, 24.0, 18.0, 3.0)];
    let val = lts_model::synthetic::dense_lot(4, 20.0, 18.0, 3.0);
    let dir = tempfile::tempdir().expect("tmp");
    let opts = TrainOptions {
        kind: ModelKind::Regression,
        resume: false,
        device: Device::Cpu,
        eval_batch: 4,
        validate_every: 100,
    };
    train(&cfg, &trainm, &[], dir.path(), &opts, &NoProgress)?;
    let model = TrainedModel::load(dir.path(), &Device::Cpu)?;
    let most = tiles(&val, &cfg.submap)
        .iter()
        .map(|t| t.members.len())
        .max()
        .unwrap_or(0);
    assert!(
        most > 3 * cfg.submap.points,
        "{most} points in the fullest tile"
    );
    let labels = val.target.clone().expect("labels");
    let mut scored = Vec::new();
    for scoring in [Scoring::Cover, Scoring::Dense] {
        let infer = model.infer(Some(2), Some(scoring));
        let (s, votes) = model.predict(&val, 4, &infer, &NoProgress)?;
        assert!(
            votes.iter().all(|&v| v >= 2),
            "{scoring}: a point was not scored"
        );
        scored.push(s);
    }
    let (a_cover, a_dense) = (auc(&scored[0], &labels), auc(&scored[1], &labels));
    let r = correlation(&scored[0], &scored[1]);
    assert!(a_cover > 0.8, "the model learnt little: ROC AUC {a_cover}");
    assert!(
        (a_cover - a_dense).abs() < 0.01,
        "ROC AUC {a_cover} (cover) against {a_dense} (dense)"
    );
    // The same ranking within a tolerance (0.986 measured when this was written), and not the
    // same computation: the interpolated scores differ.
    assert!(r > 0.95, "scores correlate by {r}");
    assert!(
        scored[0]
            .iter()
            .zip(&scored[1])
            .any(|(a, b)| (a - b).abs() > 1e-3)
    );
    // The same dense scores to the bit whatever the threads and the batch size: batches run
    // side by side on the CPU, and are sampled and voted in order.
    let infer = model.infer(Some(2), Some(Scoring::Dense));
    for (threads, batch) in [(1, 1), (3, 4), (2, 3)] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a thread pool");
        let (s, _) = pool.install(|| model.predict(&val, batch, &infer, &NoProgress))?;
        assert!(
            s.iter()
                .zip(&scored[1])
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{threads} threads, batches of {batch}: other scores"
        );
    }
    Ok(())
}

#[test]
fn training_resumes_where_it_stopped_and_inference_scores_every_point() -> lts_model::Result<()> {
    let mut cfg = ModelConfig::tiny();
    cfg.train.epochs = 2;
    cfg.submap.size_m = 6.0;
    let trainm = vec![scene(3, 14.0, 8.0)];
    let val = vec![scene(4, 10.0, 8.0)];
    let dir = tempfile::tempdir().expect("tmp");
    let opts = TrainOptions {
        kind: ModelKind::Regression,
        resume: false,
        device: Device::Cpu,
        eval_batch: 4,
        validate_every: 1,
    };
    let straight = dir.path().join("straight");
    let info = train(&cfg, &trainm, &val, &straight, &opts, &NoProgress)?;
    assert_eq!(info.epochs, 2);
    assert!((0.0..=1.0).contains(&info.threshold));
    // One epoch, then "interrupted", then resumed for the second.
    let resumed = dir.path().join("resumed");
    let mut one = cfg.clone();
    one.train.epochs = 1;
    train(&one, &trainm, &val, &resumed, &opts, &NoProgress)?;
    let again = TrainOptions {
        resume: true,
        ..opts.clone()
    };
    let info2 = train(&cfg, &trainm, &val, &resumed, &again, &NoProgress)?;
    assert_eq!(info2.epochs, 2);
    let a = candle_core::safetensors::load(
        straight.join(&lts_model::model_dir::checkpoint_files(2)[0]),
        &Device::Cpu,
    )?;
    let b = candle_core::safetensors::load(
        resumed.join(&lts_model::model_dir::checkpoint_files(2)[0]),
        &Device::Cpu,
    )?;
    for (name, ta) in &a {
        let tb = &b[name];
        let d = (ta - tb)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(d < 1e-4, "{name} differs by {d} after resuming");
    }
    let model = TrainedModel::load(&straight, &Device::Cpu)?;
    assert_eq!(model.config.infer.scoring, Scoring::Dense);
    let one = model.infer(None, None);
    let (scores, votes) = model.predict(&val[0], 3, &one, &lts_core::NoProgress)?;
    assert_eq!(scores.len(), val[0].xyz.len());
    assert!(votes.iter().all(|&v| v >= 1), "a point was never scored");
    assert!(scores.iter().all(|s| (0.0..=1.0).contains(s)));
    // Dense scoring: every point is scored exactly once by every tile that holds it; in three
    // passes at different headings, three times, and the headings change what the network
    // sees. Scoring every point as an input point, at least once per tile (more often where
    // it fills up a short submap).
    let mut held = vec![0u32; val[0].xyz.len()];
    for t in tiles(&val[0], &model.config.submap) {
        for &m in &t.members {
            held[m as usize] += 1;
        }
    }
    assert!(votes.iter().zip(&held).all(|(&v, &h)| v == h && h >= 1));
    let (turned, votes3) = model.predict(
        &val[0],
        3,
        &model.infer(Some(3), None),
        &lts_core::NoProgress,
    )?;
    assert!(votes3.iter().zip(&held).all(|(&v, &h)| v == 3 * h));
    let (_, covered) = model.predict(
        &val[0],
        3,
        &model.infer(None, Some(Scoring::Cover)),
        &lts_core::NoProgress,
    )?;
    assert!(covered.iter().zip(&held).all(|(&v, &h)| v >= h));
    let (once, thrice) = (votes.iter().sum::<u32>(), votes3.iter().sum::<u32>());
    assert!(
        thrice > 2 * once,
        "{thrice} votes in three passes, {once} in one"
    );
    assert!(
        turned
            .iter()
            .zip(&scores)
            .any(|(t, s)| (t - s).abs() > 1e-6)
    );
    assert!(turned.iter().all(|s| (0.0..=1.0).contains(s)));
    Ok(())
}
