//! The network's parameters: named variables with a deterministic initialisation, saved to and
//! loaded from safetensors.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{ModelError, Result};

/// The deterministic generator of initialisation and sampling: lts-core's xorshift64*, seeded
/// by [`Xorshift64Star::new`](lts_core::rng::Xorshift64Star::new).
pub use lts_core::rng::Xorshift64Star as Rng;

/// Named parameters (trainable) and buffers (batch-norm running statistics, not trained).
#[derive(Debug)]
pub struct ParamStore {
    device: Device,
    rng: Rng,
    vars: Vec<(String, Var, bool)>,
}

impl ParamStore {
    /// An empty store whose initial values come from `seed`.
    pub fn new(device: &Device, seed: u64) -> Self {
        ParamStore {
            device: device.clone(),
            rng: Rng::new(seed),
            vars: Vec::new(),
        }
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    fn add(
        &mut self,
        name: String,
        values: Vec<f32>,
        shape: &[usize],
        trainable: bool,
    ) -> Result<Var> {
        if self.vars.iter().any(|(n, _, _)| *n == name) {
            return Err(ModelError::Data(format!("parameter {name} defined twice")));
        }
        let v = Var::from_tensor(&Tensor::from_vec(values, shape, &self.device)?)?;
        self.vars.push((name, v.clone(), trainable));
        Ok(v)
    }

    /// A trainable parameter drawn uniformly from [-bound, bound].
    pub fn uniform(&mut self, name: String, shape: &[usize], bound: f64) -> Result<Var> {
        let n: usize = shape.iter().product();
        let vals = (0..n)
            .map(|_| ((self.rng.uniform() * 2.0 - 1.0) * bound) as f32)
            .collect();
        self.add(name, vals, shape, true)
    }

    /// A trainable parameter filled with `value`.
    pub fn constant(&mut self, name: String, shape: &[usize], value: f32) -> Result<Var> {
        let n: usize = shape.iter().product();
        self.add(name, vec![value; n], shape, true)
    }

    /// A buffer (saved, never trained) filled with `value`.
    pub fn buffer(&mut self, name: String, shape: &[usize], value: f32) -> Result<Var> {
        let n: usize = shape.iter().product();
        self.add(name, vec![value; n], shape, false)
    }

    /// The trainable parameters with their names.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.vars
            .iter()
            .filter(|(_, _, t)| *t)
            .map(|(n, v, _)| (n.clone(), v.clone()))
            .collect()
    }

    /// Number of trainable scalars.
    pub fn count(&self) -> usize {
        self.trainable().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Every tensor by name (parameters and buffers), for saving.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(n, v, _)| (n.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Writes every tensor to a safetensors file (atomically: temporary name, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        save_tensors(&self.tensors(), path)
    }

    /// Loads every tensor from a safetensors file; names and shapes must match exactly.
    pub fn load(&self, path: &Path) -> Result<()> {
        let bad = |message: String| ModelError::ModelDir {
            path: path.display().to_string(),
            message,
        };
        let map = candle_core::safetensors::load(path, &self.device)
            .map_err(|e| bad(format!("cannot read the weights: {e}")))?;
        if map.len() != self.vars.len() {
            return Err(bad(format!(
                "{} tensors in the file, the network has {}",
                map.len(),
                self.vars.len()
            )));
        }
        for (name, var, _) in &self.vars {
            let t = map
                .get(name)
                .ok_or_else(|| bad(format!("tensor {name} missing")))?;
            if t.dims() != var.dims() {
                return Err(bad(format!(
                    "tensor {name} has shape {:?}, the network expects {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(&t.to_dtype(DType::F32)?)?;
        }
        Ok(())
    }
}

/// Writes named tensors to a safetensors file atomically.
pub fn save_tensors(map: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let io = |e: std::io::Error| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    };
    if let Err(e) = candle_core::safetensors::save(map, &tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.into());
    }
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    lts_core::atomic::sync_dir(&dir).map_err(io)
}
