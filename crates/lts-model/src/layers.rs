//! Building blocks: dense layers over rows, batch normalisation written with differentiable
//! primitives (Candle's fused norms have no backward), and shared MLPs.

use candle_core::{Tensor, Var};

use crate::error::Result;
use crate::params::ParamStore;

/// `y = x W^T (+ b)` over rows of a `[rows, in]` tensor.
#[derive(Debug, Clone)]
pub struct Dense {
    w: Var,
    b: Option<Var>,
}

impl Dense {
    /// A dense layer initialised like PyTorch's `Linear` (uniform in +-1/sqrt(in)).
    pub fn new(
        ps: &mut ParamStore,
        name: &str,
        input: usize,
        output: usize,
        bias: bool,
    ) -> Result<Self> {
        let bound = 1.0 / (input.max(1) as f64).sqrt();
        let w = ps.uniform(format!("{name}.weight"), &[output, input], bound)?;
        let b = if bias {
            Some(ps.uniform(format!("{name}.bias"), &[output], bound)?)
        } else {
            None
        };
        Ok(Dense { w, b })
    }

    /// The weight, `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        self.w.as_tensor()
    }

    /// The bias, `[out]`, where the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.b.as_ref().map(|b| b.as_tensor())
    }

    /// Applies the layer to `[rows, in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.matmul(&self.w.as_tensor().t()?)?;
        Ok(match &self.b {
            Some(b) => y.broadcast_add(b.as_tensor())?,
            None => y,
        })
    }
}

/// Batch normalisation over the rows of `[rows, channels]`, with running statistics for
/// inference (momentum 0.1, eps 1e-5, as in PyTorch).
#[derive(Debug, Clone)]
pub struct BatchNorm {
    gamma: Var,
    beta: Var,
    running_mean: Var,
    running_var: Var,
}

const BN_MOMENTUM: f64 = 0.1;
const BN_EPS: f64 = 1e-5;

impl BatchNorm {
    /// A batch norm over `channels`.
    pub fn new(ps: &mut ParamStore, name: &str, channels: usize) -> Result<Self> {
        Ok(BatchNorm {
            gamma: ps.constant(format!("{name}.gamma"), &[channels], 1.0)?,
            beta: ps.constant(format!("{name}.beta"), &[channels], 0.0)?,
            running_mean: ps.buffer(format!("{name}.running_mean"), &[channels], 0.0)?,
            running_var: ps.buffer(format!("{name}.running_var"), &[channels], 1.0)?,
        })
    }

    /// `relu(forward(x, train))`; on the CPU one fused operation in training mode
    /// ([`crate::bn_relu`]), and a per-channel scale and shift in inference mode.
    pub fn forward_relu(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train && x.device().is_cpu() {
            let rows = x.dim(0)?;
            let out = crate::bn_relu::bn_relu_train(
                x,
                self.gamma.as_tensor(),
                self.beta.as_tensor(),
                BN_EPS,
            )?;
            self.update_running(&out.mean, &out.var, rows)?;
            return Ok(out.y);
        }
        if train {
            return Ok(self.forward(x, true)?.relu()?);
        }
        let (scale, shift) = self.inference_affine()?;
        Ok(x.broadcast_mul(&scale)?.broadcast_add(&shift)?.relu()?)
    }

    /// Inference mode as a per-channel `(scale, shift)`: `x * scale + shift` normalises with
    /// the running statistics.
    pub fn inference_affine(&self) -> Result<(Tensor, Tensor)> {
        let scale = self
            .gamma
            .as_tensor()
            .div(&(self.running_var.as_tensor() + BN_EPS)?.sqrt()?)?;
        let shift = (self.beta.as_tensor() - (self.running_mean.as_tensor() * &scale)?)?;
        Ok((scale, shift))
    }

    /// Moves the running statistics towards a batch's mean and biased variance over `rows`.
    fn update_running(&self, mean: &Tensor, var: &Tensor, rows: usize) -> Result<()> {
        let unbiased = (var.detach() * (rows as f64 / (rows.max(2) - 1) as f64))?;
        let rm = ((self.running_mean.as_tensor() * (1.0 - BN_MOMENTUM))?
            + (mean.detach() * BN_MOMENTUM)?)?;
        let rv =
            ((self.running_var.as_tensor() * (1.0 - BN_MOMENTUM))? + (unbiased * BN_MOMENTUM)?)?;
        self.running_mean.set(&rm)?;
        self.running_var.set(&rv)?;
        Ok(())
    }

    /// Normalises with the batch's statistics (and updates the running ones) when `train`,
    /// with the running statistics otherwise.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (mean, var) = if train {
            let rows = x.dim(0)?;
            let mean = x.mean_keepdim(0)?;
            let centred = x.broadcast_sub(&mean)?;
            let var = centred.sqr()?.mean_keepdim(0)?;
            self.update_running(&mean.squeeze(0)?, &var.squeeze(0)?, rows)?;
            let y = centred.broadcast_div(&(var + BN_EPS)?.sqrt()?)?;
            return Ok(y
                .broadcast_mul(self.gamma.as_tensor())?
                .broadcast_add(self.beta.as_tensor())?);
        } else {
            (
                self.running_mean.as_tensor().unsqueeze(0)?,
                self.running_var.as_tensor().unsqueeze(0)?,
            )
        };
        let y = x
            .broadcast_sub(&mean)?
            .broadcast_div(&(var + BN_EPS)?.sqrt()?)?;
        Ok(y.broadcast_mul(self.gamma.as_tensor())?
            .broadcast_add(self.beta.as_tensor())?)
    }
}

/// Dense (no bias), batch norm, ReLU.
#[derive(Debug, Clone)]
pub struct DenseBnRelu {
    /// The dense layer.
    pub dense: Dense,
    bn: BatchNorm,
}

impl DenseBnRelu {
    /// A block from `input` to `output` channels.
    pub fn new(ps: &mut ParamStore, name: &str, input: usize, output: usize) -> Result<Self> {
        Ok(DenseBnRelu {
            dense: Dense::new(ps, &format!("{name}.dense"), input, output, false)?,
            bn: BatchNorm::new(ps, &format!("{name}.bn"), output)?,
        })
    }

    /// The block's batch norm.
    pub fn bn(&self) -> &BatchNorm {
        &self.bn
    }

    /// Batch norm and ReLU of an already computed pre-activation `[rows, out]`.
    pub fn activate(&self, pre: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu(pre, train)
    }

    /// The whole block on `[rows, in]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.activate(&self.dense.forward(x)?, train)
    }
}
