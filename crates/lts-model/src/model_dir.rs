//! A model folder: the best weights, the configuration, what the model is and how it was
//! trained, the training log, and the state to resume from. Every file is written atomically.

use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::config::{InferConfig, ModelConfig, Scoring};
use crate::data::MapInput;
use crate::error::{ModelError, Result};
use crate::network::{ModelKind, PointNet2};
use crate::params::ParamStore;

/// The model's best weights.
pub const WEIGHTS: &str = "weights.safetensors";
/// The configuration the network was built from.
pub const CONFIG: &str = "config.json";
/// What the model is: [`ModelInfo`].
pub const INFO: &str = "model.json";
/// One JSON line per epoch.
pub const LOG: &str = "train_log.jsonl";
/// Where training stands (resume): [`TrainState`], written after the checkpoint it points at.
pub const STATE: &str = "state.json";

/// The checkpoint of epoch `epoch` (resume): its weights and the optimiser's state after it.
/// Each epoch writes new names, so a training killed while checkpointing leaves the checkpoint
/// that [`STATE`] names intact; older ones are removed once the state moves past them.
pub fn checkpoint_files(epoch: usize) -> [String; 2] {
    [
        format!("last-e{epoch:04}.safetensors"),
        format!("optimizer-e{epoch:04}.safetensors"),
    ]
}

/// Whether `name` is a checkpoint file of some epoch (see [`checkpoint_files`]).
pub fn is_checkpoint_file(name: &str) -> bool {
    (name.starts_with("last-e") || name.starts_with("optimizer-e"))
        && name.ends_with(".safetensors")
}

/// Metrics of one epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Epoch number, from 1.
    pub epoch: usize,
    /// Mean training loss.
    pub loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Training throughput.
    pub submaps_per_s: f64,
    /// Validation ROC AUC of the scores against the binarised labels, when validated.
    pub val_auc: Option<f64>,
    /// Validation RMSE of the scores against the labels, when validated.
    pub val_rmse: Option<f64>,
    /// Seconds the epoch took.
    pub seconds: f64,
}

impl EpochRecord {
    /// The epoch as one line for the user: loss, learning rate, throughput, time and the
    /// validation figures when there are some.
    pub fn summary_line(&self) -> String {
        let val = match (self.val_auc, self.val_rmse) {
            (Some(a), Some(e)) => format!(", validation AUC {a:.4} RMSE {e:.4}"),
            _ => String::new(),
        };
        format!(
            "epoch {}: loss {:.4}, lr {:.2e}, {:.2} submaps/s, {:.1} s{val}",
            self.epoch, self.loss, self.lr, self.submaps_per_s, self.seconds
        )
    }
}

/// Where an interrupted training stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs completed.
    pub epochs_done: usize,
    /// Optimiser steps taken.
    pub steps: u64,
    /// The best epoch so far and its selection metric (higher is better).
    pub best: Option<(usize, f64)>,
    /// Every epoch so far.
    pub history: Vec<EpochRecord>,
}

/// What a trained model is, stored as `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Regression (LTS-NET) or the classifier baseline.
    pub kind: ModelKind,
    /// The G-mean-optimal threshold of the scores on the training data (against the labels
    /// binarised at `label_threshold`).
    pub threshold: f64,
    /// Labels at or above this counted as dynamic.
    pub label_threshold: f32,
    /// The maps trained on (site/session).
    pub trained_on: Vec<String>,
    /// The maps validated on.
    pub validated_on: Vec<String>,
    /// Epochs trained.
    pub epochs: usize,
    /// The epoch whose weights were kept.
    pub best_epoch: usize,
    /// Trainable scalars.
    pub parameters: usize,
    /// ROC AUC of the kept weights on the training data (None when the labels are all one class).
    pub train_auc: Option<f64>,
    /// RMSE of the kept weights' scores against the training labels.
    pub train_rmse: Option<f64>,
    /// Seconds of training.
    pub train_seconds: f64,
    /// When training finished (RFC 3339).
    pub created_at: String,
    /// lts version that trained it.
    pub lts_version: String,
}

/// Writes `value` as pretty JSON to `dir/name`, atomically.
pub fn write_json<T: Serialize>(dir: &Path, name: &str, value: &T) -> Result<()> {
    let path = dir.join(name);
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| ModelError::Data(format!("{}: {e}", path.display())))?;
    lts_core::atomic::write_bytes_atomic(&path, text.as_bytes()).map_err(|e| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    })
}

/// Reads JSON from `dir/name`.
pub fn read_json<T: for<'de> Deserialize<'de>>(dir: &Path, name: &str) -> Result<T> {
    let path = dir.join(name);
    let text = std::fs::read_to_string(&path).map_err(|e| ModelError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    serde_json::from_str(&text).map_err(|e| ModelError::ModelDir {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// A trained model loaded from its folder, ready to score maps.
pub struct TrainedModel {
    /// The folder.
    pub dir: PathBuf,
    /// Its configuration.
    pub config: ModelConfig,
    /// What it is.
    pub info: ModelInfo,
    /// The network with the best weights.
    pub net: PointNet2,
    /// The device it runs on.
    pub device: Device,
    _params: ParamStore,
}

impl TrainedModel {
    /// Loads `dir` (config, info, weights) onto `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        if !dir.join(WEIGHTS).is_file() {
            return Err(ModelError::ModelDir {
                path: dir.display().to_string(),
                message: format!(
                    "no {WEIGHTS}: not a trained model folder (train one with `lts train`)"
                ),
            });
        }
        let config: ModelConfig = read_json(dir, CONFIG)?;
        config.validate().map_err(|m| ModelError::Config {
            path: dir.join(CONFIG).display().to_string(),
            message: m,
        })?;
        let info: ModelInfo = read_json(dir, INFO)?;
        let mut ps = ParamStore::new(device, 0);
        let net = PointNet2::new(&mut ps, &config, info.kind)?;
        ps.load(&dir.join(WEIGHTS))?;
        Ok(TrainedModel {
            dir: dir.to_path_buf(),
            config,
            info,
            net,
            device: device.clone(),
            _params: ps,
        })
    }

    /// How a prediction scores: the configuration's inference settings with `rotations` (the
    /// passes) and `scoring` in their place where given.
    pub fn infer(&self, rotations: Option<usize>, scoring: Option<Scoring>) -> InferConfig {
        InferConfig {
            rotations: rotations.unwrap_or(self.config.infer.rotations),
            scoring: scoring.unwrap_or(self.config.infer.scoring),
        }
    }

    /// Scores every point of `map` (see [`crate::predict::predict_map`]) as `infer` says
    /// (see [`TrainedModel::infer`]).
    pub fn predict(
        &self,
        map: &MapInput,
        batch_size: usize,
        infer: &InferConfig,
        progress: &dyn lts_core::Progress,
    ) -> Result<(Vec<f32>, Vec<u32>)> {
        crate::predict::predict_map(
            &self.net,
            &self.config,
            map,
            batch_size,
            infer,
            &self.device,
            progress,
        )
    }
}
