//! Custom tensor operations with their own backward pass: max pooling over the neighbours of
//! each ball. Candle's generic `max` backward compares every element against the broadcast
//! maximum and is the most expensive step of a PointNet++ backward pass on the CPU; this one
//! remembers where each maximum came from and scatters the gradient there.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("lts-group-max: only f32 is supported");
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("lts-group-max: the input must be contiguous");
        };
        let data = &data[start..end];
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
        let grad: Vec<f32> = grad_res.flatten_all()?.to_vec1()?;
        let mut out = vec![0f32; g * k * c];
        out.par_chunks_mut((k * c).max(1))
            .enumerate()
            .for_each(|(gi, o)| {
                for ch in 0..c {
                    let ki = am[gi * c + ch] as usize;
                    o[ki * c + ch] = grad[gi * c + ch];
                }
            });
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    #[test]
    fn forward_equals_candle_max() -> Result<()> {
        let x = Tensor::randn(0f32, 1.0, (7, 5, 3), &Device::Cpu)?;
        let a: Vec<f32> = group_max(&x)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = x.max(1)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        Ok(())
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
        let h = 1e-2f32;
        for i in 0..vals.len() {
            let (mut up, mut dn) = (vals.clone(), vals.clone());
            up[i] += h;
            dn[i] -= h;
            let numeric = (f(&up)? - f(&dn)?) / (2.0 * h);
            assert!(
                (numeric - analytic[i]).abs() < 1e-3,
                "element {i}: numeric {numeric} analytic {}",
                analytic[i]
            );
        }
        Ok(())
    }
}
