//! Optimisers over named parameters, with their state saved for resuming: SGD with momentum
//! (the paper's; Candle's SGD has none) and AdamW.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::config::OptimizerKind;
use crate::error::Result;

/// Hyper-parameters of an optimiser.
#[derive(Debug, Clone, Copy)]
pub struct OptimizerParams {
    /// Which update rule.
    pub kind: OptimizerKind,
    /// Learning rate.
    pub lr: f64,
    /// SGD momentum (AdamW's beta1 is 0.9, beta2 0.999, eps 1e-8).
    pub momentum: f64,
    /// Weight decay (L2 added to the gradient for SGD, decoupled for AdamW).
    pub weight_decay: f64,
}

/// An optimiser holding its parameters and per-parameter state.
pub struct Optimizer {
    params: OptimizerParams,
    vars: Vec<(String, Var)>,
    /// SGD velocity or AdamW first moment, per parameter.
    first: Vec<Option<Tensor>>,
    /// AdamW second moment.
    second: Vec<Option<Tensor>>,
    steps: u64,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

impl Optimizer {
    /// An optimiser over `vars`.
    pub fn new(vars: Vec<(String, Var)>, params: OptimizerParams) -> Self {
        let n = vars.len();
        Optimizer {
            params,
            vars,
            first: vec![None; n],
            second: vec![None; n],
            steps: 0,
        }
    }

    /// The current learning rate.
    pub fn lr(&self) -> f64 {
        self.params.lr
    }

    /// Changes the learning rate (decay schedules).
    pub fn set_lr(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update from the gradients of a backward pass; parameters without a gradient are left
    /// alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.steps += 1;
        let p = self.params;
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // The update is computed off the graph: a parameter is a variable, so anything
            // computed from it records the operation and holds its inputs. A velocity derived
            // from `theta` would keep the previous velocity alive, and with it every earlier
            // step's gradients, one parameter-sized chain link per step (SGD with weight decay
            // grew training's memory by about 0.4 GB an epoch with `paper`).
            let theta = &var.as_tensor().detach();
            let g = &g.detach();
            match p.kind {
                OptimizerKind::Sgd => {
                    let g = if p.weight_decay > 0.0 {
                        (g + (theta * p.weight_decay)?)?
                    } else {
                        g.clone()
                    };
                    let v = match &self.first[i] {
                        Some(v) => ((v * p.momentum)? + g)?,
                        None => g,
                    };
                    var.set(&(theta - (&v * p.lr)?)?)?;
                    self.first[i] = Some(v);
                }
                OptimizerKind::Adamw => {
                    let t = self.steps as i32;
                    let decayed = (theta * (1.0 - p.lr * p.weight_decay))?;
                    let m = match &self.first[i] {
                        Some(m) => ((m * BETA1)? + (g * (1.0 - BETA1))?)?,
                        None => (g * (1.0 - BETA1))?,
                    };
                    let v = match &self.second[i] {
                        Some(v) => ((v * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?,
                        None => (g.sqr()? * (1.0 - BETA2))?,
                    };
                    let mh = (&m / (1.0 - BETA1.powi(t)))?;
                    let vh = (&v / (1.0 - BETA2.powi(t)))?;
                    let upd = (mh / (vh.sqrt()? + ADAM_EPS)?)?;
                    var.set(&(decayed - (upd * p.lr)?)?)?;
                    self.first[i] = Some(m);
                    self.second[i] = Some(v);
                }
            }
        }
        Ok(())
    }

    /// The state as named tensors (for a checkpoint), with the step count beside it.
    pub fn state(&self) -> (HashMap<String, Tensor>, u64) {
        let mut map = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            if let Some(t) = &self.first[i] {
                map.insert(format!("first.{name}"), t.clone());
            }
            if let Some(t) = &self.second[i] {
                map.insert(format!("second.{name}"), t.clone());
            }
        }
        (map, self.steps)
    }

    /// Restores a state written by [`Optimizer::state`].
    pub fn restore(&mut self, map: &HashMap<String, Tensor>, steps: u64) {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            self.first[i] = map.get(&format!("first.{name}")).cloned();
            self.second[i] = map.get(&format!("second.{name}")).cloned();
        }
        self.steps = steps;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Minimising (x - 3)^2 from x = 0 by hand: g = 2(x - 3); v = 0.9 v + g; x -= 0.1 v.
    #[test]
    fn sgd_momentum_matches_hand_computation() -> Result<()> {
        let x = Var::new(&[0f32], &Device::Cpu)?;
        let mut opt = Optimizer::new(
            vec![("x".into(), x.clone())],
            OptimizerParams {
                kind: OptimizerKind::Sgd,
                lr: 0.1,
                momentum: 0.9,
                weight_decay: 0.0,
            },
        );
        let (mut xs, mut v) = (0f64, 0f64);
        for _ in 0..5 {
            let loss = (x.as_tensor() - 3.0)?.sqr()?.sum_all()?;
            opt.step(&loss.backward()?)?;
            let g = 2.0 * (xs - 3.0);
            v = 0.9 * v + g;
            xs -= 0.1 * v;
            let got = x.as_tensor().to_vec1::<f32>()?[0] as f64;
            assert!((got - xs).abs() < 1e-5, "{got} vs {xs}");
        }
        Ok(())
    }

    /// With weight decay, x -= lr (v = m v + g + wd x); and the velocity kept between steps
    /// is off the graph. Computed from the parameter (a variable), it would hold the previous
    /// velocity and that step's gradient, so training's memory grew by one chain link per step.
    #[test]
    fn sgd_weight_decay_matches_hand_computation_and_keeps_no_graph() -> Result<()> {
        let x = Var::new(&[2f32, -1.0], &Device::Cpu)?;
        let mut opt = Optimizer::new(
            vec![("x".into(), x.clone())],
            OptimizerParams {
                kind: OptimizerKind::Sgd,
                lr: 0.05,
                momentum: 0.9,
                weight_decay: 0.1,
            },
        );
        let (mut xs, mut v) = ([2f64, -1.0], [0f64; 2]);
        for _ in 0..6 {
            let loss = (x.as_tensor() - 3.0)?.sqr()?.sum_all()?;
            opt.step(&loss.backward()?)?;
            for k in 0..2 {
                let g = 2.0 * (xs[k] - 3.0) + 0.1 * xs[k];
                v[k] = 0.9 * v[k] + g;
                xs[k] -= 0.05 * v[k];
            }
            let got = x.as_tensor().to_vec1::<f32>()?;
            for k in 0..2 {
                assert!((got[k] as f64 - xs[k]).abs() < 1e-5, "{got:?} vs {xs:?}");
            }
            let (state, _) = opt.state();
            assert!(
                state.values().all(|t| !t.track_op()),
                "the velocity records a graph"
            );
        }
        Ok(())
    }

    #[test]
    fn adamw_matches_hand_computation() -> Result<()> {
        let x = Var::new(&[1f32], &Device::Cpu)?;
        let mut opt = Optimizer::new(
            vec![("x".into(), x.clone())],
            OptimizerParams {
                kind: OptimizerKind::Adamw,
                lr: 0.01,
                momentum: 0.0,
                weight_decay: 0.1,
            },
        );
        let (mut xs, mut m, mut v) = (1f64, 0f64, 0f64);
        for t in 1..=4 {
            let loss = x.as_tensor().sqr()?.sum_all()?;
            opt.step(&loss.backward()?)?;
            let g = 2.0 * xs;
            xs *= 1.0 - 0.01 * 0.1;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            let mh = m / (1.0 - 0.9f64.powi(t));
            let vh = v / (1.0 - 0.999f64.powi(t));
            xs -= 0.01 * mh / (vh.sqrt() + 1e-8);
            let got = x.as_tensor().to_vec1::<f32>()?[0] as f64;
            assert!((got - xs).abs() < 1e-5, "{got} vs {xs}");
            let (state, _) = opt.state();
            assert!(
                state.values().all(|t| !t.track_op()),
                "the moments record a graph"
            );
        }
        Ok(())
    }
}
