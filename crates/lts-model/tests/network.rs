//! The network as a whole: gradients reach every parameter, a small network overfits a small
//! labelled submap, training resumes where it stopped, and inference scores every point.

use candle_core::{Device, Tensor};
use lts_core::NoProgress;
use lts_model::config::ModelConfig;
use lts_model::data::{Augment, Batch, MapInput, make_submap, sample_members, tiles};
use lts_model::loss::weighted_rmse;
use lts_model::model_dir::TrainedModel;
use lts_model::network::{BatchTensors, ModelKind, PointNet2};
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
    let (scores, votes) = model.predict(&val[0], 3, None, &lts_core::NoProgress)?;
    assert_eq!(scores.len(), val[0].xyz.len());
    assert!(votes.iter().all(|&v| v >= 1), "a point was never scored");
    assert!(scores.iter().all(|s| (0.0..=1.0).contains(s)));
    // Every point is scored at least once by every tile that holds it (more often where it
    // fills up a short submap); in three passes at different headings, at least three times
    // as often, and the headings change what the network sees.
    let mut held = vec![0u32; val[0].xyz.len()];
    for t in tiles(&val[0], &model.config.submap) {
        for &m in &t.members {
            held[m as usize] += 1;
        }
    }
    assert!(votes.iter().zip(&held).all(|(&v, &h)| v >= h && h >= 1));
    let (turned, votes3) = model.predict(&val[0], 3, Some(3), &lts_core::NoProgress)?;
    assert!(votes3.iter().zip(&held).all(|(&v, &h)| v >= 3 * h));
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
