//! Fused operations for inference on the CPU, where batch norm uses its running statistics and
//! so is a per-channel scale and shift: `relu(x * scale + shift)` in one parallel pass instead
//! of three tensor operations (each a pass over memory and an allocation), and the same applied
//! to a set-abstraction layer's gathered pre-activations, `relu((h[idx] - c[group]) * scale +
//! shift)`, without materialising the gather. They have no backward pass: training takes the
//! differentiable path ([`crate::layers::BatchNorm::forward_relu`] with `train`).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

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
        let x = f32_slice(self.name(), storage, layout)?;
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

/// `relu(x * scale + shift)` per channel of `[rows, channels]`, on the CPU, in one pass.
pub fn affine_relu(x: &Tensor, scale: &[f32], shift: &[f32]) -> Result<Tensor> {
    x.contiguous()?.apply_op1(AffineRelu {
        scale: scale.to_vec(),
        shift: shift.to_vec(),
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
        let (n, c) = hl.shape().dims2()?;
        let (groups, cc) = cl.shape().dims2()?;
        if cc != c || c != self.scale.len() || self.idx.len() != groups * self.k {
            candle_core::bail!(
                "lts-group-affine-relu: [{n}, {c}] gathered by {} indices into {groups} groups of {} with [{groups}, {cc}] centres",
                self.idx.len(),
                self.k
            );
        }
        if let Some(&bad) = self.idx.iter().find(|&&i| i as usize >= n) {
            candle_core::bail!("lts-group-affine-relu: index {bad} of {n} rows");
        }
        let h = f32_slice(self.name(), h, hl)?;
        let centre = f32_slice(self.name(), centre, cl)?;
        let rows = self.idx.len();
        let mut out = vec![0f32; rows * c];
        let k = self.k.max(1);
        out.par_chunks_mut(k * c.max(1))
            .enumerate()
            .for_each(|(g, o)| {
                let cen = &centre[g * c..(g + 1) * c];
                for (j, orow) in o.chunks_exact_mut(c).enumerate() {
                    let i = self.idx[g * k + j] as usize;
                    let hrow = &h[i * c..(i + 1) * c];
                    for ch in 0..c {
                        orow[ch] =
                            ((hrow[ch] - cen[ch]) * self.scale[ch] + self.shift[ch]).max(0.0);
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rows, c))))
    }
}

/// `relu((h[idx] - centre[g]) * scale + shift)` for the `k` members of every group `g`: the
/// gathered rows of `h` `[n, c]`, less their group's centre row of `[groups, c]`, normalised
/// and rectified, as `[groups * k, c]`, on the CPU, in one pass.
pub fn group_affine_relu(
    h: &Tensor,
    idx: &[u32],
    centre: &Tensor,
    scale: &[f32],
    shift: &[f32],
) -> Result<Tensor> {
    let groups = centre.dim(0)?;
    let k = idx.len() / groups.max(1);
    h.contiguous()?.apply_op2(
        &centre.contiguous()?,
        GroupAffineRelu {
            idx: idx.to_vec(),
            k,
            scale: scale.to_vec(),
            shift: shift.to_vec(),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn unfused(x: &Tensor, scale: &[f32], shift: &[f32]) -> Result<Tensor> {
        let dev = x.device();
        let s = Tensor::from_slice(scale, scale.len(), dev)?;
        let b = Tensor::from_slice(shift, shift.len(), dev)?;
        x.broadcast_mul(&s)?.broadcast_add(&b)?.relu()
    }

    #[test]
    fn affine_relu_equals_the_tensor_operations() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1000, 7), &dev)?;
        let scale = [0.5, -1.0, 2.0, 0.0, 1.5, 0.25, -0.75];
        let shift = [0.1, 0.2, -0.3, 0.4, 0.0, -1.0, 0.5];
        let a: Vec<f32> = affine_relu(&x, &scale, &shift)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = unfused(&x, &scale, &shift)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        // A transposed (non-contiguous) input is read as laid out.
        let t = Tensor::randn(0f32, 1.0, (7, 300), &dev)?.t()?;
        let a: Vec<f32> = affine_relu(&t, &scale, &shift)?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = unfused(&t, &scale, &shift)?.flatten_all()?.to_vec1()?;
        assert_eq!(a, b);
        assert!(affine_relu(&x, &scale[..3], &shift[..3]).is_err());
        Ok(())
    }

    #[test]
    fn group_affine_relu_equals_gather_subtract_and_normalise() -> Result<()> {
        let dev = Device::Cpu;
        let (n, c, groups, k) = (50, 5, 6, 4);
        let h = Tensor::randn(0f32, 1.0, (n, c), &dev)?;
        let centre = Tensor::randn(0f32, 1.0, (groups, c), &dev)?;
        let idx: Vec<u32> = (0..groups * k).map(|i| ((i * 17 + 3) % n) as u32).collect();
        let scale = [1.0, 0.5, -2.0, 0.3, 1.1];
        let shift = [0.0, 0.1, 0.2, -0.4, 0.6];
        let got: Vec<f32> = group_affine_relu(&h, &idx, &centre, &scale, &shift)?
            .flatten_all()?
            .to_vec1()?;
        let g = h
            .index_select(&Tensor::from_slice(&idx, idx.len(), &dev)?, 0)?
            .reshape((groups, k, c))?
            .broadcast_sub(&centre.unsqueeze(1)?)?
            .reshape((groups * k, c))?;
        let want: Vec<f32> = unfused(&g, &scale, &shift)?.flatten_all()?.to_vec1()?;
        assert_eq!(got, want);
        let bad = vec![n as u32; groups * k];
        assert!(group_affine_relu(&h, &bad, &centre, &scale, &shift).is_err());
        Ok(())
    }
}
