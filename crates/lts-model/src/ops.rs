//! Custom tensor operations with their own backward pass: max pooling over the neighbours of
//! each ball, and the feature-propagation layers' 3-NN interpolation. Candle's generic `max`
//! backward compares every element against the broadcast maximum and is the most expensive step
//! of a PointNet++ backward pass on the CPU; this one remembers where each maximum came from and
//! scatters the gradient there. The interpolation as Candle operations (gather, broadcast
//! multiply, sum) makes three passes and a tensor three times the output; this one is a
//! single weighted gather, and its backward a weighted scatter.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The f32 elements of `what`, an argument of custom op `op`, as a contiguous CPU tensor, or an
/// error naming both.
pub(crate) fn f32_slice<'a>(
    op: &str,
    what: &str,
    storage: &'a CpuStorage,
    layout: &Layout,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: {what} must be f32");
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: {what} must be contiguous");
    };
    Ok(&data[start..end])
}

/// Runs `f` on the f32 elements of `t`: in place when `t` is a contiguous f32 tensor on the
/// CPU (a backward pass's inputs and gradients usually are), else on a contiguous copy.
pub(crate) fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(CpuStorage::F32(data)), Some((start, end))) =
            (&*storage, layout.contiguous_offsets())
        {
            return f(&data[start..end]);
        }
    }
    let copy: Vec<f32> = t.flatten_all()?.to_vec1()?;
    f(&copy)
}

/// `out[targets[k]] += weight(k) * grad[source(k)]` for every entry `k` of `targets`, rows of
/// `c` channels, into an `[n, c]` result: the backward of a (weighted) gather. The channels are
/// split between threads, each scattering into its own columns, so no two threads write one
/// element.
fn scatter_rows(
    grad: &[f32],
    c: usize,
    targets: &[u32],
    source: impl Fn(usize) -> usize + Sync,
    weight: impl Fn(usize) -> f32 + Sync,
    n: usize,
) -> Vec<f32> {
    let cols = c.div_ceil(rayon::current_num_threads().max(1)).max(1);
    let starts: Vec<usize> = (0..c).step_by(cols).collect();
    let pieces: Vec<(usize, usize, Vec<f32>)> = starts
        .into_par_iter()
        .map(|c0| {
            let w = (c0 + cols).min(c) - c0;
            let mut acc = vec![0f32; n * w];
            for (k, &i) in targets.iter().enumerate() {
                let (r, wt) = (source(k), weight(k));
                let g = &grad[r * c + c0..r * c + c0 + w];
                let a = &mut acc[i as usize * w..(i as usize + 1) * w];
                for ch in 0..w {
                    a[ch] += wt * g[ch];
                }
            }
            (c0, w, acc)
        })
        .collect();
    let mut out = vec![0f32; n * c];
    for (c0, w, acc) in pieces {
        for i in 0..n {
            out[i * c + c0..i * c + c0 + w].copy_from_slice(&acc[i * w..(i + 1) * w]);
        }
    }
    out
}

/// Max over dimension 1 of a `[groups, k, channels]` tensor, giving `[groups, channels]`.
/// The gradient goes to the first maximum of each (group, channel), as in PyTorch.
struct GroupMax {
    argmax: Mutex<Option<Vec<u32>>>,
}

impl CustomOp1 for GroupMax {
    fn name(&self) -> &'static str {
        "lts-group-max"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, k, c) = layout.shape().dims3()?;
        let data = f32_slice(self.name(), "the input", storage, layout)?;
        let mut out = vec![0f32; g * c];
        let mut arg = vec![0u32; g * c];
        out.par_chunks_mut(c.max(1))
            .zip(arg.par_chunks_mut(c.max(1)))
            .enumerate()
            .for_each(|(gi, (o, a))| {
                let base = gi * k * c;
                o.copy_from_slice(&data[base..base + c]);
                for ki in 1..k {
                    let row = &data[base + ki * c..base + (ki + 1) * c];
                    for ch in 0..c {
                        if row[ch] > o[ch] {
                            o[ch] = row[ch];
                            a[ch] = ki as u32;
                        }
                    }
                }
            });
        if let Ok(mut slot) = self.argmax.lock() {
            *slot = Some(arg);
        }
        Ok((CpuStorage::F32(out), Shape::from((g, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (g, k, c) = arg.dims3()?;
        let slot = self
            .argmax
            .lock()
            .map_err(|_| candle_core::Error::Msg("lts-group-max: poisoned state".into()))?;
        let Some(am) = slot.as_ref() else {
            candle_core::bail!("lts-group-max: backward before forward");
        };
        let out = with_f32(grad_res, |grad| {
            let mut out = vec![0f32; g * k * c];
            out.par_chunks_mut((k * c).max(1))
                .enumerate()
                .for_each(|(gi, o)| {
                    for ch in 0..c {
                        let ki = am[gi * c + ch] as usize;
                        o[ki * c + ch] = grad[gi * c + ch];
                    }
                });
            Ok(out)
        })?;
        Ok(Some(Tensor::from_vec(out, (g, k, c), arg.device())?))
    }
}

/// Max over the `k` members of every group: `[groups, k, channels]` to `[groups, channels]`.
/// On the CPU a custom op with a scatter backward; elsewhere Candle's own `max`.
pub fn group_max(x: &Tensor) -> Result<Tensor> {
    match x.device() {
        Device::Cpu => x.contiguous()?.apply_op1(GroupMax {
            argmax: Mutex::new(None),
        }),
        _ => x.max(1),
    }
}

/// `out[r] = sum_s w[3r + s] * x[idx[3r + s]]`: each output row the weighted sum of three
/// rows of `x` `[m, d]`. The weights are data (the gradient flows to `x` only).
struct Interpolate {
    idx: Vec<u32>,
    w: Vec<f32>,
}

impl CustomOp1 for Interpolate {
    fn name(&self) -> &'static str {
        "lts-interpolate"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, d) = layout.shape().dims2()?;
        let x = f32_slice(self.name(), "the input", storage, layout)?;
        let rows = self.idx.len() / 3;
        let mut out = vec![0f32; rows * d];
        out.par_chunks_mut(d.max(1) * 64)
            .enumerate()
            .for_each(|(piece, o)| {
                for (j, orow) in o.chunks_exact_mut(d).enumerate() {
                    let r = piece * 64 + j;
                    for s in 0..3 {
                        let i = self.idx[3 * r + s] as usize;
                        let w = self.w[3 * r + s];
                        let xrow = &x[i * d..(i + 1) * d];
                        for ch in 0..d {
                            orow[ch] += w * xrow[ch];
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rows, d))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (m, d) = arg.dims2()?;
        // Output row r drew on rows idx[3r..3r + 3] with weights w[3r..3r + 3].
        let out = with_f32(grad_res, |grad| {
            Ok(scatter_rows(
                grad,
                d,
                &self.idx,
                |k| k / 3,
                |k| self.w[k],
                m,
            ))
        })?;
        Ok(Some(Tensor::from_vec(out, (m, d), arg.device())?))
    }
}

/// The 3-NN interpolation of feature propagation: row `r` of the result is
/// `sum_s w[3r + s] * x[idx[3r + s]]` for `x` `[m, d]`, `idx` `[n * 3]` (u32) and `w`
/// `[n, 3, 1]` (the layout [`crate::geometry::LevelPlan`] gives them), `[n, d]`. On the CPU a
/// custom op with a scatter backward; elsewhere Candle's gather, multiply and sum.
pub fn interpolate(x: &Tensor, idx: &Tensor, w: &Tensor) -> Result<Tensor> {
    match x.device() {
        Device::Cpu => {
            let idx: Vec<u32> = idx.to_vec1()?;
            let w: Vec<f32> = w.flatten_all()?.to_vec1()?;
            if idx.len() != w.len() || !idx.len().is_multiple_of(3) {
                candle_core::bail!(
                    "lts-interpolate: {} indices and {} weights; want three of each per row",
                    idx.len(),
                    w.len()
                );
            }
            let m = x.dim(0)?;
            if let Some(&bad) = idx.iter().find(|&&i| i as usize >= m) {
                candle_core::bail!("lts-interpolate: index {bad} of {m} rows");
            }
            x.contiguous()?.apply_op1(Interpolate { idx, w })
        }
        _ => {
            let rows = idx.dim(0)? / 3;
            let d = x.dim(1)?;
            x.index_select(idx, 0)?
                .reshape((rows, 3, d))?
                .broadcast_mul(w)?
                .sum(1)
        }
    }
}

/// Row `g * k + j` of the result: `h[idx[g * k + j]] - centre[g]`, for the per-point rows `h`
/// `[n, c]` and the centre rows `centre` `[groups, c]` of custom op `op`; in parallel over
/// groups: the gather of a set-abstraction layer's first MLP layer for [`group_centre`]
/// (inference on the CPU gathers inside [`crate::folded`]).
fn gather_centred(
    op: &str,
    (h, hl): (&CpuStorage, &Layout),
    (centre, cl): (&CpuStorage, &Layout),
    idx: &[u32],
    k: usize,
) -> Result<(CpuStorage, Shape)> {
    let (n, c) = hl.shape().dims2()?;
    let (groups, cc) = cl.shape().dims2()?;
    if cc != c || idx.len() != groups * k {
        candle_core::bail!(
            "{op}: [{n}, {c}] gathered by {} indices into {groups} groups of {k} with [{groups}, {cc}] centres",
            idx.len()
        );
    }
    if let Some(&bad) = idx.iter().find(|&&i| i as usize >= n) {
        candle_core::bail!("{op}: index {bad} of {n} rows");
    }
    let h = f32_slice(op, "the rows", h, hl)?;
    let centre = f32_slice(op, "the centres", centre, cl)?;
    let k = k.max(1);
    let mut out = vec![0f32; idx.len() * c];
    out.par_chunks_mut(k * c.max(1))
        .enumerate()
        .for_each(|(g, o)| {
            let cen = &centre[g * c..(g + 1) * c];
            for (j, orow) in o.chunks_exact_mut(c).enumerate() {
                let i = idx[g * k + j] as usize;
                let hrow = &h[i * c..(i + 1) * c];
                for ch in 0..c {
                    orow[ch] = hrow[ch] - cen[ch];
                }
            }
        });
    Ok((CpuStorage::F32(out), Shape::from((idx.len(), c))))
}

/// `out[g * k + j] = h[idx[g * k + j]] - centre[g]`: the members of every ball gathered from
/// the per-point rows `h` `[n, c]`, less their ball's centre row of `centre` `[groups, c]`.
struct GroupCentre {
    idx: Vec<u32>,
    k: usize,
}

impl CustomOp2 for GroupCentre {
    fn name(&self) -> &'static str {
        "lts-group-centre"
    }

    fn cpu_fwd(
        &self,
        h: &CpuStorage,
        hl: &Layout,
        centre: &CpuStorage,
        cl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        gather_centred(self.name(), (h, hl), (centre, cl), &self.idx, self.k)
    }

    fn bwd(
        &self,
        h: &Tensor,
        centre: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, c) = h.dims2()?;
        let groups = centre.dim(0)?;
        let k = self.k.max(1);
        let (gc, gh) = with_f32(grad_res, |grad| {
            // The centres: minus the sum over each ball's members.
            let mut gc = vec![0f32; groups * c];
            gc.par_chunks_mut(c.max(1)).enumerate().for_each(|(g, o)| {
                for j in 0..k {
                    let row = &grad[(g * k + j) * c..(g * k + j + 1) * c];
                    for ch in 0..c {
                        o[ch] -= row[ch];
                    }
                }
            });
            // The points: every member's gradient scattered back.
            Ok((gc, scatter_rows(grad, c, &self.idx, |r| r, |_| 1.0, n)))
        })?;
        Ok((
            Some(Tensor::from_vec(gh, (n, c), h.device())?),
            Some(Tensor::from_vec(gc, (groups, c), centre.device())?),
        ))
    }
}

/// The members of every ball less its centre: row `g * k + j` of the result is
/// `h[idx[g * k + j]] - centre[g]` for `h` `[n, c]`, `idx` `[groups * k]` (u32) and `centre`
/// `[groups, c]`, `[groups * k, c]`. On the CPU a custom op whose backward scatters to `h` and
/// sums to `centre` in parallel; elsewhere Candle's gather and broadcast subtraction.
pub fn group_centre(h: &Tensor, idx: &Tensor, centre: &Tensor) -> Result<Tensor> {
    let groups = centre.dim(0)?;
    let rows = idx.dim(0)?;
    let c = h.dim(1)?;
    if groups == 0 || !rows.is_multiple_of(groups) {
        candle_core::bail!("lts-group-centre: {rows} members for {groups} groups");
    }
    let k = rows / groups;
    match h.device() {
        Device::Cpu => h.contiguous()?.apply_op2(
            &centre.contiguous()?,
            GroupCentre {
                idx: idx.to_vec1()?,
                k,
            },
        ),
        _ => h
            .index_select(idx, 0)?
            .reshape((groups, k, c))?
            .broadcast_sub(&centre.unsqueeze(1)?)?
            .reshape((rows, c)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// Checks `analytic`, the gradient of `f` at `vals`, against central differences of
    /// step 0.01, element by element, to `tol`.
    fn assert_finite_differences(
        vals: &[f32],
        analytic: &[f32],
        tol: f32,
        f: impl Fn(&[f32]) -> Result<f32>,
    ) -> Result<()> {
        let step = 1e-2f32;
        for i in 0..vals.len() {
            let (mut up, mut dn) = (vals.to_vec(), vals.to_vec());
            up[i] += step;
            dn[i] -= step;
            let numeric = (f(&up)? - f(&dn)?) / (2.0 * step);
            assert!(
                (numeric - analytic[i]).abs() < tol,
                "element {i}: numeric {numeric} analytic {}",
                analytic[i]
            );
        }
        Ok(())
    }

    #[test]
    fn forward_equals_candle_max() -> Result<()> {
        let x = Tensor::randn(0f32, 1.0, (7, 5, 3), &Device::Cpu)?;
        let a: Vec<f32> = group_max(&x)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = x.max(1)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        Ok(())
    }

    fn candle_interpolate(x: &Tensor, idx: &Tensor, w: &Tensor) -> Result<Tensor> {
        let rows = idx.dim(0)? / 3;
        x.index_select(idx, 0)?
            .reshape((rows, 3, x.dim(1)?))?
            .broadcast_mul(w)?
            .sum(1)
    }

    #[test]
    fn interpolation_equals_gather_multiply_sum_and_its_gradient_candles() -> Result<()> {
        let dev = Device::Cpu;
        let (m, d, n) = (9, 5, 200);
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (m, d), &dev)?)?;
        let idx: Vec<u32> = (0..n * 3).map(|i| ((i * 7 + i / 5) % m) as u32).collect();
        let idx = Tensor::from_vec(idx, n * 3, &dev)?;
        let w = Tensor::rand(0f32, 1.0, (n, 3, 1), &dev)?;
        let a = interpolate(x.as_tensor(), &idx, &w)?;
        let b = candle_interpolate(x.as_tensor(), &idx, &w)?;
        let diff = (&a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "forward differs by {diff}");
        let up = Tensor::randn(0f32, 1.0, (n, d), &dev)?;
        let ga = (a * &up)?.sum_all()?.backward()?;
        let gb = (b * &up)?.sum_all()?.backward()?;
        let (ga, gb) = (
            ga.get(x.as_tensor()).expect("gradient"),
            gb.get(x.as_tensor()).expect("gradient"),
        );
        let diff = (ga - gb)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-4, "gradient differs by {diff}");
        let bad = Tensor::from_vec(vec![m as u32; 3], 3, &dev)?;
        assert!(interpolate(x.as_tensor(), &bad, &w.narrow(0, 0, 1)?).is_err());
        Ok(())
    }

    #[test]
    fn group_centre_and_its_gradients_equal_candles_gather_and_subtraction() -> Result<()> {
        let dev = Device::Cpu;
        let (n, c, groups, k) = (40, 6, 7, 5);
        let h = Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, c), &dev)?)?;
        let cen = Var::from_tensor(&Tensor::randn(0f32, 1.0, (groups, c), &dev)?)?;
        let idx: Vec<u32> = (0..groups * k).map(|i| ((i * 11 + 2) % n) as u32).collect();
        let idx = Tensor::from_vec(idx, groups * k, &dev)?;
        let a = group_centre(h.as_tensor(), &idx, cen.as_tensor())?;
        let b = h
            .as_tensor()
            .index_select(&idx, 0)?
            .reshape((groups, k, c))?
            .broadcast_sub(&cen.as_tensor().unsqueeze(1)?)?
            .reshape((groups * k, c))?;
        let d = (&a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(d, 0.0);
        let up = Tensor::randn(0f32, 1.0, (groups * k, c), &dev)?;
        let ga = (a * &up)?.sum_all()?.backward()?;
        let gb = (b * &up)?.sum_all()?.backward()?;
        for v in [&h, &cen] {
            let (x, y) = (
                ga.get(v.as_tensor()).expect("gradient"),
                gb.get(v.as_tensor()).expect("gradient"),
            );
            let d = (x - y)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-4, "gradient differs by {d}");
        }
        let bad = Tensor::from_vec(vec![n as u32; groups * k], groups * k, &dev)?;
        assert!(group_centre(h.as_tensor(), &bad, cen.as_tensor()).is_err());
        Ok(())
    }

    /// The analytic gradients of sum(u * group_centre(h, c)) against central finite
    /// differences, for both arguments.
    #[test]
    fn group_centre_backward_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let (n, c, groups, k) = (8, 3, 4, 3);
        let hv: Vec<f32> = (0..n * c).map(|i| ((i * 7 % 17) as f32) * 0.1).collect();
        let cv: Vec<f32> = (0..groups * c)
            .map(|i| ((i * 5 % 11) as f32) * 0.1)
            .collect();
        let idx: Vec<u32> = (0..groups * k).map(|i| ((i * 3 + 1) % n) as u32).collect();
        let idx = Tensor::from_vec(idx, groups * k, &dev)?;
        let u = Tensor::randn(0f32, 1.0, (groups * k, c), &dev)?;
        let h = Var::from_tensor(&Tensor::from_vec(hv.clone(), (n, c), &dev)?)?;
        let cen = Var::from_tensor(&Tensor::from_vec(cv.clone(), (groups, c), &dev)?)?;
        let grads = (group_centre(h.as_tensor(), &idx, cen.as_tensor())? * &u)?
            .sum_all()?
            .backward()?;
        let f = |hv: &[f32], cv: &[f32]| -> Result<f32> {
            let h = Tensor::from_vec(hv.to_vec(), (n, c), &dev)?;
            let cen = Tensor::from_vec(cv.to_vec(), (groups, c), &dev)?;
            (group_centre(&h, &idx, &cen)? * &u)?
                .sum_all()?
                .to_scalar::<f32>()
        };
        let gh: Vec<f32> = grads
            .get(h.as_tensor())
            .expect("h")
            .flatten_all()?
            .to_vec1()?;
        assert_finite_differences(&hv, &gh, 2e-3, |v| f(v, &cv))?;
        let gc: Vec<f32> = grads
            .get(cen.as_tensor())
            .expect("c")
            .flatten_all()?
            .to_vec1()?;
        assert_finite_differences(&cv, &gc, 2e-3, |v| f(&hv, v))
    }

    /// The analytic gradient of sum(u * interpolate(x)) against central finite differences.
    #[test]
    fn interpolation_backward_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let (m, d, n) = (6, 4, 30);
        let vals: Vec<f32> = (0..m * d)
            .map(|i| ((i * 13 % 29) as f32) * 0.1 - 1.0)
            .collect();
        let idx: Vec<u32> = (0..n * 3).map(|i| ((i * 5 + 1) % m) as u32).collect();
        let idx = Tensor::from_vec(idx, n * 3, &dev)?;
        let w = Tensor::rand(0f32, 1.0, (n, 3, 1), &dev)?;
        let u = Tensor::randn(0f32, 1.0, (n, d), &dev)?;
        let x = Var::from_tensor(&Tensor::from_vec(vals.clone(), (m, d), &dev)?)?;
        let grads = (interpolate(x.as_tensor(), &idx, &w)? * &u)?
            .sum_all()?
            .backward()?;
        let analytic: Vec<f32> = grads
            .get(x.as_tensor())
            .expect("gradient")
            .flatten_all()?
            .to_vec1()?;
        let f = |v: &[f32]| -> Result<f32> {
            let t = Tensor::from_vec(v.to_vec(), (m, d), &dev)?;
            (interpolate(&t, &idx, &w)? * &u)?
                .sum_all()?
                .to_scalar::<f32>()
        };
        assert_finite_differences(&vals, &analytic, 2e-3, f)
    }

    /// The analytic gradient of sum(w * group_max(x)) against central finite differences.
    #[test]
    fn backward_matches_finite_differences() -> Result<()> {
        let (g, k, c) = (4, 6, 3);
        // Distinct values, well separated, so that the max is unique and differentiable.
        let vals: Vec<f32> = (0..g * k * c)
            .map(|i| ((i * 37 % 101) as f32) * 0.1 - 5.0)
            .collect();
        let w = Tensor::randn(0f32, 1.0, (g, c), &Device::Cpu)?;
        let x = Var::from_tensor(&Tensor::from_vec(vals.clone(), (g, k, c), &Device::Cpu)?)?;
        let loss = (group_max(x.as_tensor())? * &w)?.sum_all()?;
        let grads = loss.backward()?;
        let analytic: Vec<f32> = grads
            .get(x.as_tensor())
            .expect("gradient")
            .flatten_all()?
            .to_vec1()?;
        let f = |v: &[f32]| -> Result<f32> {
            let t = Tensor::from_vec(v.to_vec(), (g, k, c), &Device::Cpu)?;
            (group_max(&t)? * &w)?.sum_all()?.to_scalar::<f32>()
        };
        assert_finite_differences(&vals, &analytic, 1e-3, f)
    }
}
