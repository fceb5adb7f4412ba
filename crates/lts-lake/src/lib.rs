//! The lts lake: Delta Lake tables addressed by one URL.
//!
//! A lake is a folder (or, with the `s3` feature, an S3 prefix) holding one Delta table per kind of
//! data, each partitioned by site and session in hive-style folders:
//!
//! ```text
//! LAKE/points/site=S/session=ID/part-*.zstd.parquet   raw points, never rewritten
//! LAKE/poses/site=S/session=ID/part-*.parquet        one pose per scan
//! LAKE/sessions/site=S/part-*.parquet                 the catalog, one row per session
//! LAKE/maps/site=S/part-*.parquet                     the long-term map, one row per voxel
//! ```
//!
//! [`Lake`] is the only entry point. Its API is synchronous: the async delta-rs calls run on one
//! small tokio runtime owned by the lake, so the stages stay plain rayon code. Every change is a
//! Delta commit; an ingest commits the points, then the poses, then the catalog row, so a session
//! exists only once all its data is in (see [`Lake::commit_session`]). Commits that lose a race
//! against another writer are rebuilt on the new snapshot and retried; writers of one site are
//! serialised by a lock the kernel releases when its holder dies ([`lock`]; on object storage a
//! lease object, see `lease.rs`).
//!
//! The schemas are in [`schema`] and, for people, in `schemas/*.json`.

pub mod checksum;
mod chunks;
mod derived;
mod error;
mod files;
pub mod hash;
mod history;
pub mod jobs;
mod lake;
mod lease;
pub mod lock;
mod log;
mod maps;
mod points;
mod poses;
mod predictions;
mod restore;
mod row_groups;
pub mod schema;
mod sessions;
pub mod stages;
pub mod testing;
mod vacuum;
mod verify;
mod writer;

pub use chunks::{LabelChunks, PreparedChunks};
pub use derived::{LABELS_FILE_ROWS, LabelsWriter};
pub use error::{LakeError, Result};
pub use files::TableFiles;
pub use history::{HistoryQuery, HistoryRow};
pub use jobs::{JobError, JobFiles, JobKind, JobPlan};
pub use lake::{CommitReport, Lake, TableVersions};
pub use log::{LogCommit, listed_sessions};
pub use maps::MapCommit;
pub use points::{PendingPoints, PointsWriter};
pub use poses::PoseRow;
pub use row_groups::RowGroup;
pub use sessions::{SessionRecord, SkippedScan, SourceFile};
pub use vacuum::VacuumReport;
pub use verify::{DamagedFile, VerifyDepth, VerifyReport};
pub use writer::ROW_GROUP_ROWS;
