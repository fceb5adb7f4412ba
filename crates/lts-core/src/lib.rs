//! Types shared by every lts stage.
//!
//! - [`ids`]: validated site and session identifiers (they become paths and partition values).
//! - [`pose`]: rigid transforms named by their frames (`world_from_sensor`), interpolation in time.
//! - [`points`]: [`PointSet`], a set of points with named scalar fields, as read from a file, and
//!   [`Scan`], one sensor sweep with its timestamp and frame.
//! - [`spatial`]: bounding boxes (f64 and f32), squared distances, Morton codes and a local frame
//!   that keeps f32 coordinates exact to the millimetre far from the origin.
//! - [`voxel`]: voxel keys and per-voxel centroids (downsampling), with the rounding named.
//! - [`density`]: a cloud's point spacing and extent, what data-dependent parameters follow.
//! - [`kdtree`]: a k-d tree of f32 or f64 points (nearest, k nearest, within a radius).
//! - [`rng`]: the deterministic random generators (SplitMix64, xorshift64*) and seed hashing.
//! - [`progress`]: the one progress interface stages report through and front ends draw.
//! - [`atomic`]: the one I/O helper, writing a file under a temporary name, fsync, rename.
//!
//! Nothing here knows about files formats, the lake or any stage.

pub mod atomic;
pub mod density;
pub mod ids;
pub mod kdtree;
pub mod points;
pub mod pose;
pub mod progress;
pub mod rng;
pub mod spatial;
pub mod testdata;
pub mod voxel;

pub use ids::{IdError, JobId, ModelId, SessionId, SiteId};
pub use kdtree::{KdTree, KdTreeError};
pub use points::{
    LabelMap, LongTermMap, MapLayer, PointSet, PredictionMap, PreparedMap, ScalarField, ScalarKind,
    Scan, SessionMap,
};
pub use pose::{Pose, PoseTrack, StampedPose};
pub use progress::{NoProgress, Progress, Unit};
pub use spatial::{Aabb, Aabb32, LocalFrame, dist2};
