//! The long-term map of a site, kept as a table of the lake.
//!
//! - [`fuse`]: every session's scored points (labels, or a model's predictions) in the reference
//!   frame fused on a voxel grid, one session at a time, into a [`lts_core::LongTermMap`]: per
//!   voxel the sessions that observed it and its mean stability; the long-term stable layer and
//!   the latest state of everything else.
//! - [`stage`]: the map stage on the lake: reads the site's labels at one version, fuses the
//!   sessions in time order and replaces the site's map in one commit of the `maps` table
//!   (nothing when its inputs did not change).

pub mod fuse;
pub mod stage;

pub use fuse::{Fuser, MapError, MapParams};
pub use stage::{MapReport, MapSource, MapStageError, commit_params, map_site, rebuild_map};
