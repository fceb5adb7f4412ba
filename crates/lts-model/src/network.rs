//! The PointNet++ encoder-decoder of LTS-NET: set abstraction (sample, group, shared MLP, max
//! pool), feature propagation (3-NN inverse-distance interpolation, skip link, shared MLP) and a
//! per-point head, either a sigmoid regression of stability or the paper's two-class baseline.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::ModelConfig;
use crate::error::Result;
use crate::geometry::{BatchPlan, DensePlan};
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

impl SetAbstraction {
    /// The layer folded for inference on the CPU: its first layer's product for the points'
    /// inputs and for the centroids, its batch norm as a scale and shift, the rest folded.
    fn folded(&self) -> Result<crate::folded::Abstraction> {
        use crate::folded::{Abstraction, Chain, Folded};
        let (scale, shift) = self.first.bn().inference_affine()?;
        let mut rest = Vec::new();
        for layer in &self.rest {
            rest.push(Folded::block(layer)?);
        }
        // The products alone, as the tensor path takes them: `W [x/r, f]` and `W_x c/r`.
        let w = self.first.dense.weight();
        let out = w.dim(0)?;
        let product = |w: &Tensor| Folded::scaled(w, &vec![1.0; out], vec![0.0; out], false);
        Abstraction::new(
            self.radius,
            product(w)?,
            product(&w.narrow(1, 0, 3)?)?,
            (
                scale.to_dtype(DType::F32)?.to_vec1()?,
                shift.to_dtype(DType::F32)?.to_vec1()?,
            ),
            Chain::new(out, rest)?,
        )
    }
}

struct FeaturePropagation {
    /// First layer, split: the part applied to the interpolated coarse features...
    coarse: Dense,
    /// ...and the part applied to the skip link.
    skip: Dense,
    bn: BatchNorm,
    rest: Vec<DenseBnRelu>,
}

impl FeaturePropagation {
    /// Interpolates the coarse features `x` to the finer points (3 rows of `x` per point,
    /// `idx` `[n * 3]`, weights `w` `[n, 3, 1]`), adds the skip link `skip` `[n, c]`, MLP.
    fn forward(
        &self,
        x: &Tensor,
        skip: &Tensor,
        idx: &Tensor,
        w: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let hc = self.coarse.forward(x)?;
        let interp = crate::ops::interpolate(&hc, idx, w)?;
        let pre = (interp + self.skip.forward(skip)?)?;
        let mut x = off_graph(self.bn.forward_relu(&pre, train)?, train);
        for layer in &self.rest {
            x = off_graph(layer.forward(&x, train)?, train);
        }
        Ok(x)
    }

    /// The layer folded for inference on the CPU: the coarse features' part of the first
    /// layer scaled by its batch norm (applied once per coarse point), the skip part, the rest
    /// per fine point, then the layers `after` and the output layer `out` where given.
    fn folded(
        &self,
        after: &[DenseBnRelu],
        out: Option<&Dense>,
        output: crate::folded::Output,
    ) -> Result<crate::folded::Propagation> {
        use crate::folded::{Chain, Folded, Propagation};
        let (scale, shift) = self.bn.inference_affine()?;
        let scale: Vec<f32> = scale.to_dtype(DType::F32)?.to_vec1()?;
        let zeros = vec![0.0; scale.len()];
        let coarse = Folded::scaled(self.coarse.weight(), &scale, zeros, false)?;
        let skip = Folded::scaled(
            self.skip.weight(),
            &scale,
            shift.to_dtype(DType::F32)?.to_vec1()?,
            false,
        )?;
        let mut layers = Vec::new();
        for l in self.rest.iter().chain(after) {
            layers.push(Folded::block(l)?);
        }
        if let Some(d) = out {
            layers.push(Folded::dense(d)?);
        }
        Propagation::new(coarse, skip, Chain::new(scale.len(), layers)?, output)
    }
}

/// A layer's output, taken off the autograd graph in inference. The parameters are variables,
/// so every tensor computed from them records the operation and holds its inputs: without this
/// an inference batch would keep every intermediate tensor alive until its scores were read,
/// instead of freeing each as soon as the next layer has used it.
fn off_graph(x: Tensor, train: bool) -> Tensor {
    if train { x } else { x.detach() }
}

/// How a forward pass runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Training: batch statistics, the graph recorded.
    Train,
    /// Inference with tensor operations, on any device.
    Tensors,
    /// Inference on the CPU with the MLPs folded and fused ([`crate::folded`]).
    Folded,
}

impl Mode {
    /// How inference runs on `device`.
    fn inference(device: &Device) -> Self {
        if device.is_cpu() {
            Mode::Folded
        } else {
            Mode::Tensors
        }
    }
}

/// A batch run up to its first level's features ([`PointNet2::encode`]).
pub struct Encoded(Tensor);

/// Queries scored at once after a batch's encoding with tensor operations: bounds the memory
/// of the last feature-propagation layer and the head whatever a tile's density (folded
/// inference runs them a block of rows at a time anyway).
const QUERY_PIECE: usize = 65_536;

/// A network ready to score planned batches on a device ([`PointNet2::scorer`]): on the CPU
/// folded once ([`crate::folded`]) for all the batches of a run, elsewhere with tensor
/// operations.
pub struct Scorer<'a> {
    net: &'a PointNet2,
    device: Device,
    folded: Option<crate::folded::FoldedNet>,
}

impl Scorer<'_> {
    /// Scores the points with inputs `queries` (as a submap's input points get them) of a
    /// batch planned as `plan` with input features `features`, from their 3 nearest
    /// first-level centroids `dense` (see [`PointNet2::scores_at`]).
    pub fn dense(
        &self,
        plan: &BatchPlan,
        features: &[[f32; INPUT_CHANNELS]],
        queries: &[[f32; INPUT_CHANNELS]],
        dense: &DensePlan,
    ) -> Result<Vec<f32>> {
        let (idx, w) = (&dense.interp_idx, &dense.interp_w);
        if let Some(f) = &self.folded {
            let x1 = f.encode(plan, features.as_flattened())?;
            return f.scores(&x1, queries.as_flattened(), idx, w);
        }
        let encoded = self
            .net
            .encode(&BatchTensors::new(plan, features, &self.device)?)?;
        let mut scores = Vec::with_capacity(queries.len());
        for start in (0..queries.len()).step_by(QUERY_PIECE) {
            let end = (start + QUERY_PIECE).min(queries.len());
            let q = DenseQueries::new(
                &queries[start..end],
                &idx[start * 3..end * 3],
                &w[start * 3..end * 3],
                &self.device,
            )?;
            scores.extend(self.net.scores_at(&encoded, &q)?);
        }
        Ok(scores)
    }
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
    /// On the CPU, the plan and the features as plain values too, for folded inference.
    plain: Option<(BatchPlan, Vec<f32>)>,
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
        let flat = features.as_flattened().to_vec();
        let plain = device.is_cpu().then(|| (plan.clone(), flat.clone()));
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
            plain,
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

/// Points at which to score an encoded batch besides (or instead of) its submaps' own input
/// points: their inputs and their 3 nearest centroids of the first set-abstraction level, as
/// tensors on the network's device (see [`crate::geometry::DensePlan`]).
pub struct DenseQueries {
    features: Tensor,
    interp_idx: Tensor,
    interp_w: Tensor,
}

impl DenseQueries {
    /// Moves queries to `device`: their inputs (`[n][6]`, as a submap's input points get
    /// them), their 3 nearest first-level rows (`[n * 3]`) and weights (`[n * 3]`), as a
    /// [`crate::geometry::DensePlan`] gives them.
    pub fn new(
        features: &[[f32; INPUT_CHANNELS]],
        interp_idx: &[u32],
        interp_w: &[f32],
        device: &Device,
    ) -> Result<Self> {
        let n = features.len();
        let flat: Vec<f32> = features.iter().flatten().copied().collect();
        Ok(DenseQueries {
            features: Tensor::from_vec(flat, (n, INPUT_CHANNELS), device)?,
            interp_idx: Tensor::from_slice(interp_idx, n * 3, device)?,
            interp_w: Tensor::from_slice(interp_w, (n, 3, 1), device)?,
        })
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
        cfg.validate()
            .map_err(|message| crate::ModelError::Config {
                path: "(the model's configuration)".into(),
                message,
            })?;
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

    /// The network ready to score batches on `device`, with its current parameters (folded
    /// on the CPU: build a new one after the parameters change).
    pub fn scorer(&self, device: &Device) -> Result<Scorer<'_>> {
        Ok(Scorer {
            net: self,
            device: device.clone(),
            folded: if device.is_cpu() {
                Some(self.folded()?)
            } else {
                None
            },
        })
    }

    /// The raw outputs: `[batch * points, 1]` logits (regression; apply a sigmoid) or
    /// `[batch * points, 2]` log-probabilities (classifier).
    pub fn forward(&self, t: &BatchTensors, train: bool) -> Result<Tensor> {
        let mode = if train {
            Mode::Train
        } else {
            Mode::inference(t.features.device())
        };
        let x1 = self.encode_to_first_level(t, mode)?;
        self.decode_from_first_level(&x1, &t.features, &t.interp_idx[0], &t.interp_w[0], train)
    }

    /// Runs a batch in inference mode up to the last feature-propagation layer: the features
    /// of the first set-abstraction level's centroids, from which [`PointNet2::scores_at`]
    /// scores any points of the submaps.
    pub fn encode(&self, t: &BatchTensors) -> Result<Encoded> {
        let mode = Mode::inference(t.features.device());
        Ok(Encoded(self.encode_to_first_level(t, mode)?))
    }

    /// Scores the points of `q` from an encoded batch: the last feature-propagation layer
    /// interpolates the first level's features to them (3-NN, inverse distance) with their own
    /// inputs as its skip link, then the head. Every step after the encoding works point by
    /// point, so a query that is one of a submap's input points gets the score
    /// [`PointNet2::scores`] gives it, and the queries can be scored in pieces.
    pub fn scores_at(&self, e: &Encoded, q: &DenseQueries) -> Result<Vec<f32>> {
        self.scores_from(
            &e.0,
            (&q.features, &q.interp_idx, &q.interp_w),
            Mode::inference(e.0.device()),
        )
    }

    /// Scores the points with inputs, 3 nearest first-level rows and weights `q` from the
    /// first-level features `x1`, in inference `mode`.
    fn scores_from(
        &self,
        x1: &Tensor,
        q: (&Tensor, &Tensor, &Tensor),
        mode: Mode,
    ) -> Result<Vec<f32>> {
        let (features, idx, w) = q;
        if mode == Mode::Folded {
            return self.dense_head()?.run(
                &x1.flatten_all()?.to_vec1::<f32>()?,
                &features.flatten_all()?.to_vec1::<f32>()?,
                &idx.to_vec1::<u32>()?,
                &w.flatten_all()?.to_vec1::<f32>()?,
            );
        }
        self.to_scores(&self.decode_from_first_level(x1, features, idx, w, false)?)
    }

    /// The last feature-propagation layer and the head folded for inference on the CPU.
    fn dense_head(&self) -> Result<crate::folded::Propagation> {
        use crate::folded::Output;
        let Some(last) = self.fp.last() else {
            return Err(crate::ModelError::Data(
                "a network without feature-propagation layers scores nothing".into(),
            ));
        };
        let output = match self.kind {
            ModelKind::Regression => Output::Sigmoid,
            ModelKind::Classifier => Output::SecondOfTwo,
        };
        last.folded(&self.head, Some(&self.out), output)
    }

    /// Set abstraction, then every feature-propagation layer but the last (the one that
    /// reaches the input points).
    fn encode_to_first_level(&self, t: &BatchTensors, mode: Mode) -> Result<Tensor> {
        if mode == Mode::Folded {
            let Some((plan, features)) = &t.plain else {
                return Err(crate::ModelError::Data(
                    "folded inference of a batch that is not on the CPU".into(),
                ));
            };
            let x = self.folded()?.encode(plan, features)?;
            let rows = plan.levels.first().map_or(0, |l| l.xyz.len());
            let width = x.len().checked_div(rows).unwrap_or(0);
            return Ok(Tensor::from_vec(x, (rows, width), t.features.device())?);
        }
        let train = mode == Mode::Train;
        let mut feats = vec![t.features.clone()];
        for (i, l) in self.sa.iter().enumerate() {
            let prev = &feats[i];
            let scale = 1.0 / l.radius as f64;
            let x_prev = (&t.xyz[i] * scale)?;
            let x_cent = (&t.xyz[i + 1] * scale)?;
            // The first layer is linear before its batch norm, so it can run once per point
            // and be gathered afterwards: W [dx/r, f] = W [x/r, f] - W_x c/r.
            let w = l.first.dense.weight();
            let input = Tensor::cat(&[&x_prev, prev], 1)?;
            let wx = w.narrow(1, 0, 3)?;
            let hc = x_cent.matmul(&wx.t()?)?;
            let groups = hc.dim(0)?;
            let k = t.group[i].dim(0)? / groups.max(1);
            let h = input.matmul(&w.t()?)?;
            let g = crate::ops::group_centre(&h, &t.group[i], &hc)?;
            let mut x = off_graph(l.first.activate(&g, train)?, train);
            for layer in &l.rest {
                x = off_graph(layer.forward(&x, train)?, train);
            }
            let c = x.dim(1)?;
            let pooled = group_max(&x.reshape((groups, k, c))?)?;
            feats.push(off_graph(pooled, train));
        }
        let levels = self.sa.len();
        let mut x = feats[levels].clone();
        for (i, f) in self.fp.iter().take(levels.saturating_sub(1)).enumerate() {
            let coarse_level = levels - 1 - i; // index into interp tensors
            x = f.forward(
                &x,
                &feats[coarse_level],
                &t.interp_idx[coarse_level],
                &t.interp_w[coarse_level],
                train,
            )?;
        }
        Ok(x)
    }

    /// The whole network folded for inference on the CPU ([`crate::folded`]).
    fn folded(&self) -> Result<crate::folded::FoldedNet> {
        use crate::folded::Output;
        let sa = self
            .sa
            .iter()
            .map(SetAbstraction::folded)
            .collect::<Result<Vec<_>>>()?;
        let inner = self.fp.len().saturating_sub(1);
        let fp = self.fp[..inner]
            .iter()
            .map(|f| f.folded(&[], None, Output::Features))
            .collect::<Result<Vec<_>>>()?;
        Ok(crate::folded::FoldedNet::new(sa, fp, self.dense_head()?))
    }

    /// The last feature-propagation layer onto points with inputs `skip0`, their 3 nearest
    /// first-level rows `idx0` (`[n * 3]`) and weights `w0` (`[n, 3, 1]`), then the head.
    fn decode_from_first_level(
        &self,
        x1: &Tensor,
        skip0: &Tensor,
        idx0: &Tensor,
        w0: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let Some(last) = self.fp.last() else {
            return Err(crate::ModelError::Data(
                "a network without feature-propagation layers scores nothing".into(),
            ));
        };
        let mut x = last.forward(x1, skip0, idx0, w0, train)?;
        for layer in &self.head {
            x = off_graph(layer.forward(&x, train)?, train);
        }
        let y = off_graph(self.out.forward(&x)?, train);
        Ok(match self.kind {
            ModelKind::Regression => y,
            ModelKind::Classifier => candle_nn::ops::log_softmax(&y, 1)?,
        })
    }

    /// Per-point stability in [0, 1]: the sigmoid of the regression, or the classifier's
    /// probability of "dynamic".
    pub fn scores(&self, t: &BatchTensors) -> Result<Vec<f32>> {
        self.scores_in(t, Mode::inference(t.features.device()))
    }

    /// [`PointNet2::scores`] in inference `mode`.
    fn scores_in(&self, t: &BatchTensors, mode: Mode) -> Result<Vec<f32>> {
        let x1 = self.encode_to_first_level(t, mode)?;
        self.scores_from(&x1, (&t.features, &t.interp_idx[0], &t.interp_w[0]), mode)
    }

    fn to_scores(&self, y: &Tensor) -> Result<Vec<f32>> {
        let s = match self.kind {
            ModelKind::Regression => candle_nn::ops::sigmoid(y)?.squeeze(1)?,
            ModelKind::Classifier => y.narrow(1, 1, 1)?.exp()?.squeeze(1)?,
        };
        Ok(s.to_dtype(DType::F32)?.to_vec1()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Augment, Batch, make_submap, sample_members, tiles};
    use crate::params::Rng;

    /// A batch of the first `n` tiles of a 20 x 20 m synthetic lot of seed `map_seed`, each
    /// sampled as in training with a generator of seed `rng_seed`, on the CPU.
    fn tiny_batch(
        cfg: &ModelConfig,
        map_seed: u64,
        rng_seed: u64,
        n: usize,
    ) -> Result<BatchTensors> {
        let map = crate::synthetic::lot(map_seed, 20.0, 20.0);
        let mut rng = Rng::new(rng_seed);
        let subs: Vec<_> = tiles(&map, &cfg.submap)
            .iter()
            .take(n)
            .map(|t| {
                let pts = sample_members(&t.members, cfg.submap.points, &mut rng);
                make_submap(&map, t, pts, Augment::NONE, &mut rng)
            })
            .collect();
        let batch = Batch::new(cfg, vec![0; subs.len()], subs);
        BatchTensors::new(&batch.plan, &batch.features, &Device::Cpu)
    }

    /// Folded inference on the CPU (fused MLPs, batch norms folded into the weights) scores as
    /// the tensor operations do, for both heads, with running statistics moved away from their
    /// start; and a point's score does not depend on which points are scored with it.
    #[test]
    fn folded_inference_scores_as_the_tensor_operations() -> Result<()> {
        let (cfg, dev) = (ModelConfig::tiny(), Device::Cpu);
        let bt = tiny_batch(&cfg, 4, 9, 3)?;
        for kind in [ModelKind::Regression, ModelKind::Classifier] {
            let mut ps = ParamStore::new(&dev, 7);
            let net = PointNet2::new(&mut ps, &cfg, kind)?;
            for _ in 0..3 {
                net.forward(&bt, true)?; // moves every running mean and variance
            }
            let folded = net.scores_in(&bt, Mode::Folded)?;
            let tensors = net.scores_in(&bt, Mode::Tensors)?;
            assert_eq!(folded.len(), tensors.len());
            let worst = folded
                .iter()
                .zip(&tensors)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-5, "{kind}: folded scores differ by {worst}");
            let (lo, hi) = folded
                .iter()
                .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
            assert!(
                hi - lo > 1e-3,
                "{kind}: scores {lo}..{hi} tell nothing apart"
            );
            // Rows 37..337 alone (across blocks of 256): the same scores to the bit.
            let head = net.dense_head()?;
            let x1: Vec<f32> = net
                .encode_to_first_level(&bt, Mode::Folded)?
                .flatten_all()?
                .to_vec1()?;
            let feats: Vec<f32> = bt.features.flatten_all()?.to_vec1()?;
            let idx: Vec<u32> = bt.interp_idx[0].to_vec1()?;
            let w: Vec<f32> = bt.interp_w[0].flatten_all()?.to_vec1()?;
            let (a, b) = (37, 337);
            let part = head.run(
                &x1,
                &feats[a * INPUT_CHANNELS..b * INPUT_CHANNELS],
                &idx[a * 3..b * 3],
                &w[a * 3..b * 3],
            )?;
            assert_eq!(
                part,
                folded[a..b],
                "{kind}: scores depend on their neighbours"
            );
        }
        Ok(())
    }

    /// Inference leaves no graph behind (so each intermediate tensor is freed once used);
    /// training still records its graph, and the gradients reach the parameters.
    #[test]
    fn inference_keeps_no_graph_and_training_does() -> Result<()> {
        let (cfg, dev) = (ModelConfig::tiny(), Device::Cpu);
        let bt = tiny_batch(&cfg, 3, 5, 2)?;
        let mut ps = ParamStore::new(&dev, 1);
        let net = PointNet2::new(&mut ps, &cfg, ModelKind::Regression)?;
        let encoded = net.encode(&bt)?;
        assert!(
            !encoded.0.track_op(),
            "the encoding holds the batch's graph"
        );
        let inferred = net.forward(&bt, false)?;
        assert!(!inferred.track_op(), "inference holds the batch's graph");
        let trained = net.forward(&bt, true)?;
        assert!(trained.track_op(), "training must record its graph");
        let grads = trained.sum_all()?.backward()?;
        let first = &ps.trainable()[0].1;
        assert!(
            grads.get(first.as_tensor()).is_some(),
            "no gradient reaches the parameters"
        );
        Ok(())
    }
}
