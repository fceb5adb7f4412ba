//! Batch normalisation followed by a ReLU as one operation on the CPU, with its own backward
//! pass. Written with Candle's primitives, a training-mode batch norm is some ten tensor
//! operations forward and twice that backward, several of them reductions over the rows that
//! Candle's CPU backend runs on one thread; `lts bench model` found them to be most of a
//! step's time. Here each direction is two parallel passes over the rows: the per-channel sums,
//! then the element-wise result.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::ops::{f32_slice, with_f32};

/// Rows per parallel work item.
const ROWS: usize = 1024;

/// Training-mode statistics kept by the forward pass for the backward one.
#[derive(Debug, Clone, Default)]
struct Stats {
    /// Batch mean per channel.
    mean: Vec<f32>,
    /// Biased batch variance per channel.
    var: Vec<f32>,
    /// `1 / sqrt(var + eps)` per channel.
    inv_std: Vec<f32>,
}

/// `relu(gamma * (x - mean) / sqrt(var + eps) + beta)` over `[rows, channels]`, with the
/// batch's own mean and biased variance. The statistics are shared with the caller, who needs
/// them for the running averages.
struct BnRelu {
    eps: f32,
    stats: Arc<Mutex<Option<Stats>>>,
}

/// Per-channel sums of `f(row)` over row blocks, added up.
fn channel_sums<F>(rows: usize, c: usize, f: F) -> Vec<Vec<f64>>
where
    F: Fn(usize, &mut [Vec<f64>]) + Sync,
{
    let parts: Vec<Vec<Vec<f64>>> = (0..rows.div_ceil(ROWS))
        .into_par_iter()
        .map(|b| {
            let mut acc = vec![vec![0f64; c]; 2];
            for r in b * ROWS..((b + 1) * ROWS).min(rows) {
                f(r, &mut acc);
            }
            acc
        })
        .collect();
    let mut total = vec![vec![0f64; c]; 2];
    for p in parts {
        for (t, p) in total.iter_mut().zip(p) {
            for (t, p) in t.iter_mut().zip(p) {
                *t += p;
            }
        }
    }
    total
}

/// What the backward pass reads: `[rows, c]` inputs, outputs and output gradients, and the
/// forward pass's per-channel statistics.
struct BwdInputs<'a> {
    c: usize,
    x: &'a [f32],
    y: &'a [f32],
    dy: &'a [f32],
    mean: &'a [f32],
    inv_std: &'a [f32],
    gamma: &'a [f32],
}

/// The gradient through the ReLU: the output gradient where the output is positive.
#[inline]
fn through_relu(y: f32, dy: f32) -> f32 {
    if y > 0.0 { dy } else { 0.0 }
}

/// `dx`, `dgamma` and `dbeta` of the batch norm and ReLU. Per channel, `dbeta` sums the
/// gradient through the ReLU and `dgamma` that times the normalised input, in f64, a block of
/// [`ROWS`] rows at a time with the blocks added in order; then
/// `dx = gamma inv_std / n (n g - dbeta - xhat dgamma)`. The loops run along the channels of a
/// row over plain slices, so they vectorise.
fn bn_relu_grads(b: BwdInputs<'_>, rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let c = b.c;
    if c == 0 || rows == 0 {
        return (Vec::new(), vec![0.0; c], vec![0.0; c]);
    }
    let block = ROWS * c;
    let parts: Vec<(Vec<f64>, Vec<f64>)> =
        b.x.par_chunks(block)
            .zip(b.y.par_chunks(block))
            .zip(b.dy.par_chunks(block))
            .map(|((x, y), dy)| {
                let (mut s0, mut s1) = (vec![0f64; c], vec![0f64; c]);
                for ((x, y), dy) in x
                    .chunks_exact(c)
                    .zip(y.chunks_exact(c))
                    .zip(dy.chunks_exact(c))
                {
                    let stats = b.mean.iter().zip(b.inv_std);
                    for ((((a0, a1), (m, s)), x), (y, dy)) in s0
                        .iter_mut()
                        .zip(s1.iter_mut())
                        .zip(stats)
                        .zip(x)
                        .zip(y.iter().zip(dy))
                    {
                        let g = f64::from(through_relu(*y, *dy));
                        *a0 += g;
                        *a1 += g * f64::from((x - m) * s);
                    }
                }
                (s0, s1)
            })
            .collect();
    let (mut sum_g, mut sum_gx) = (vec![0f64; c], vec![0f64; c]);
    for (p0, p1) in parts {
        for (t, p) in sum_g.iter_mut().zip(p0) {
            *t += p;
        }
        for (t, p) in sum_gx.iter_mut().zip(p1) {
            *t += p;
        }
    }
    let dbeta: Vec<f32> = sum_g.iter().map(|v| *v as f32).collect();
    let dgamma: Vec<f32> = sum_gx.iter().map(|v| *v as f32).collect();
    let n = rows.max(1) as f32;
    // `gamma inv_std / n`, evaluated left to right as the formula reads.
    let scale: Vec<f32> = b
        .gamma
        .iter()
        .zip(b.inv_std)
        .map(|(g, s)| g * s / n)
        .collect();
    let mut dx = vec![0f32; rows * c];
    dx.par_chunks_mut(block)
        .zip(b.x.par_chunks(block))
        .zip(b.y.par_chunks(block).zip(b.dy.par_chunks(block)))
        .for_each(|((o, x), (y, dy))| {
            for (((o, x), y), dy) in o
                .chunks_exact_mut(c)
                .zip(x.chunks_exact(c))
                .zip(y.chunks_exact(c))
                .zip(dy.chunks_exact(c))
            {
                let per_channel = b
                    .mean
                    .iter()
                    .zip(b.inv_std)
                    .zip(scale.iter().zip(dbeta.iter().zip(&dgamma)));
                for (((o, x), (y, dy)), ((m, s), (k, (db, dg)))) in
                    o.iter_mut().zip(x).zip(y.iter().zip(dy)).zip(per_channel)
                {
                    let xhat = (x - m) * s;
                    *o = k * (n * through_relu(*y, *dy) - db - xhat * dg);
                }
            }
        });
    (dx, dgamma, dbeta)
}

impl CustomOp3 for BnRelu {
    fn name(&self) -> &'static str {
        "lts-bn-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (rows, c) = l1.shape().dims2()?;
        let x = f32_slice(self.name(), "the input", s1, l1)?;
        let gamma = f32_slice(self.name(), "gamma", s2, l2)?;
        let beta = f32_slice(self.name(), "beta", s3, l3)?;
        if gamma.len() != c || beta.len() != c {
            candle_core::bail!("lts-bn-relu: gamma and beta must have {c} channels");
        }
        let n = rows.max(1) as f64;
        let sums = channel_sums(rows, c, |r, acc| {
            for (a, v) in acc[0].iter_mut().zip(&x[r * c..(r + 1) * c]) {
                *a += *v as f64;
            }
        });
        let mean: Vec<f32> = sums[0].iter().map(|s| (s / n) as f32).collect();
        let sq = channel_sums(rows, c, |r, acc| {
            for ((a, v), m) in acc[0].iter_mut().zip(&x[r * c..(r + 1) * c]).zip(&mean) {
                let d = (*v - *m) as f64;
                *a += d * d;
            }
        });
        let var: Vec<f32> = sq[0].iter().map(|s| (s / n) as f32).collect();
        let inv_std: Vec<f32> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let scale: Vec<f32> = gamma.iter().zip(&inv_std).map(|(g, s)| g * s).collect();
        let mut out = vec![0f32; rows * c];
        out.par_chunks_mut((ROWS * c).max(1))
            .zip(x.par_chunks((ROWS * c).max(1)))
            .for_each(|(o, x)| {
                for (o, x) in o.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
                    for ch in 0..c {
                        let v = (x[ch] - mean[ch]) * scale[ch] + beta[ch];
                        o[ch] = if v > 0.0 { v } else { 0.0 };
                    }
                }
            });
        if let Ok(mut slot) = self.stats.lock() {
            *slot = Some(Stats { mean, var, inv_std });
        }
        Ok((CpuStorage::F32(out), Shape::from((rows, c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, c) = x.dims2()?;
        let stats = self
            .stats
            .lock()
            .map_err(|_| candle_core::Error::Msg("lts-bn-relu: poisoned state".into()))?
            .clone();
        let Some(Stats { mean, inv_std, .. }) = stats else {
            candle_core::bail!("lts-bn-relu: backward before forward");
        };
        let gv: Vec<f32> = gamma.to_vec1()?;
        // The inputs and the gradient are read where they lie (no copies).
        let (dx, dgamma, dbeta) = with_f32(x, |xv| {
            with_f32(res, |y| {
                with_f32(grad_res, |dy| {
                    Ok(bn_relu_grads(
                        BwdInputs {
                            c,
                            x: xv,
                            y,
                            dy,
                            mean: &mean,
                            inv_std: &inv_std,
                            gamma: &gv,
                        },
                        rows,
                    ))
                })
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (rows, c), dev)?),
            Some(Tensor::from_vec(dgamma, c, dev)?),
            Some(Tensor::from_vec(dbeta, c, dev)?),
        ))
    }
}

/// The result of [`bn_relu_train`]: the activations and the batch statistics (detached) for
/// the running averages.
pub struct BnReluOut {
    /// `[rows, channels]`.
    pub y: Tensor,
    /// The batch mean per channel, `[channels]`.
    pub mean: Tensor,
    /// The biased batch variance per channel, `[channels]`.
    pub var: Tensor,
}

/// Training-mode batch norm and ReLU of `x` (`[rows, channels]`, f32, on the CPU) in one
/// operation, differentiable in `x`, `gamma` and `beta`.
pub fn bn_relu_train(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<BnReluOut> {
    let stats = Arc::new(Mutex::new(None));
    let op = BnRelu {
        eps: eps as f32,
        stats: stats.clone(),
    };
    let y = x
        .contiguous()?
        .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    let stats = stats
        .lock()
        .map_err(|_| candle_core::Error::Msg("lts-bn-relu: poisoned state".into()))?
        .clone()
        .unwrap_or_default();
    let dev = x.device();
    let c = stats.mean.len();
    Ok(BnReluOut {
        y,
        mean: Tensor::from_vec(stats.mean, c, dev)?,
        var: Tensor::from_vec(stats.var, c, dev)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The same function written with Candle's primitives (what `BatchNorm::forward` does).
    fn composite(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
        let mean = x.mean_keepdim(0)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(0)?;
        centred
            .broadcast_div(&(var + eps)?.sqrt()?)?
            .broadcast_mul(gamma)?
            .broadcast_add(beta)?
            .relu()
    }

    fn inputs(rows: usize, c: usize) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        // Values away from the ReLU's kink after normalisation: finite differences stay on one
        // side of it.
        let x: Vec<f32> = (0..rows * c)
            .map(|i| ((i * 53 % 97) as f32) * 0.07 - 3.0 + (i % c) as f32)
            .collect();
        let gamma: Vec<f32> = (0..c).map(|i| 0.5 + 0.3 * i as f32).collect();
        let beta: Vec<f32> = (0..c).map(|i| 0.2 - 0.15 * i as f32).collect();
        Ok((x, gamma, beta))
    }

    #[test]
    fn forward_equals_the_composite_and_reports_the_batch_statistics() -> Result<()> {
        let dev = Device::Cpu;
        let (rows, c) = (2500, 5); // more than one block of rows
        let (x, g, b) = inputs(rows, c)?;
        let x = Tensor::from_vec(x, (rows, c), &dev)?;
        let g = Tensor::from_vec(g, c, &dev)?;
        let b = Tensor::from_vec(b, c, &dev)?;
        let out = bn_relu_train(&x, &g, &b, 1e-5)?;
        let want = composite(&x, &g, &b, 1e-5)?;
        let diff = (out.y - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "largest difference {diff}");
        let mean = (out.mean - x.mean(0)?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(mean < 1e-5, "mean off by {mean}");
        let var_want = x.broadcast_sub(&x.mean_keepdim(0)?)?.sqr()?.mean(0)?;
        let var = (out.var - var_want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(var < 1e-4, "variance off by {var}");
        Ok(())
    }

    /// The backward pass's sums and `dx` equal, bit for bit, the formula evaluated element by
    /// element in the same order (rows in blocks of [`ROWS`], blocks added in order), over more
    /// than one block and with outputs on both sides of the ReLU.
    #[test]
    fn gradients_equal_the_element_by_element_formula_bit_for_bit() {
        let (rows, c) = (ROWS * 2 + 77, 6);
        let (x, gamma, _) = inputs(rows, c).unwrap();
        let y: Vec<f32> = (0..rows * c)
            .map(|i| ((i * 37 % 11) as f32) - 5.0)
            .collect();
        let dy: Vec<f32> = (0..rows * c)
            .map(|i| ((i * 17 % 23) as f32) * 0.1 - 1.1)
            .collect();
        let mean: Vec<f32> = (0..c).map(|ch| ch as f32 * 0.7 - 1.0).collect();
        let inv_std: Vec<f32> = (0..c).map(|ch| 0.3 + ch as f32 * 0.11).collect();
        let (dx, dgamma, dbeta) = bn_relu_grads(
            BwdInputs {
                c,
                x: &x,
                y: &y,
                dy: &dy,
                mean: &mean,
                inv_std: &inv_std,
                gamma: &gamma,
            },
            rows,
        );
        let g = |i: usize| if y[i] > 0.0 { dy[i] } else { 0.0 };
        let (mut sg, mut sgx) = (vec![0f64; c], vec![0f64; c]);
        for b in 0..rows.div_ceil(ROWS) {
            let (mut a0, mut a1) = (vec![0f64; c], vec![0f64; c]);
            for r in b * ROWS..((b + 1) * ROWS).min(rows) {
                for ch in 0..c {
                    let i = r * c + ch;
                    a0[ch] += g(i) as f64;
                    a1[ch] += g(i) as f64 * ((x[i] - mean[ch]) * inv_std[ch]) as f64;
                }
            }
            for ch in 0..c {
                sg[ch] += a0[ch];
                sgx[ch] += a1[ch];
            }
        }
        let want_db: Vec<f32> = sg.iter().map(|v| *v as f32).collect();
        let want_dg: Vec<f32> = sgx.iter().map(|v| *v as f32).collect();
        assert_eq!(dbeta, want_db);
        assert_eq!(dgamma, want_dg);
        let n = rows as f32;
        for i in 0..rows * c {
            let ch = i % c;
            let xhat = (x[i] - mean[ch]) * inv_std[ch];
            let want = gamma[ch] * inv_std[ch] / n * (n * g(i) - want_db[ch] - xhat * want_dg[ch]);
            assert_eq!(dx[i].to_bits(), want.to_bits(), "element {i}");
        }
    }

    /// The analytic gradients of `sum(w * bn_relu(x))` against central finite differences in
    /// f64 arithmetic of the same formula, and against Candle's autograd of the composite.
    #[test]
    fn backward_matches_finite_differences_and_autograd() -> Result<()> {
        let dev = Device::Cpu;
        let (rows, c) = (9, 3);
        let eps = 1e-5;
        let (x0, g0, b0) = inputs(rows, c)?;
        let w: Vec<f32> = (0..rows * c)
            .map(|i| ((i * 29 % 31) as f32) / 31.0 - 0.4)
            .collect();
        let wt = Tensor::from_vec(w.clone(), (rows, c), &dev)?;
        let x = Var::from_tensor(&Tensor::from_vec(x0.clone(), (rows, c), &dev)?)?;
        let g = Var::from_tensor(&Tensor::from_vec(g0.clone(), c, &dev)?)?;
        let b = Var::from_tensor(&Tensor::from_vec(b0.clone(), c, &dev)?)?;
        let loss = (bn_relu_train(x.as_tensor(), g.as_tensor(), b.as_tensor(), eps)?.y * &wt)?
            .sum_all()?;
        let grads = loss.backward()?;
        let get = |v: &Var| -> Result<Vec<f32>> {
            grads
                .get(v.as_tensor())
                .ok_or_else(|| candle_core::Error::Msg("no gradient".into()))?
                .flatten_all()?
                .to_vec1()
        };
        let (dx, dg, db) = (get(&x)?, get(&g)?, get(&b)?);

        // The loss in f64, straight from the definition.
        let f = |x: &[f32], g: &[f32], b: &[f32]| -> f64 {
            let mut total = 0.0;
            for ch in 0..c {
                let col: Vec<f64> = (0..rows).map(|r| x[r * c + ch] as f64).collect();
                let m = col.iter().sum::<f64>() / rows as f64;
                let v = col.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / rows as f64;
                for (r, xv) in col.iter().enumerate() {
                    let y = (xv - m) / (v + eps).sqrt() * g[ch] as f64 + b[ch] as f64;
                    total += y.max(0.0) * w[r * c + ch] as f64;
                }
            }
            total
        };
        let h = 1e-3f32;
        let check = |analytic: &[f32], which: usize| {
            let base = [x0.clone(), g0.clone(), b0.clone()];
            for i in 0..analytic.len() {
                let (mut up, mut dn) = (base.clone(), base.clone());
                up[which][i] += h;
                dn[which][i] -= h;
                let numeric =
                    (f(&up[0], &up[1], &up[2]) - f(&dn[0], &dn[1], &dn[2])) / (2.0 * h as f64);
                assert!(
                    (numeric - analytic[i] as f64).abs() < 2e-3,
                    "input {which}, element {i}: numeric {numeric}, analytic {}",
                    analytic[i]
                );
            }
        };
        check(&dx, 0);
        check(&dg, 1);
        check(&db, 2);

        // Candle's autograd of the composite gives the same gradients.
        let loss2 =
            (composite(x.as_tensor(), g.as_tensor(), b.as_tensor(), eps)? * &wt)?.sum_all()?;
        let grads2 = loss2.backward()?;
        for (v, ours) in [(&x, &dx), (&g, &dg), (&b, &db)] {
            let theirs: Vec<f32> = grads2
                .get(v.as_tensor())
                .ok_or_else(|| candle_core::Error::Msg("no gradient".into()))?
                .flatten_all()?
                .to_vec1()?;
            for (a, t) in ours.iter().zip(&theirs) {
                assert!((a - t).abs() < 1e-4, "autograd {t}, ours {a}");
            }
        }
        Ok(())
    }
}
