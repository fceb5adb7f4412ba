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
//! Every matrix product has the same number of rows ([`BLOCK_ROWS`], a set-abstraction layer's
//! whole groups; the last block padded), so a row's result does not depend on which rows share
//! its block: a point gets the same score in whichever batch, piece or block it is scored.

use candle_core::{DType, Tensor};
use rayon::prelude::*;

use crate::error::{ModelError, Result};
use crate::layers::{Dense, DenseBnRelu};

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

    /// `out = x w + b`, rectified where `relu`, for the `rows` rows of `x`.
    fn apply(&self, x: &[f32], rows: usize, out: &mut Vec<f32>) {
        out.resize(rows * self.output, 0.0);
        matmul(out, x, &self.w, rows, self.input, self.output);
        for row in out.chunks_exact_mut(self.output) {
            for (v, &b) in row.iter_mut().zip(&self.b) {
                let y = *v + b;
                *v = if self.relu { y.max(0.0) } else { y };
            }
        }
    }
}

/// `out = x w` for row-major `x` `[rows, k]`, `w` `[k, n]` and `out` `[rows, n]`, on the calling
/// thread (the callers' blocks are the parallel work).
#[allow(unsafe_code)]
fn matmul(out: &mut [f32], x: &[f32], w: &[f32], rows: usize, k: usize, n: usize) {
    assert!(
        x.len() >= rows * k && w.len() >= k * n && out.len() >= rows * n,
        "matmul: buffers smaller than their shapes"
    );
    if rows == 0 || n == 0 {
        return;
    }
    if k == 0 {
        out[..rows * n].fill(0.0);
        return;
    }
    // SAFETY: `x`, `w` and `out` hold at least the row-major `rows x k`, `k x n` and `rows x n`
    // matrices that these sizes and strides describe (checked above), gemm reads and writes
    // only inside them, and `out` is a unique borrow, so it aliases neither input.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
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
    let per = (BLOCK_ROWS / k).max(1);
    let rows = per * k;
    out.par_chunks_mut(per * out_c)
        .enumerate()
        .for_each_init(Scratch::default, |s, (bi, o)| {
            // Rows past this block's groups (the last block's padding) keep whatever an earlier
            // block left: each row's result depends on that row alone, and these are not read.
            s.a.resize(rows * c, 0.0);
            let first = bi * per;
            for (j, row) in
                s.a.chunks_exact_mut(c)
                    .take(o.len() / out_c * k)
                    .enumerate()
            {
                let (grp, p) = (first + j / k, g.idx[first * k + j] as usize);
                let centre = &g.centre[grp * c..(grp + 1) * c];
                let src = &g.h[p * c..(p + 1) * c];
                for ch in 0..c {
                    row[ch] = ((src[ch] - centre[ch]) * scale[ch] + shift[ch]).max(0.0);
                }
            }
            let y = rest.run(&mut s.a, &mut s.b, rows);
            for (orow, members) in o.chunks_exact_mut(out_c).zip(y.chunks_exact(k * out_c)) {
                orow.copy_from_slice(&members[..out_c]);
                for m in members.chunks_exact(out_c).skip(1) {
                    for (o, &v) in orow.iter_mut().zip(m) {
                        *o = if v > *o { v } else { *o };
                    }
                }
            }
        });
    Ok(out)
}

/// What the head's outputs become.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Output {
    /// One logit: its sigmoid.
    Sigmoid,
    /// Two logits: the softmax probability of the second.
    SecondOfTwo,
}

/// The last feature-propagation layer and the head in inference mode, scoring any points from
/// a batch's first-level features.
pub(crate) struct DenseHead {
    /// The first-level features through the first layer's part for them, scaled by its batch
    /// norm: `[m, c]`.
    coarse: Vec<f32>,
    /// The first layer's part for the skip link, scaled, with the batch norm's shift as bias.
    skip: Folded,
    /// The layer's other blocks, the head and the output layer.
    chain: Chain,
    output: Output,
}

impl DenseHead {
    /// The head for first-level features already through the first layer and scaled
    /// (`coarse`, `[m, skip.output]`), the skip part `skip` (not rectified), the rest `chain`.
    pub(crate) fn new(
        coarse: Vec<f32>,
        skip: Folded,
        chain: Chain,
        output: Output,
    ) -> Result<Self> {
        let want = match output {
            Output::Sigmoid => 1,
            Output::SecondOfTwo => 2,
        };
        if skip.relu
            || skip.output == 0
            || !coarse.len().is_multiple_of(skip.output)
            || chain.input != skip.output
            || chain.output() != want
        {
            return Err(ModelError::Data(format!(
                "a dense head of {} first-level values, a skip part of {} outputs, then {} -> {} \
                 channels for {want} outputs",
                coarse.len(),
                skip.output,
                chain.input,
                chain.output()
            )));
        }
        Ok(DenseHead {
            coarse,
            skip,
            chain,
            output,
        })
    }

    /// Scores the points with inputs `features` (`[n, skip inputs]`), 3 nearest first-level
    /// rows `idx` and their weights `w` (`[n * 3]` each); in parallel over blocks of points.
    pub(crate) fn scores(&self, features: &[f32], idx: &[u32], w: &[f32]) -> Result<Vec<f32>> {
        let (fin, c) = (self.skip.input, self.skip.output);
        let m = self.coarse.len() / c;
        let n = features.len().checked_div(fin).unwrap_or(0);
        if fin == 0 || features.len() != n * fin || idx.len() != n * 3 || w.len() != n * 3 {
            return Err(ModelError::Data(format!(
                "dense scoring: {} input values in rows of {fin}, {} neighbours and {} weights",
                features.len(),
                idx.len(),
                w.len()
            )));
        }
        if let Some(&p) = idx.iter().find(|&&p| p as usize >= m) {
            return Err(ModelError::Data(format!(
                "dense scoring: neighbour {p} of {m} first-level rows"
            )));
        }
        let mut scores = vec![0f32; n];
        scores.par_chunks_mut(BLOCK_ROWS).enumerate().for_each_init(
            Scratch::default,
            |s, (bi, out)| {
                let first = bi * BLOCK_ROWS;
                let rows = out.len();
                s.a.resize(BLOCK_ROWS * fin, 0.0);
                s.a[..rows * fin].copy_from_slice(&features[first * fin..(first + rows) * fin]);
                self.skip.apply(&s.a, BLOCK_ROWS, &mut s.b);
                for (r, row) in s.b.chunks_exact_mut(c).take(rows).enumerate() {
                    for j in 0..3 {
                        let q = (first + r) * 3 + j;
                        let p = idx[q] as usize;
                        let wj = w[q];
                        for (v, &x) in row.iter_mut().zip(&self.coarse[p * c..(p + 1) * c]) {
                            *v += wj * x;
                        }
                    }
                    for v in row.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
                let y = self.chain.run(&mut s.b, &mut s.a, BLOCK_ROWS);
                match self.output {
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
            },
        );
        Ok(scores)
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
}
