//! Types shared by every lts stage.
//!
//! - [`ids`]: validated site and session identifiers (they become paths and partition values).
//! - [`pose`]: rigid transforms named by their frames (`world_from_sensor`), interpolation in time.
//! - [`points`]: [`PointSet`], a set of points with named scalar fields, as read from a file, and
//!   [`Scan`], one sensor sweep with its timestamp and frame.
//! - [`spatial`]: bounding boxes, Morton codes and a local frame that keeps f32 coordinates exact
//!   to the millimetre far from the origin.
//! - [`atomic`]: the one I/O helper, writing a file under a temporary name, fsync, rename.
//!
//! Nothing here knows about files formats, the lake or any stage.

pub mod atomic;
pub mod ids;
pub mod points;
pub mod pose;
pub mod spatial;
pub mod testdata;

pub use ids::{IdError, JobId, ModelId, SessionId, SiteId};
pub use points::{
    LabelMap, PointSet, PredictionMap, PreparedMap, ScalarField, ScalarKind, Scan, SessionMap,
};
pub use pose::{Pose, PoseTrack, StampedPose};
pub use spatial::{Aabb, LocalFrame};
