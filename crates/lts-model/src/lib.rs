//! LTS-NET in Candle: the PointNet++ regression network of Hroob et al. that learns long-term
//! stability from the lake's labels, the paper's binary classifier baseline, their training
//! (DenseWeight-weighted RMSE or class-weighted NLL, SGD with momentum or AdamW) and the tiled
//! inference that averages the predictions of overlapping submaps.
//!
//! Sampling and grouping ([`geometry`]) are computed in Rust on the coordinates and enter the
//! network as index tensors, so the same network runs wherever Candle runs.

pub mod bench;
pub mod bn_relu;
pub mod config;
pub mod data;
pub mod dataset;
pub mod error;
mod folded;
pub mod geometry;
pub mod layers;
pub mod loss;
mod matmul;
pub mod model_dir;
pub mod network;
pub mod ops;
pub mod optim;
pub mod params;
pub mod predict;
pub mod synthetic;
pub mod train;

/// Where the networks run (Candle's device: the CPU, or a CUDA GPU with the `cuda` feature).
pub use candle_core::Device;
pub use config::ModelConfig;
pub use error::{ModelError, Result};
pub use network::{ModelKind, PointNet2};

/// The first CUDA GPU, or why it cannot be had (here: no GPU could be opened).
#[cfg(feature = "cuda")]
pub fn cuda_device() -> std::result::Result<candle_core::Device, String> {
    candle_core::Device::new_cuda(0).map_err(|e| format!("no CUDA device could be opened: {e}"))
}

/// The first CUDA GPU, or why it cannot be had (here: this build has no CUDA backend).
#[cfg(not(feature = "cuda"))]
pub fn cuda_device() -> std::result::Result<candle_core::Device, String> {
    Err(
        "this lts was built without the `cuda` feature (build it with --features \
         lts-model/cuda, which needs nvcc: pipelines/gpu-bench.sh)"
            .to_owned(),
    )
}

/// The device to run on: the first CUDA GPU when built with the `cuda` feature and one is
/// present, else the CPU.
pub fn device() -> candle_core::Device {
    #[cfg(feature = "cuda")]
    if let Ok(d) = candle_core::Device::new_cuda(0) {
        return d;
    }
    candle_core::Device::Cpu
}
