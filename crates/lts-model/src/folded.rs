//! Inference on the CPU with every shared MLP folded and run a block of rows at a time.
//!
//! In inference mode a batch norm uses its running statistics, so it is a per-channel scale and
//! shift and folds into the dense layer before it: `relu(x W^T * s + t) = relu(x (W^T s) + t)`.
//! Every layer of a shared MLP works row by row, so a block of rows runs through all of them (a
//! matrix product on one core, then the shift and the ReLU while the block is still in cache)
//! before the next block starts, and a set-abstraction layer's max pool, or the head's sigmoid,
//! ends the same pass. Against a tensor operation per step this saves a pass over memory and an
//! allocation per batch norm and per ReLU, and a thread barrier per matrix product: the blocks
//! are the parallel work.
//!
//! A set-abstraction group runs each of its members once: the ball query pads a ball of fewer
//! than `k` points with repeats of its first, which give the same row, and the max pool cannot
//! tell one row from two of it (so the pooled features are the same to the bit). A block holds
//! as many whole groups as fit.
//!
//! Every matrix product has the same number of rows ([`BLOCK_ROWS`], or a group's `k` where
//! that is more; a block's unused rows padding), so a row's result does not depend on which
//! rows share its block: a point gets the same score in whichever batch, piece or block it is
//! scored.

use candle_core::{DType, Tensor};
use rayon::prelude::*;

use crate::error::{ModelError, Result};
use crate::geometry::BatchPlan;
use crate::layers::{Dense, DenseBnRelu};
use crate::matmul::{Layer, affine};

/// Rows of a block: enough for the matrix products to run near their peak, few enough that a
/// block's activations stay in a core's cache.
const BLOCK_ROWS: usize = 256;

/// A dense layer with what follows it folded in: `x w + b`, rectified where `relu`.
pub(crate) struct Folded {
    input: usize,
    output: usize,
    /// `[input][output]`, row-major.
    w: Vec<f32>,
    b: Vec<f32>,
    relu: bool,
}

impl Folded {
    /// `x (W^T scale) + shift`, rectified where `relu`, for a layer's weight `W` `[out, in]` and a
    /// per-output `scale` and `shift`: a dense layer followed by a batch norm in inference mode.
    pub(crate) fn scaled(
        weight: &Tensor,
        scale: &[f32],
        shift: Vec<f32>,
        relu: bool,
    ) -> Result<Self> {
        let (output, input) = weight.dims2()?;
        if scale.len() != output || shift.len() != output {
            return Err(ModelError::Data(format!(
                "a layer of {output} outputs folded with {} scales and {} shifts",
                scale.len(),
                shift.len()
            )));
        }
        let rows: Vec<Vec<f32>> = weight.to_dtype(DType::F32)?.to_vec2()?;
        let mut w = vec![0f32; input * output];
        for (o, row) in rows.iter().enumerate() {
            for (i, &v) in row.iter().enumerate() {
                w[i * output + o] = v * scale[o];
            }
        }
        Ok(Folded {
            input,
            output,
            w,
            b: shift,
            relu,
        })
    }

    /// A dense + batch norm + ReLU block in inference mode.
    pub(crate) fn block(l: &DenseBnRelu) -> Result<Self> {
        let (scale, shift) = l.bn().inference_affine()?;
        Self::scaled(
            l.dense.weight(),
            &scale.to_dtype(DType::F32)?.to_vec1()?,
            shift.to_dtype(DType::F32)?.to_vec1()?,
            true,
        )
    }

    /// A dense layer alone: `x W^T + bias`.
    pub(crate) fn dense(d: &Dense) -> Result<Self> {
        let output = d.weight().dim(0)?;
        let b = match d.bias() {
            Some(b) => b.to_dtype(DType::F32)?.to_vec1()?,
            None => vec![0.0; output],
        };
        Self::scaled(d.weight(), &vec![1.0; output], b, false)
    }

    /// Every row of `x` through the layer, in parallel over blocks of [`BLOCK_ROWS`] rows (the
    /// last padded, as everywhere).
    pub(crate) fn rows(&self, x: &[f32]) -> Result<Vec<f32>> {
        if self.input == 0 || !x.len().is_multiple_of(self.input) {
            return Err(ModelError::Data(format!(
                "{} values for a layer of {} inputs",
                x.len(),
                self.input
            )));
        }
        let (fin, fout) = (self.input, self.output);
        let mut out = vec![0f32; x.len() / fin * fout];
        if fout == 0 {
            return Ok(out);
        }
        out.par_chunks_mut(BLOCK_ROWS * fout)
            .zip(x.par_chunks(BLOCK_ROWS * fin))
            .for_each_init(Scratch::default, |s, (o, x)| {
                s.a.resize(BLOCK_ROWS * fin, 0.0);
                s.a[..x.len()].copy_from_slice(x);
                self.apply(&s.a, BLOCK_ROWS, &mut s.b);
                o.copy_from_slice(&s.b[..o.len()]);
            });
        Ok(out)
    }

    /// `out = x w + b`, rectified where `relu`, for the `rows` rows of `x`.
    fn apply(&self, x: &[f32], rows: usize, out: &mut Vec<f32>) {
        out.resize(rows * self.output, 0.0);
        let layer = Layer {
            w: &self.w,
            b: &self.b,
            k: self.input,
            n: self.output,
            relu: self.relu,
        };
        affine(out, x, layer, rows);
    }
}

/// Folded layers applied one after the other.
pub(crate) struct Chain {
    input: usize,
    layers: Vec<Folded>,
}

impl Chain {
    /// The layers `layers` after one another on rows of `input` channels.
    pub(crate) fn new(input: usize, layers: Vec<Folded>) -> Result<Self> {
        let mut c = input;
        for l in &layers {
            if l.input != c {
                return Err(ModelError::Data(format!(
                    "a folded layer of {} inputs after one of {c} outputs",
                    l.input
                )));
            }
            c = l.output;
        }
        Ok(Chain { input, layers })
    }

    /// Channels out of the last layer.
    pub(crate) fn output(&self) -> usize {
        self.layers.last().map_or(self.input, |l| l.output)
    }

    /// Runs the first `rows` rows of `x` through every layer, `spare` as scratch, and returns
    /// the buffer that holds the result.
    fn run<'a>(&self, x: &'a mut Vec<f32>, spare: &'a mut Vec<f32>, rows: usize) -> &'a [f32] {
        let (mut cur, mut next) = (x, spare);
        for l in &self.layers {
            l.apply(&cur[..rows * l.input], rows, next);
            std::mem::swap(&mut cur, &mut next);
        }
        &cur[..rows * self.output()]
    }
}

/// A block's two activation buffers, kept per worker thread.
#[derive(Default)]
struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// The groups of a set-abstraction layer: the first layer's per-point pre-activations `h`
/// `[n, c]`, each group's centre term `centre` `[groups, c]` and its `k` member rows `idx`
/// `[groups * k]`.
pub(crate) struct Groups<'a> {
    /// Per-point pre-activations, `[n, c]`.
    pub h: &'a [f32],
    /// Per-group centre terms, `[groups, c]`.
    pub centre: &'a [f32],
    /// Member rows of `h`, `[groups * k]`.
    pub idx: &'a [u32],
    /// Members per group.
    pub k: usize,
}

/// A set-abstraction layer's shared MLP and max pool in inference mode: for every group `g`,
/// the max over its members `p` of `rest(relu((h[p] - centre[g]) * scale + shift))` (the first
/// layer's batch norm as `scale` and `shift`, the rest of the MLP folded in `rest`), as
/// `[groups, rest.output()]`; in parallel over blocks of whole groups.
pub(crate) fn pooled_groups(
    g: &Groups,
    scale: &[f32],
    shift: &[f32],
    rest: &Chain,
) -> Result<Vec<f32>> {
    let c = scale.len();
    let bad = |what: String| Err(ModelError::Data(format!("set abstraction: {what}")));
    if c == 0 || shift.len() != c || rest.input != c {
        return bad(format!(
            "{c} scales, {} shifts, a folded MLP of {} inputs",
            shift.len(),
            rest.input
        ));
    }
    if !g.h.len().is_multiple_of(c) || !g.centre.len().is_multiple_of(c) {
        return bad(format!(
            "{} and {} values in rows of {c}",
            g.h.len(),
            g.centre.len()
        ));
    }
    let (n, groups, k) = (g.h.len() / c, g.centre.len() / c, g.k);
    if g.idx.len() != groups * k {
        return bad(format!(
            "{} members for {groups} groups of {k}",
            g.idx.len()
        ));
    }
    if let Some(&p) = g.idx.iter().find(|&&p| p as usize >= n) {
        return bad(format!("member {p} of {n} points"));
    }
    let out_c = rest.output();
    let mut out = vec![0f32; groups * out_c];
    if out.is_empty() || k == 0 {
        return Ok(out);
    }
    let (members, starts) = distinct_members(g.idx, k);
    // Whole groups to a block, as many as fit, every block's product of `rows` rows.
    let rows = BLOCK_ROWS.max(k);
    let mut blocks = Vec::new();
    let mut rest_out = out.as_mut_slice();
    let mut first = 0;
    while first < groups {
        let mut last = first + 1;
        while last < groups && starts[last + 1] - starts[first] <= rows {
            last += 1;
        }
        let (o, tail) = std::mem::take(&mut rest_out).split_at_mut((last - first) * out_c);
        blocks.push((first, o));
        rest_out = tail;
        first = last;
    }
    blocks
        .into_par_iter()
        .for_each_init(Scratch::default, |s, (first, o)| {
            // Rows past this block's groups (its padding) keep whatever an earlier block left:
            // each row's result depends on that row alone, and these are not read.
            s.a.resize(rows * c, 0.0);
            let last = first + o.len() / out_c;
            let base = starts[first];
            let mut block_rows = s.a.chunks_exact_mut(c);
            for grp in first..last {
                let centre = &g.centre[grp * c..(grp + 1) * c];
                let mine = &members[starts[grp]..starts[grp + 1]];
                for (&p, row) in mine.iter().zip(&mut block_rows) {
                    let src = &g.h[p as usize * c..(p as usize + 1) * c];
                    for ch in 0..c {
                        row[ch] = ((src[ch] - centre[ch]) * scale[ch] + shift[ch]).max(0.0);
                    }
                }
            }
            let y = rest.run(&mut s.a, &mut s.b, rows);
            for (grp, orow) in (first..last).zip(o.chunks_exact_mut(out_c)) {
                let (r0, r1) = (starts[grp] - base, starts[grp + 1] - base);
                orow.copy_from_slice(&y[r0 * out_c..(r0 + 1) * out_c]);
                for m in y[(r0 + 1) * out_c..r1 * out_c].chunks_exact(out_c) {
                    for (o, &v) in orow.iter_mut().zip(m) {
                        *o = if v > *o { v } else { *o };
                    }
                }
            }
        });
    Ok(out)
}

/// Each group of `k` members `idx` with its repeats left out, in order: the members of all
/// groups one after the other, and where each group's start (`groups + 1` offsets). A repeated
/// member gives the same row, which a max pool cannot tell from one, and a ball of fewer than
/// `k` points is padded with repeats (on the benchmark's lot, `small`'s first two levels fill
/// 63-64 % of their rows with distinct members, `paper`'s 17-20 %).
fn distinct_members(idx: &[u32], k: usize) -> (Vec<u32>, Vec<usize>) {
    let mut members = Vec::with_capacity(idx.len());
    let mut starts = Vec::with_capacity(idx.len() / k + 1);
    starts.push(0);
    for group in idx.chunks_exact(k) {
        let s = members.len();
        for &p in group {
            if !members[s..].contains(&p) {
                members.push(p);
            }
        }
        starts.push(members.len());
    }
    (members, starts)
}

/// What a folded feature propagation's last outputs become.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Output {
    /// The features themselves (a feature propagation inside the network).
    Features,
    /// One logit: its sigmoid (the regression head).
    Sigmoid,
    /// Two logits: the softmax probability of the second (the classifier's head).
    SecondOfTwo,
}

/// A feature-propagation layer in inference mode, and after it the head where it is the last:
/// the coarse features interpolated to any points (3 nearest, inverse distance), the skip link,
/// the MLP, then what [`Output`] says.
pub(crate) struct Propagation {
    /// The first layer's part for the coarse features, scaled by its batch norm (applied once
    /// per coarse point, before the interpolation).
    coarse: Folded,
    /// The first layer's part for the skip link, scaled, with the batch norm's shift as bias.
    skip: Folded,
    /// The layer's other blocks, then the head and the output layer where there are.
    chain: Chain,
    output: Output,
}

impl Propagation {
    /// The propagation whose first layer is `coarse` (for the coarse features) plus `skip`
    /// (for the skip link), neither rectified, then the rest `chain`.
    pub(crate) fn new(coarse: Folded, skip: Folded, chain: Chain, output: Output) -> Result<Self> {
        let want = match output {
            Output::Features => chain.output().max(1),
            Output::Sigmoid => 1,
            Output::SecondOfTwo => 2,
        };
        if skip.relu
            || coarse.relu
            || skip.output == 0
            || coarse.output != skip.output
            || chain.input != skip.output
            || chain.output() != want
        {
            return Err(ModelError::Data(format!(
                "a feature propagation of a coarse part of {} outputs, a skip part of {} \
                 outputs, then {} -> {} channels for {want} outputs",
                coarse.output,
                skip.output,
                chain.input,
                chain.output()
            )));
        }
        Ok(Propagation {
            coarse,
            skip,
            chain,
            output,
        })
    }

    /// Values out per point: the features' channels, or one score.
    pub(crate) fn width(&self) -> usize {
        match self.output {
            Output::Features => self.chain.output(),
            Output::Sigmoid | Output::SecondOfTwo => 1,
        }
    }

    /// The points with inputs `features` (`[n, skip inputs]`), 3 nearest rows `idx` of the
    /// coarse features `coarse` (`[m, coarse inputs]`) and their weights `w` (`[n * 3]` each),
    /// as `[n, width]`; in parallel over blocks of points.
    pub(crate) fn run(
        &self,
        coarse: &[f32],
        features: &[f32],
        idx: &[u32],
        w: &[f32],
    ) -> Result<Vec<f32>> {
        let (fin, c) = (self.skip.input, self.skip.output);
        let projected = self.coarse.rows(coarse)?;
        let m = projected.len() / c;
        let n = features.len().checked_div(fin).unwrap_or(0);
        if fin == 0 || features.len() != n * fin || idx.len() != n * 3 || w.len() != n * 3 {
            return Err(ModelError::Data(format!(
                "feature propagation: {} input values in rows of {fin}, {} neighbours and {} \
                 weights",
                features.len(),
                idx.len(),
                w.len()
            )));
        }
        if let Some(&p) = idx.iter().find(|&&p| p as usize >= m) {
            return Err(ModelError::Data(format!(
                "feature propagation: neighbour {p} of {m} coarse rows"
            )));
        }
        let width = self.width();
        let mut values = vec![0f32; n * width];
        values
            .par_chunks_mut(BLOCK_ROWS * width)
            .enumerate()
            .for_each_init(Scratch::default, |s, (bi, out)| {
                let first = bi * BLOCK_ROWS;
                let rows = out.len() / width;
                s.a.resize(BLOCK_ROWS * fin, 0.0);
                s.a[..rows * fin].copy_from_slice(&features[first * fin..(first + rows) * fin]);
                self.skip.apply(&s.a, BLOCK_ROWS, &mut s.b);
                for (r, row) in s.b.chunks_exact_mut(c).take(rows).enumerate() {
                    for j in 0..3 {
                        let q = (first + r) * 3 + j;
                        let p = idx[q] as usize;
                        let wj = w[q];
                        for (v, &x) in row.iter_mut().zip(&projected[p * c..(p + 1) * c]) {
                            *v += wj * x;
                        }
                    }
                    for v in row.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
                let y = self.chain.run(&mut s.b, &mut s.a, BLOCK_ROWS);
                match self.output {
                    Output::Features => out.copy_from_slice(&y[..rows * width]),
                    Output::Sigmoid => {
                        for (o, &y) in out.iter_mut().zip(y) {
                            *o = 1.0 / (1.0 + (-y).exp());
                        }
                    }
                    Output::SecondOfTwo => {
                        for (o, y) in out.iter_mut().zip(y.chunks_exact(2)) {
                            let top = y[0].max(y[1]);
                            let sum = (y[0] - top).exp() + (y[1] - top).exp();
                            *o = ((y[1] - top) - sum.ln()).exp();
                        }
                    }
                }
            });
        Ok(values)
    }
}

/// A set-abstraction layer in inference mode: its first layer's product for the points'
/// inputs (`[x / r, f]`) and for the centroids' (`c / r`), the first batch norm as a scale and
/// shift, the rest of its MLP; the max pool after (see [`pooled_groups`]).
pub(crate) struct Abstraction {
    /// One over the ball's radius: the coordinates' scale.
    inv_radius: f32,
    /// The first layer's product, `[3 + channels in]` to its outputs.
    first: Folded,
    /// The same product's part for the coordinates alone, for the centroids.
    centre: Folded,
    scale: Vec<f32>,
    shift: Vec<f32>,
    rest: Chain,
}

impl Abstraction {
    /// The layer of ball radius `radius` whose first layer's product is `first`, its part for
    /// the coordinates `centre` (both unscaled, without bias), batch norm `scale` and `shift`,
    /// and further layers `rest`.
    pub(crate) fn new(
        radius: f32,
        first: Folded,
        centre: Folded,
        (scale, shift): (Vec<f32>, Vec<f32>),
        rest: Chain,
    ) -> Result<Self> {
        let c = first.output;
        if first.relu
            || centre.relu
            || centre.input != 3
            || first.input < 3
            || centre.output != c
            || scale.len() != c
            || shift.len() != c
            || rest.input != c
        {
            return Err(ModelError::Data(format!(
                "a set abstraction of {} -> {c} and {} -> {} first products, {} scales and {} \
                 shifts, then {} inputs",
                first.input,
                centre.input,
                centre.output,
                scale.len(),
                shift.len(),
                rest.input
            )));
        }
        Ok(Abstraction {
            inv_radius: (1.0 / radius as f64) as f32,
            first,
            centre,
            scale,
            shift,
            rest,
        })
    }

    /// The pooled features of the centroids `centroids` over their members `idx` (`k` each)
    /// among the points `points` with features `features` (`[points, channels in]`).
    fn run(
        &self,
        points: &[[f32; 3]],
        features: &[f32],
        centroids: &[[f32; 3]],
        idx: &[u32],
        k: usize,
    ) -> Result<Vec<f32>> {
        let cin = self.first.input - 3;
        if features.len() != points.len() * cin {
            return Err(ModelError::Data(format!(
                "set abstraction: {} feature values for {} points of {cin} channels",
                features.len(),
                points.len()
            )));
        }
        let s = self.inv_radius;
        let mut input = Vec::with_capacity(points.len() * self.first.input);
        for (i, p) in points.iter().enumerate() {
            input.extend(p.iter().map(|v| v * s));
            input.extend_from_slice(&features[i * cin..(i + 1) * cin]);
        }
        let h = self.first.rows(&input)?;
        let scaled: Vec<f32> = centroids.iter().flatten().map(|v| v * s).collect();
        let centre = self.centre.rows(&scaled)?;
        let groups = Groups {
            h: &h,
            centre: &centre,
            idx,
            k,
        };
        pooled_groups(&groups, &self.scale, &self.shift, &self.rest)
    }
}

/// A whole network folded for inference on the CPU, built once for a scoring run: its set
/// abstractions, the feature propagations down to the first level, and the last one with the
/// head.
pub(crate) struct FoldedNet {
    sa: Vec<Abstraction>,
    fp: Vec<Propagation>,
    head: Propagation,
}

impl FoldedNet {
    /// The network of set abstractions `sa`, the feature propagations `fp` that end at the
    /// first level, and `head` (the last propagation with the head).
    pub(crate) fn new(sa: Vec<Abstraction>, fp: Vec<Propagation>, head: Propagation) -> Self {
        FoldedNet { sa, fp, head }
    }

    /// The features of the first level's centroids of a batch planned as `plan`, with input
    /// features `features` (`[batch * points, channels]`), as `[batch * first centroids,
    /// channels]`.
    pub(crate) fn encode(&self, plan: &BatchPlan, features: &[f32]) -> Result<Vec<f32>> {
        let levels = self.sa.len();
        if plan.levels.len() != levels || self.fp.len() + 1 != levels.max(1) {
            return Err(ModelError::Data(format!(
                "a batch planned for {} levels, a network of {levels} set abstractions and {} \
                 feature propagations",
                plan.levels.len(),
                self.fp.len() + 1
            )));
        }
        let mut feats: Vec<Vec<f32>> = Vec::with_capacity(levels);
        for (i, (sa, l)) in self.sa.iter().zip(&plan.levels).enumerate() {
            let (points, fine) = match i {
                0 => (plan.xyz.as_slice(), features),
                _ => (plan.levels[i - 1].xyz.as_slice(), feats[i - 1].as_slice()),
            };
            feats.push(sa.run(points, fine, &l.xyz, &l.group, l.k)?);
        }
        // feats[i] is level i + 1's; each propagation brings the coarsest features one
        // level down, with that level's own as the skip link.
        let Some(mut x) = feats.pop() else {
            return Ok(Vec::new());
        };
        for (fp, fine) in self.fp.iter().zip((0..levels - 1).rev()) {
            let l = &plan.levels[fine + 1];
            x = fp.run(&x, &feats[fine], &l.interp_idx, &l.interp_w)?;
        }
        Ok(x)
    }

    /// The scores of points with inputs `features` (`[n, channels]`), 3 nearest first-level
    /// rows `idx` of the encoded features `x1` and their weights `w` (`[n * 3]` each).
    pub(crate) fn scores(
        &self,
        x1: &[f32],
        features: &[f32],
        idx: &[u32],
        w: &[f32],
    ) -> Result<Vec<f32>> {
        self.head.run(x1, features, idx, w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn tensor(v: &[f32], shape: (usize, usize)) -> Tensor {
        Tensor::from_slice(v, shape, &Device::Cpu).expect("tensor")
    }

    /// Values in [-1, 1) from a fixed stream.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut r = lts_core::rng::SplitMix64::new(seed);
        (0..n).map(|_| r.range_f32(-1.0, 1.0)).collect()
    }

    /// A folded layer is the product, the scale, the shift and the ReLU written out, for every
    /// row count around a block's.
    #[test]
    fn a_folded_layer_equals_the_product_scaled_shifted_and_rectified() -> Result<()> {
        let (k, n) = (7, 5);
        let w = values(n * k, 1);
        let scale = values(n, 2);
        let shift = values(n, 3);
        let l = Folded::scaled(&tensor(&w, (n, k)), &scale, shift.clone(), true)?;
        for rows in [1, 3, BLOCK_ROWS - 1, BLOCK_ROWS, BLOCK_ROWS + 5] {
            let x = values(rows * k, 4 + rows as u64);
            let mut out = Vec::new();
            l.apply(&x, rows, &mut out);
            for r in 0..rows {
                for o in 0..n {
                    let dot: f32 = (0..k).map(|i| x[r * k + i] * w[o * k + i]).sum();
                    let want = (dot * scale[o] + shift[o]).max(0.0);
                    let got = out[r * n + o];
                    assert!(
                        (got - want).abs() < 1e-5,
                        "row {r} of {rows}, output {o}: {got} vs {want}"
                    );
                }
            }
        }
        Ok(())
    }

    /// A set-abstraction layer's pooled groups are the max over every member, repeats
    /// included, of the MLP written out, for groups of 1 to `k` distinct members packed into
    /// blocks unevenly, and for groups larger than a block.
    #[test]
    fn pooled_groups_are_the_max_over_every_member_of_the_mlp_written_out() -> Result<()> {
        let (n, c, hidden, out_c) = (40, 5, 6, 3);
        let h = values(n * c, 11);
        let (scale, shift) = (values(c, 12), values(c, 13));
        let (w1, w2) = (values(hidden * c, 14), values(out_c * hidden, 15));
        let (s1, s2) = (values(hidden, 16), values(out_c, 17));
        let (t1, t2) = (values(hidden, 18), values(out_c, 19));
        let rest = Chain::new(
            c,
            vec![
                Folded::scaled(&tensor(&w1, (hidden, c)), &s1, t1.clone(), true)?,
                Folded::scaled(&tensor(&w2, (out_c, hidden)), &s2, t2.clone(), true)?,
            ],
        )?;
        let layer = |x: &[f32], w: &[f32], s: &[f32], t: &[f32], outs: usize| -> Vec<f32> {
            (0..outs)
                .map(|o| {
                    let dot: f32 = x
                        .iter()
                        .enumerate()
                        .map(|(i, v)| v * w[o * x.len() + i])
                        .sum();
                    (dot * s[o] + t[o]).max(0.0)
                })
                .collect()
        };
        let mut r = lts_core::rng::SplitMix64::new(20);
        for (groups, k) in [(70usize, 16usize), (9, 300)] {
            let centre = values(groups * c, 21 + k as u64);
            // Group g draws from g % k + 1 distinct points, so its members repeat.
            let idx: Vec<u32> = (0..groups * k)
                .map(|j| {
                    let distinct = (j / k) % k.min(n) + 1;
                    ((j / k * 7 + r.next_u64() as usize % distinct) % n) as u32
                })
                .collect();
            let g = Groups {
                h: &h,
                centre: &centre,
                idx: &idx,
                k,
            };
            let got = pooled_groups(&g, &scale, &shift, &rest)?;
            for grp in 0..groups {
                let mut want = vec![f32::MIN; out_c];
                for &p in &idx[grp * k..(grp + 1) * k] {
                    let x: Vec<f32> = (0..c)
                        .map(|ch| {
                            let v = h[p as usize * c + ch] - centre[grp * c + ch];
                            (v * scale[ch] + shift[ch]).max(0.0)
                        })
                        .collect();
                    let y = layer(&layer(&x, &w1, &s1, &t1, hidden), &w2, &s2, &t2, out_c);
                    for (m, v) in want.iter_mut().zip(y) {
                        *m = m.max(v);
                    }
                }
                for (o, w) in got[grp * out_c..(grp + 1) * out_c].iter().zip(&want) {
                    assert!((o - w).abs() < 1e-5, "group {grp} of {k}: {o} vs {w}");
                }
            }
        }
        Ok(())
    }
}
