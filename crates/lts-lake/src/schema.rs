//! The schema of every lake table, written once and turned into both Delta and Arrow schemas.
//!
//! `schemas/<table>.json` at the top of the repository holds the same description for people and
//! other tools; a test checks that the two agree.

use std::sync::Arc;

use arrow::datatypes::{DataType as ArrowType, Field, Schema, SchemaRef, TimeUnit};
use deltalake::kernel::{DataType as DeltaType, StructField};
use serde::Serialize;

/// The storage type of one column, named as Delta names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ColumnType {
    /// UTF-8 string.
    String,
    /// 32-bit float.
    Float,
    /// 64-bit float.
    Double,
    /// 32-bit signed integer.
    Integer,
    /// 64-bit signed integer.
    Long,
    /// Microseconds since the Unix epoch, UTC.
    Timestamp,
    /// true / false.
    Boolean,
}

impl ColumnType {
    fn delta(self) -> DeltaType {
        match self {
            ColumnType::String => DeltaType::STRING,
            ColumnType::Float => DeltaType::FLOAT,
            ColumnType::Double => DeltaType::DOUBLE,
            ColumnType::Integer => DeltaType::INTEGER,
            ColumnType::Long => DeltaType::LONG,
            ColumnType::Timestamp => DeltaType::TIMESTAMP,
            ColumnType::Boolean => DeltaType::BOOLEAN,
        }
    }

    fn arrow(self) -> ArrowType {
        match self {
            ColumnType::String => ArrowType::Utf8,
            ColumnType::Float => ArrowType::Float32,
            ColumnType::Double => ArrowType::Float64,
            ColumnType::Integer => ArrowType::Int32,
            ColumnType::Long => ArrowType::Int64,
            ColumnType::Timestamp => {
                ArrowType::Timestamp(TimeUnit::Microsecond, Some("UTC".into()))
            }
            ColumnType::Boolean => ArrowType::Boolean,
        }
    }
}

/// One column of a table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Column {
    /// Column name.
    pub name: &'static str,
    /// Storage type.
    #[serde(rename = "type")]
    pub ty: ColumnType,
    /// Whether the column may hold nulls.
    pub nullable: bool,
    /// What the column holds, with its unit and frame.
    pub doc: &'static str,
}

/// A table of the lake: name, partition columns, columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct TableSpec {
    /// Folder name under the lake root.
    pub name: &'static str,
    /// What the table holds.
    pub doc: &'static str,
    /// Hive partition columns (folders `name=value/`), in order.
    pub partition_by: &'static [&'static str],
    /// All columns, partition columns included.
    pub columns: &'static [Column],
}

const fn col(name: &'static str, ty: ColumnType, nullable: bool, doc: &'static str) -> Column {
    Column {
        name,
        ty,
        nullable,
        doc,
    }
}

use ColumnType::{Boolean, Double, Float, Integer, Long, String as Str, Timestamp};

/// Raw points of every session: never rewritten by later stages.
pub const POINTS: TableSpec = TableSpec {
    name: "points",
    doc: "Raw ingested points of every session, in the site's local frame, sorted tile by tile (32 m tiles in Morton order), inside a tile in Morton order of 0.25 m cells",
    partition_by: &["site", "session"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col("session", Str, false, "session id (partition)"),
        col(
            "x",
            Float,
            false,
            "metres, session world frame minus the site origin (sessions.origin_x)",
        ),
        col("y", Float, false, "metres, as x"),
        col("z", Float, false, "metres, as x"),
        col(
            "intensity",
            Float,
            true,
            "return intensity as the source gives it; null when the source has none",
        ),
        col(
            "scan",
            Integer,
            false,
            "index of the scan (sweep) the point came from, 0-based in recording order",
        ),
    ],
};

/// Sensor poses of every scan of every session.
pub const POSES: TableSpec = TableSpec {
    name: "poses",
    doc: "One row per scan: the pose world_from_sensor of the scan, in the site's local frame",
    partition_by: &["site", "session"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col("session", Str, false, "session id (partition)"),
        col("scan", Integer, false, "scan index, as points.scan"),
        col(
            "stamp_ns",
            Long,
            false,
            "scan time, nanoseconds since the Unix epoch",
        ),
        col(
            "tx",
            Double,
            false,
            "sensor position, metres, session world frame minus the site origin",
        ),
        col("ty", Double, false, "as tx"),
        col("tz", Double, false, "as tx"),
        col(
            "qx",
            Double,
            false,
            "orientation world_from_sensor, unit quaternion x",
        ),
        col("qy", Double, false, "quaternion y"),
        col("qz", Double, false, "quaternion z"),
        col("qw", Double, false, "quaternion w"),
        col(
            "points",
            Long,
            false,
            "points the scan contributed before downsampling",
        ),
    ],
};

/// The catalog: one row per session.
pub const SESSIONS: TableSpec = TableSpec {
    name: "sessions",
    doc: "The catalog: one row per session; committed last, so a session exists only when all its data is in",
    partition_by: &["site"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col("session", Str, false, "session id"),
        col(
            "recorded_at",
            Timestamp,
            false,
            "when the session was recorded (first scan, or --recorded-at)",
        ),
        col("ingested_at", Timestamp, false, "when lts ingested it"),
        col(
            "origin_x",
            Double,
            false,
            "site origin in the session world frame, metres",
        ),
        col("origin_y", Double, false, "as origin_x"),
        col("origin_z", Double, false, "as origin_x"),
        col(
            "frame_id",
            Str,
            false,
            "fixed (world) frame of the recording",
        ),
        col("sensor_frame_id", Str, false, "frame of the clouds"),
        col(
            "num_points",
            Long,
            false,
            "rows in the points table for this session",
        ),
        col(
            "num_scans",
            Integer,
            false,
            "rows in the poses table for this session",
        ),
        col(
            "num_input_points",
            Long,
            false,
            "finite points read before downsampling",
        ),
        col(
            "voxel_m",
            Double,
            true,
            "voxel size of the downsampling, null when none",
        ),
        col(
            "has_intensity",
            Boolean,
            false,
            "whether points.intensity is filled",
        ),
        col(
            "min_x",
            Double,
            false,
            "bounding box, session world frame, metres",
        ),
        col("min_y", Double, false, "as min_x"),
        col("min_z", Double, false, "as min_x"),
        col("max_x", Double, false, "as min_x"),
        col("max_y", Double, false, "as min_x"),
        col("max_z", Double, false, "as min_x"),
        col(
            "sources",
            Str,
            false,
            "JSON array of {path, size_bytes, sha256, format} of the ingested files",
        ),
        col(
            "skipped",
            Str,
            false,
            "JSON array of {scan, stamp_ns, reason} for clouds not ingested (no usable pose...)",
        ),
        col(
            "stages",
            Str,
            false,
            "JSON object: stage name -> {done_at, params, ...} for later stages",
        ),
        col(
            "points_version",
            Long,
            false,
            "version of the points table that holds this session's points",
        ),
    ],
};

/// Prepared points: ground and outlier flags and normals (derived from `points`).
pub const PREPARED: TableSpec = TableSpec {
    name: "prepared",
    doc: "Every point of a session after preparation: ground (CSF) and outlier (SOR) flags, normals; rebuilt from points by lts prep",
    partition_by: &["site", "session"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col("session", Str, false, "session id (partition)"),
        col(
            "x",
            Float,
            false,
            "metres, as points.x (the session's own frame)",
        ),
        col("y", Float, false, "metres, as points.y"),
        col("z", Float, false, "metres, as points.z"),
        col(
            "ground",
            Boolean,
            false,
            "true for ground points (Cloth Simulation Filter)",
        ),
        col(
            "outlier",
            Boolean,
            false,
            "true for statistical outliers (SOR)",
        ),
        col(
            "nx",
            Float,
            false,
            "unit normal x (PCA over neighbours, oriented to the sensor)",
        ),
        col("ny", Float, false, "unit normal y"),
        col("nz", Float, false, "unit normal z"),
    ],
};

/// Stability labels (derived from `prepared` and the registrations).
pub const LABELS: TableSpec = TableSpec {
    name: "labels",
    doc: "Stability label of every off-ground, non-outlier point; one commit per labelling run, whose commit info lists the sessions used and lambda",
    partition_by: &["site", "session"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col("session", Str, false, "session id (partition)"),
        col(
            "x",
            Float,
            false,
            "metres, reference session's frame minus the site origin",
        ),
        col("y", Float, false, "as x"),
        col("z", Float, false, "as x"),
        col(
            "label",
            Float,
            false,
            "1 - exp(-lambda * max_d): 0 long-term stable, 1 dynamic",
        ),
        col(
            "max_d",
            Float,
            false,
            "largest distance to the nearest point of another covering session, metres (capped)",
        ),
        col(
            "max_session",
            Str,
            true,
            "the session that gave max_d; null when no other session covered the point",
        ),
        col(
            "n_sessions",
            Integer,
            false,
            "how many other sessions covered the point",
        ),
    ],
};

/// Network predictions (derived from `prepared`, the registrations and a trained model).
pub const PREDICTIONS: TableSpec = TableSpec {
    name: "predictions",
    doc: "Stability predicted by a trained model for every off-ground, non-outlier point; one commit per prediction run, whose commit info names the model and its threshold",
    partition_by: &["site", "session", "model"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col("session", Str, false, "session id (partition)"),
        col("model", Str, false, "model id (partition)"),
        col(
            "x",
            Float,
            false,
            "metres, reference session's frame minus the site origin",
        ),
        col("y", Float, false, "as x"),
        col("z", Float, false, "as x"),
        col(
            "score",
            Float,
            false,
            "predicted stability, averaged over the overlapping submaps: 0 long-term stable, 1 dynamic",
        ),
        col("votes", Integer, false, "how many submaps scored the point"),
    ],
};

/// Each site's long-term map (derived from the labels, or a model's predictions).
pub const MAPS: TableSpec = TableSpec {
    name: "maps",
    doc: "Each site's long-term map: the labelled points of every session fused on a voxel grid, one row per kept voxel with its stability, layer and the sessions that observed it; one commit per update, whose commit info names the sessions (in time order), the source and the parameters",
    partition_by: &["site"],
    columns: &[
        col("site", Str, false, "site id (partition)"),
        col(
            "x",
            Float,
            false,
            "metres, reference session's frame minus the site origin: the centroid of the points the stability comes from",
        ),
        col("y", Float, false, "as x"),
        col("z", Float, false, "as x"),
        col(
            "stability",
            Float,
            false,
            "mean label (or predicted score) of those points: 0 long-term stable, 1 dynamic",
        ),
        col(
            "layer",
            Str,
            false,
            "stable (stability below the threshold, seen in enough sessions; all sessions' points) or latest (everything else the last session saw; its points only)",
        ),
        col("n_points", Integer, false, "points averaged"),
        col(
            "n_sessions",
            Integer,
            false,
            "sessions with a point in the voxel",
        ),
        col(
            "first_session",
            Str,
            false,
            "the earliest of those sessions",
        ),
        col("last_session", Str, false, "the latest of those sessions"),
        col(
            "sessions",
            Str,
            false,
            "those sessions, comma-separated, in time order",
        ),
    ],
};

/// Every table the lake holds.
pub const ALL_TABLES: &[TableSpec] =
    &[POINTS, POSES, SESSIONS, PREPARED, LABELS, PREDICTIONS, MAPS];

impl TableSpec {
    /// The Delta columns, for table creation.
    pub fn delta_fields(&self) -> Vec<StructField> {
        self.columns
            .iter()
            .map(|c| StructField::new(c.name, c.ty.delta(), c.nullable))
            .collect()
    }

    /// The Arrow schema of the rows (partition columns included, as in a Delta scan).
    pub fn arrow_schema(&self) -> SchemaRef {
        Arc::new(Schema::new(
            self.columns
                .iter()
                .map(|c| Field::new(c.name, c.ty.arrow(), c.nullable))
                .collect::<Vec<_>>(),
        ))
    }

    /// The description as written in `schemas/<name>.json`.
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).unwrap_or_default();
        s.push('\n');
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `schemas/*.json` must say what the code writes; regenerate with
    /// `LTS_WRITE_SCHEMAS=1 cargo test -p lts-lake schema`.
    #[test]
    fn schema_files_match_the_code() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas");
        for t in ALL_TABLES {
            let path = dir.join(format!("{}.json", t.name));
            if std::env::var_os("LTS_WRITE_SCHEMAS").is_some() {
                std::fs::write(&path, t.to_json()).unwrap();
            }
            let on_disk = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(
                on_disk,
                t.to_json(),
                "{} differs from the code",
                path.display()
            );
        }
    }

    #[test]
    fn partition_columns_are_columns() {
        for t in ALL_TABLES {
            for p in t.partition_by {
                assert!(t.columns.iter().any(|c| c.name == *p), "{}: {p}", t.name);
            }
        }
    }
}
