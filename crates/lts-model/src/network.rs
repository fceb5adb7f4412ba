//! The PointNet++ encoder-decoder of LTS-NET: set abstraction (sample, group, shared MLP, max
//! pool), feature propagation (3-NN inverse-distance interpolation, skip link, shared MLP) and a
//! per-point head, either a sigmoid regression of stability or the paper's two-class baseline.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::Result;
use crate::geometry::BatchPlan;
use crate::layers::{BatchNorm, Dense, DenseBnRelu};
use crate::ops::group_max;
use crate::params::ParamStore;

/// What the head predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// LTS-NET: one sigmoid output, the stability in [0, 1].
    Regression,
    /// The paper's baseline: two log-probabilities (stable, dynamic).
    Classifier,
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ModelKind::Regression => "regression",
            ModelKind::Classifier => "classifier",
        })
    }
}

impl std::str::FromStr for ModelKind {
    type Err = String;

    /// `regression` or `classifier`, as `Display` writes them.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "regression" => Ok(ModelKind::Regression),
            "classifier" => Ok(ModelKind::Classifier),
            _ => Err(format!("{s:?}: want regression or classifier")),
        }
    }
}

/// Input channels per point: xyz relative to the submap centre (z above the ground) and the
/// normal.
pub const INPUT_CHANNELS: usize = 6;

struct SetAbstraction {
    radius: f32,
    first: DenseBnRelu,
    rest: Vec<DenseBnRelu>,
}

struct FeaturePropagation {
    /// First layer, split: the part applied to the interpolated coarse features...
    coarse: Dense,
    /// ...and the part applied to the skip link.
    skip: Dense,
    bn: BatchNorm,
    rest: Vec<DenseBnRelu>,
}

/// The network.
pub struct PointNet2 {
    kind: ModelKind,
    sa: Vec<SetAbstraction>,
    fp: Vec<FeaturePropagation>,
    head: Vec<DenseBnRelu>,
    out: Dense,
}

/// A batch's inputs as tensors on the network's device.
pub struct BatchTensors {
    /// Per-point input features `[batch * points, 6]`.
    pub features: Tensor,
    xyz: Vec<Tensor>,
    group: Vec<Tensor>,
    interp_idx: Vec<Tensor>,
    interp_w: Vec<Tensor>,
}

fn xyz_tensor(xyz: &[[f32; 3]], device: &Device) -> Result<Tensor> {
    let flat: Vec<f32> = xyz.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (xyz.len(), 3), device)?)
}

impl BatchTensors {
    /// Moves a plan and its features (`[batch * points][6]`) to `device`.
    pub fn new(
        plan: &BatchPlan,
        features: &[[f32; INPUT_CHANNELS]],
        device: &Device,
    ) -> Result<Self> {
        let flat: Vec<f32> = features.iter().flatten().copied().collect();
        let features = Tensor::from_vec(flat, (features.len(), INPUT_CHANNELS), device)?;
        let mut xyz = vec![xyz_tensor(&plan.xyz, device)?];
        let mut group = Vec::new();
        let mut interp_idx = Vec::new();
        let mut interp_w = Vec::new();
        for l in &plan.levels {
            xyz.push(xyz_tensor(&l.xyz, device)?);
            group.push(Tensor::from_slice(&l.group, l.group.len(), device)?);
            interp_idx.push(Tensor::from_slice(
                &l.interp_idx,
                l.interp_idx.len(),
                device,
            )?);
            interp_w.push(Tensor::from_slice(
                &l.interp_w,
                (l.interp_w.len() / 3, 3, 1),
                device,
            )?);
        }
        Ok(BatchTensors {
            features,
            xyz,
            group,
            interp_idx,
            interp_w,
        })
    }

    /// Every tensor by name, for handing the batch to another framework: `features`,
    /// `xyz{l}` for level l (0 the input points), and per set-abstraction layer i `group{i}`,
    /// `interp_idx{i}` (u32) and `interp_w{i}`.
    pub fn named(&self) -> std::collections::HashMap<String, Tensor> {
        let mut map =
            std::collections::HashMap::from([("features".to_owned(), self.features.clone())]);
        for (l, t) in self.xyz.iter().enumerate() {
            map.insert(format!("xyz{l}"), t.clone());
        }
        for (i, ((g, idx), w)) in self
            .group
            .iter()
            .zip(&self.interp_idx)
            .zip(&self.interp_w)
            .enumerate()
        {
            map.insert(format!("group{i}"), g.clone());
            map.insert(format!("interp_idx{i}"), idx.clone());
            map.insert(format!("interp_w{i}"), w.clone());
        }
        map
    }
}

fn mlp(
    ps: &mut ParamStore,
    name: &str,
    input: usize,
    widths: &[usize],
) -> Result<Vec<DenseBnRelu>> {
    let mut out = Vec::new();
    let mut c = input;
    for (i, &w) in widths.iter().enumerate() {
        out.push(DenseBnRelu::new(ps, &format!("{name}.{i}"), c, w)?);
        c = w;
    }
    Ok(out)
}

impl PointNet2 {
    /// Builds the network of `cfg` with its parameters in `ps`.
    pub fn new(ps: &mut ParamStore, cfg: &ModelConfig, kind: ModelKind) -> Result<Self> {
        let mut sa = Vec::new();
        let mut widths = vec![INPUT_CHANNELS];
        let mut c = INPUT_CHANNELS;
        for (i, l) in cfg.sa.iter().enumerate() {
            let name = format!("sa{i}");
            let first = DenseBnRelu::new(ps, &format!("{name}.0"), 3 + c, l.mlp[0])?;
            let rest = mlp(ps, &format!("{name}.rest"), l.mlp[0], &l.mlp[1..])?;
            sa.push(SetAbstraction {
                radius: l.radius,
                first,
                rest,
            });
            c = *l.mlp.last().unwrap_or(&c);
            widths.push(c);
        }
        let mut fp = Vec::new();
        let levels = cfg.sa.len();
        for (i, f) in cfg.fp.iter().enumerate() {
            let skip_c = widths[levels - 1 - i];
            let name = format!("fp{i}");
            let first_w = f.mlp[0];
            fp.push(FeaturePropagation {
                coarse: Dense::new(ps, &format!("{name}.coarse"), c, first_w, false)?,
                skip: Dense::new(ps, &format!("{name}.skip"), skip_c, first_w, false)?,
                bn: BatchNorm::new(ps, &format!("{name}.bn"), first_w)?,
                rest: mlp(ps, &format!("{name}.rest"), first_w, &f.mlp[1..])?,
            });
            c = *f.mlp.last().unwrap_or(&c);
        }
        let head = mlp(ps, "head", c, &cfg.head)?;
        let c = *cfg.head.last().unwrap_or(&c);
        let outputs = match kind {
            ModelKind::Regression => 1,
            ModelKind::Classifier => 2,
        };
        let out = Dense::new(ps, "out", c, outputs, true)?;
        Ok(PointNet2 {
            kind,
            sa,
            fp,
            head,
            out,
        })
    }

    /// What the head predicts.
    pub fn kind(&self) -> ModelKind {
        self.kind
    }

    /// The raw outputs: `[batch * points, 1]` logits (regression; apply a sigmoid) or
    /// `[batch * points, 2]` log-probabilities (classifier).
    pub fn forward(&self, t: &BatchTensors, train: bool) -> Result<Tensor> {
        let mut feats = vec![t.features.clone()];
        for (i, l) in self.sa.iter().enumerate() {
            let prev = &feats[i];
            let scale = 1.0 / l.radius as f64;
            let x_prev = (&t.xyz[i] * scale)?;
            let x_cent = (&t.xyz[i + 1] * scale)?;
            // The first layer is linear before its batch norm, so it can run once per point
            // and be gathered afterwards: W [dx/r, f] = W [x/r, f] - W_x c/r.
            let w = l.first.dense.weight();
            let h = Tensor::cat(&[&x_prev, prev], 1)?.matmul(&w.t()?)?;
            let wx = w.narrow(1, 0, 3)?;
            let hc = x_cent.matmul(&wx.t()?)?;
            let groups = hc.dim(0)?;
            let k = t.group[i].dim(0)? / groups.max(1);
            let c1 = h.dim(1)?;
            let g = h
                .index_select(&t.group[i], 0)?
                .reshape((groups, k, c1))?
                .broadcast_sub(&hc.unsqueeze(1)?)?
                .reshape((groups * k, c1))?;
            let mut x = l.first.activate(&g, train)?;
            for layer in &l.rest {
                x = layer.forward(&x, train)?;
            }
            let c = x.dim(1)?;
            feats.push(group_max(&x.reshape((groups, k, c))?)?);
        }
        let levels = self.sa.len();
        let mut x = feats[levels].clone();
        for (i, f) in self.fp.iter().enumerate() {
            let coarse_level = levels - 1 - i; // index into interp tensors
            let skip = &feats[levels - 1 - i];
            let hc = f.coarse.forward(&x)?;
            let rows = skip.dim(0)?;
            let d = hc.dim(1)?;
            let interp = hc
                .index_select(&t.interp_idx[coarse_level], 0)?
                .reshape((rows, 3, d))?
                .broadcast_mul(&t.interp_w[coarse_level])?
                .sum(1)?;
            let pre = (interp + f.skip.forward(skip)?)?;
            x = f.bn.forward_relu(&pre, train)?;
            for layer in &f.rest {
                x = layer.forward(&x, train)?;
            }
        }
        for layer in &self.head {
            x = layer.forward(&x, train)?;
        }
        let y = self.out.forward(&x)?;
        Ok(match self.kind {
            ModelKind::Regression => y,
            ModelKind::Classifier => candle_nn::ops::log_softmax(&y, 1)?,
        })
    }

    /// Per-point stability in [0, 1]: the sigmoid of the regression, or the classifier's
    /// probability of "dynamic".
    pub fn scores(&self, t: &BatchTensors) -> Result<Vec<f32>> {
        let y = self.forward(t, false)?;
        let s = match self.kind {
            ModelKind::Regression => candle_nn::ops::sigmoid(&y)?.squeeze(1)?,
            ModelKind::Classifier => y.narrow(1, 1, 1)?.exp()?.squeeze(1)?,
        };
        Ok(s.to_dtype(DType::F32)?.to_vec1()?)
    }
}
