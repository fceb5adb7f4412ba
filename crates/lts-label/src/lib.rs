//! Long-term stability labels for multi-session LiDAR archives (the LTS-NET labelling of
//! Hroob et al.).
//!
//! For every point p of a registered session k and every other session j that observed the
//! place of p: `d_j` = distance from p to the nearest point of j (capped at
//! [`LabelParams::max_distance_m`]); the label is `1 - exp(-lambda * max_j d_j)`.
//!
//! - [`nn`]: [`GridIndex`], an exact capped nearest-neighbour index (a brick grid walked from
//!   the previous answer), bit-identical to brute force in f32.
//! - [`coverage`]: [`Coverage`], the 2-D cells a session observed, optionally within sensor
//!   range of its trajectory.
//! - [`labels`]: [`label_all`], and the incremental [`add_session`], [`remove_session`],
//!   [`replace_session`], all equal to a full recompute bit for bit.
//! - [`decay`]: the decay `lambda` chosen from the reference session's point spacing.
//! - [`stage`]: the stage on the lake, run tile by tile ([`tiled`]) in bounded memory;
//!   [`shard`]: the same tiles as a sharded job.
//! - [`bench`]: synthetic sites, Morton sorting, NPY export and the SciPy `cKDTree` comparison.

pub mod bench;
pub mod coverage;
pub mod decay;
pub mod labels;
pub mod nn;
mod scan;
pub mod shard;
pub mod stage;
pub mod tiled;

#[cfg(test)]
mod testutil;

pub use bench::{morton_order, morton_sort, write_npy_bool, write_npy_f32};
pub use coverage::Coverage;
pub use labels::{
    LabelError, LabelParams, PreparedSession, SessionInput, SessionLabels, add_session,
    add_session_prepared, label_all, label_all_brute_force, label_all_prepared, label_value,
    remove_session, replace_session,
};
pub use nn::{GridIndex, brute_force_nearest, dist2};
