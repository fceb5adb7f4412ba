//! Fused operations for inference on the CPU, where batch norm uses its running statistics and
//! so is a per-channel scale and shift: `relu(x * scale + shift)` in one parallel pass instead
//! of three tensor operations (each a pass over memory and an allocation), and the same applied
//! to a set-abstraction layer's gathered pre-activations, `relu((h[idx] - c[group]) * scale +
//! shift)`, without materialising the gather. They have no backward pass: training takes the
//! differentiable path ([`crate::layers::BatchNorm::forward_relu`] with `train`).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use crate::ops::{f32_slice, gather_centred};
use rayon::prelude::*;

/// Rows per parallel piece.
const ROWS: usize = 256;

/// `relu(x * scale + shift)` over the rows of `[rows, channels]`.
struct AffineRelu {
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl CustomOp1 for AffineRelu {
    fn name(&self) -> &'static str {
        "lts-affine-relu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (rows, c) = layout.shape().dims2()?;
        if c != self.scale.len() {
            candle_core::bail!("lts-affine-relu: {c} channels, {} scales", self.scale.len());
        }
        let x = f32_slice(self.name(), "the input", storage, layout)?;
        let mut out = vec![0f32; rows * c];
        out.par_chunks_mut(ROWS * c.max(1))
            .zip(x.par_chunks(ROWS * c.max(1)))
            .for_each(|(o, x)| {
                for (orow, xrow) in o.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
                    for ch in 0..c {
                        orow[ch] = (xrow[ch] * self.scale[ch] + self.shift[ch]).max(0.0);
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rows, c))))
    }
}

/// `relu(x * scale + shift)` per channel of `[rows, channels]` (`scale` and `shift`
/// `[channels]`), on the CPU, in one pass.
pub fn affine_relu(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(AffineRelu {
        scale: scale.to_vec1()?,
        shift: shift.to_vec1()?,
    })
}

/// Row `r` of the output: `relu((h[idx[r]] - centre[r / k]) * scale + shift)`.
struct GroupAffineRelu {
    idx: Vec<u32>,
    k: usize,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl CustomOp2 for GroupAffineRelu {
    fn name(&self) -> &'static str {
        "lts-group-affine-relu"
    }

    fn cpu_fwd(
        &self,
        h: &CpuStorage,
        hl: &Layout,
        centre: &CpuStorage,
        cl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let c = hl.shape().dims2()?.1;
        if c != self.scale.len() {
            candle_core::bail!("{}: {c} channels, {} scales", self.name(), self.scale.len());
        }
        gather_centred(
            self.name(),
            (h, hl),
            (centre, cl),
            &self.idx,
            self.k,
            |ch, d| (d * self.scale[ch] + self.shift[ch]).max(0.0),
        )
    }
}

/// `relu((h[idx] - centre[g]) * scale + shift)` for the `k` members of every group `g`: the
/// gathered rows of `h` `[n, c]` (`idx` `[groups * k]`, u32), less their group's centre row of
/// `[groups, c]`, normalised and rectified (`scale`, `shift` `[c]`), as `[groups * k, c]`, on the
/// CPU, in one pass.
pub fn group_affine_relu(
    h: &Tensor,
    idx: &Tensor,
    centre: &Tensor,
    scale: &Tensor,
    shift: &Tensor,
) -> Result<Tensor> {
    let idx: Vec<u32> = idx.to_vec1()?;
    let k = idx.len() / centre.dim(0)?.max(1);
    h.contiguous()?.apply_op2(
        &centre.contiguous()?,
        GroupAffineRelu {
            idx,
            k,
            scale: scale.to_vec1()?,
            shift: shift.to_vec1()?,
        },
    )
}

/// The max over dimension 1 of `[groups, k, channels]`, as [`crate::ops::group_max`] gives it
/// (the first of equal maxima, a NaN never taken), without recording where each maximum was:
/// inference has no backward pass to send it to.
struct GroupMaxValues;

impl CustomOp1 for GroupMaxValues {
    fn name(&self) -> &'static str {
        "lts-group-max-values"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (g, k, c) = layout.shape().dims3()?;
        let data = f32_slice(self.name(), "the input", storage, layout)?;
        let mut out = vec![0f32; g * c];
        out.par_chunks_mut(c.max(1))
            .enumerate()
            .for_each(|(gi, o)| {
                let base = gi * k * c;
                o.copy_from_slice(&data[base..base + c]);
                for ki in 1..k {
                    let row = &data[base + ki * c..base + (ki + 1) * c];
                    for (o, &v) in o.iter_mut().zip(row) {
                        *o = if v > *o { v } else { *o };
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((g, c))))
    }
}

/// The max over the `k` members of every group of `x` `[groups, k, channels]`, on the CPU,
/// for inference (no gradient).
pub fn group_max_values(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GroupMaxValues)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn unfused(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
        x.broadcast_mul(scale)?.broadcast_add(shift)?.relu()
    }

    fn vector(v: &[f32]) -> Result<Tensor> {
        Tensor::from_slice(v, v.len(), &Device::Cpu)
    }

    #[test]
    fn affine_relu_equals_the_tensor_operations() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1000, 7), &dev)?;
        let scale = vector(&[0.5, -1.0, 2.0, 0.0, 1.5, 0.25, -0.75])?;
        let shift = vector(&[0.1, 0.2, -0.3, 0.4, 0.0, -1.0, 0.5])?;
        let a: Vec<f32> = affine_relu(&x, &scale, &shift)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = unfused(&x, &scale, &shift)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        // A transposed (non-contiguous) input is read as laid out.
        let t = Tensor::randn(0f32, 1.0, (7, 300), &dev)?.t()?;
        let a: Vec<f32> = affine_relu(&t, &scale, &shift)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = unfused(&t, &scale, &shift)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        let (s3, b3) = (scale.narrow(0, 0, 3)?, shift.narrow(0, 0, 3)?);
        assert!(affine_relu(&x, &s3, &b3).is_err());
        Ok(())
    }

    #[test]
    fn group_affine_relu_equals_gather_subtract_and_normalise() -> Result<()> {
        let dev = Device::Cpu;
        let (n, c, groups, k) = (50, 5, 6, 4);
        let h = Tensor::randn(0f32, 1.0, (n, c), &dev)?;
        let centre = Tensor::randn(0f32, 1.0, (groups, c), &dev)?;
        let idx: Vec<u32> = (0..groups * k).map(|i| ((i * 17 + 3) % n) as u32).collect();
        let idx = Tensor::from_vec(idx, groups * k, &dev)?;
        let scale = vector(&[1.0, 0.5, -2.0, 0.3, 1.1])?;
        let shift = vector(&[0.0, 0.1, 0.2, -0.4, 0.6])?;
        let got: Vec<f32> = group_affine_relu(&h, &idx, &centre, &scale, &shift)?
            .flatten_all()?
            .to_vec1()?;
        let g = h
            .index_select(&idx, 0)?
            .reshape((groups, k, c))?
            .broadcast_sub(&centre.unsqueeze(1)?)?
            .reshape((groups * k, c))?;
        let want: Vec<f32> = unfused(&g, &scale, &shift)?.flatten_all()?.to_vec1()?;
        assert_eq!(got, want);
        let bad = Tensor::from_vec(vec![n as u32; groups * k], groups * k, &dev)?;
        assert!(group_affine_relu(&h, &bad, &centre, &scale, &shift).is_err());
        Ok(())
    }

    #[test]
    fn group_max_values_equal_the_training_max() -> Result<()> {
        let dev = Device::Cpu;
        // Rounded to halves: many equal maxima; and a relu's zeros.
        let x = (Tensor::randn(0f32, 1.0, (40, 6, 9), &dev)? * 2.0)?
            .round()?
            .relu()?;
        let a: Vec<f32> = group_max_values(&x)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = crate::ops::group_max(&x)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        let c: Vec<f32> = x.max(1)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, c);
        Ok(())
    }
}
