//! A fused operation for inference on the CPU, where batch norm uses its running statistics and
//! so is a per-channel scale and shift: `relu(x * scale + shift)` in one parallel pass instead
//! of three tensor operations (each a pass over memory and an allocation), for the layers that
//! run as tensor operations (the coarse levels' feature propagation). It has no backward pass:
//! training takes the differentiable path ([`crate::layers::BatchNorm::forward_relu`] with
//! `train`). The set-abstraction layers and the last feature propagation run folded
//! ([`crate::folded`]).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use crate::ops::f32_slice;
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
}
