//! Preparation of a session's map before labelling: ground filtering, outlier removal, normals,
//! and registration of every session to the site's reference session.
//!
//! - [`csf`]: Cloth Simulation Filter (Zhang et al. 2016), a ground / off-ground flag per point.
//! - [`ground`]: CSF followed by an upright-surface check: the ground flag lts stores.
//! - [`sor`]: statistical outlier removal (mean distance to the k nearest neighbours).
//! - [`level`]: the ground's vertical in a frame whose z is not up, and the levelling.
//! - [`normals`]: PCA normals over k nearest neighbours or a radius, consistently oriented.
//! - [`icp`]: coarse-to-fine point-to-plane ICP (and GICP) on SE(3), a global yaw + translation
//!   search for sessions that start far apart, and [`icp::register_with_fallback`].
//! - [`synth`]: small deterministic synthetic scenes (tests, benchmarks).
//!
//! Every function takes `&[[f32; 3]]` in a local metric frame (see [`lts_core::LocalFrame`]) and
//! its own parameter struct (serde, with the defaults in its `Default`). Work is parallel with
//! rayon (the current pool). Inputs that cannot be processed give a [`PrepError`]; nothing panics.

pub mod csf;
pub mod derived;
mod error;
mod grid_knn;
pub mod ground;
pub mod icp;
mod knn;
pub mod level;
pub mod normals;
pub mod shard;
pub mod sor;
pub mod stage;
pub mod synth;
mod voxel;

pub use error::PrepError;

/// Result of this crate.
pub type Result<T, E = PrepError> = std::result::Result<T, E>;

/// The index of the first point with a non-finite coordinate, if any.
pub(crate) fn check_finite(points: &[[f32; 3]]) -> Result<()> {
    match points
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()))
    {
        Some(index) => Err(PrepError::NonFinite { index }),
        None => Ok(()),
    }
}
