//! Recording a session to files, and the manifest that lists them.

use std::collections::BTreeMap;
use std::path::Path;

use lts_core::{PointSet, ScalarKind};
use lts_formats::pcd::{PcdEncoding, write_pcd};
use lts_formats::ply::{PlyWriteOptions, write_ply};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::class::Class;
use crate::config::SimConfig;
use crate::lidar::{LidarConfig, ScanKey, cast_scan};
use crate::sessions::SessionScene;
use crate::site::ObjectKind;

/// Topic of the point clouds in MCAP recordings.
pub const CLOUD_TOPIC: &str = "/lidar/points";
/// Frame of the point clouds.
pub const CLOUD_FRAME: &str = "velodyne";
/// Topic of the sensor poses in MCAP recordings.
pub const POSE_TOPIC: &str = "/lidar/pose";
/// Frame of the sensor poses.
pub const POSE_FRAME: &str = "map";
/// Time between two scans of a session, nanoseconds.
pub const SCAN_PERIOD_NS: i64 = 100_000_000;

/// The recording format of [`crate::simulate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OutputFormat {
    /// ROS 2 MCAP: `sensor_msgs/PointCloud2` on `/lidar/points` (sensor frame) and
    /// `geometry_msgs/PoseStamped` on `/lidar/pose` (world frame), one of each per scan.
    Mcap,
    /// One accumulated world-frame map, binary little-endian PLY.
    Ply,
    /// One accumulated world-frame map, binary PCD.
    Pcd,
}

impl OutputFormat {
    /// The file extension.
    pub fn extension(self) -> &'static str {
        match self {
            OutputFormat::Mcap => "mcap",
            OutputFormat::Ply => "ply",
            OutputFormat::Pcd => "pcd",
        }
    }
}

/// One class as listed in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassEntry {
    /// The `class` value in the truth files.
    pub id: u8,
    /// Name.
    pub name: String,
    /// Whether the truth's `dynamic` is 1 for it.
    pub dynamic: bool,
}

/// One session in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionEntry {
    /// Session id (`s00`...).
    pub id: String,
    /// Recording date, RFC 3339.
    pub recorded_at: String,
    /// The session's seed.
    pub seed: u64,
    /// `world_from_site`, 4x4 row-major: `p_world = M * [p_site, 1]`.
    pub world_from_site: [[f64; 4]; 4],
    /// Translation of `world_from_site`, metres.
    pub translation_m: [f64; 3],
    /// Yaw of `world_from_site`, degrees.
    pub yaw_deg: f64,
    /// The recording file, relative to the manifest.
    pub recording: String,
    /// The truth file, relative to the manifest.
    pub truth: String,
    /// Number of scans.
    pub scans: usize,
    /// Number of points (the same in the recording and the truth).
    pub points: usize,
    /// Points per class name (every class listed, zero included).
    pub points_per_class: BTreeMap<String, u64>,
    /// Points of dynamic classes.
    pub dynamic_points: u64,
    /// `dynamic_points / points`.
    pub dynamic_fraction: f64,
    /// Objects per kind present in the session.
    pub objects: BTreeMap<String, usize>,
    /// Cars that stand in the same place in every session.
    pub permanent_cars: usize,
    /// Their instance ids in the truth (`dynamic` = 1, yet no other session shows them
    /// elsewhere: what labels made from distances cannot flag).
    #[serde(default)]
    pub permanent_car_instances: Vec<u32>,
}

/// `manifest.json`: what was simulated and where it went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always `lts-sim`.
    pub generator: String,
    /// The configuration's seed.
    pub seed: u64,
    /// Site extent along x, metres.
    pub width_m: f64,
    /// Site extent along y, metres.
    pub length_m: f64,
    /// Recording format.
    pub format: OutputFormat,
    /// Classes and their ids.
    pub classes: Vec<ClassEntry>,
    /// Sessions in order.
    pub sessions: Vec<SessionEntry>,
    /// Images written (relative paths).
    pub images: Vec<String>,
    /// The whole configuration, to reproduce the run.
    pub config: SimConfig,
}

impl Manifest {
    /// Reads a manifest written by [`crate::simulate`].
    pub fn read(path: &Path) -> Result<Manifest, SimError> {
        let bytes = std::fs::read(path).map_err(|e| SimError::io(path, e))?;
        serde_json::from_slice(&bytes).map_err(|source| SimError::Json {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Writes the manifest as pretty JSON, atomically.
    pub fn write(&self, path: &Path) -> Result<(), SimError> {
        let mut bytes = serde_json::to_vec_pretty(self).map_err(|source| SimError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        bytes.push(b'\n');
        lts_core::atomic::write_bytes_atomic(path, &bytes).map_err(|e| SimError::io(path, e))
    }
}

/// The classes as the manifest lists them.
pub fn class_entries() -> Vec<ClassEntry> {
    Class::ALL
        .iter()
        .map(|c| ClassEntry {
            id: c.id(),
            name: c.name().to_owned(),
            dynamic: c.is_dynamic(),
        })
        .collect()
}

fn kind_name(k: ObjectKind) -> String {
    serde_json::to_value(k)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}

/// Per-point truth of a session, in recording order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Truth {
    /// World-frame positions.
    pub xyz: Vec<[f64; 3]>,
    /// Class ids.
    pub class: Vec<u8>,
    /// Instance ids.
    pub instance: Vec<u32>,
    /// Scan indices.
    pub scan: Vec<u32>,
    /// Intensities.
    pub intensity: Vec<f32>,
    /// Beam (ring) indices.
    pub ring: Vec<u16>,
}

impl Truth {
    /// The truth as a point set: x, y, z, `class` (uchar), `dynamic` (uchar), `instance` (uint),
    /// `scan` (uint).
    pub fn truth_points(&self) -> PointSet {
        let mut ps = PointSet {
            xyz: self.xyz.clone(),
            scalars: Vec::new(),
        };
        ps.set_scalar(
            "class",
            ScalarKind::U8,
            self.class.iter().map(|&c| c as f64).collect(),
        );
        ps.set_scalar(
            "dynamic",
            ScalarKind::U8,
            self.class
                .iter()
                .map(|&c| f64::from(u8::from(Class::from_id(c).is_some_and(Class::is_dynamic))))
                .collect(),
        );
        ps.set_scalar(
            "instance",
            ScalarKind::U32,
            self.instance.iter().map(|&v| v as f64).collect(),
        );
        ps.set_scalar(
            "scan",
            ScalarKind::U32,
            self.scan.iter().map(|&v| v as f64).collect(),
        );
        ps
    }

    /// The accumulated map as recorded in PLY / PCD: x, y, z, `intensity` (float), `ring` (ushort).
    pub fn map_points(&self) -> PointSet {
        let mut ps = PointSet {
            xyz: self.xyz.clone(),
            scalars: Vec::new(),
        };
        ps.set_scalar(
            "intensity",
            ScalarKind::F32,
            self.intensity.iter().map(|&v| v as f64).collect(),
        );
        ps.set_scalar(
            "ring",
            ScalarKind::U16,
            self.ring.iter().map(|&v| v as f64).collect(),
        );
        ps
    }
}

/// Casts every scan of `session`, calling `each(scan index, stamp, site_from_sensor, points)`
/// in order, and returns the truth of all of them.
pub fn cast_session(
    session: &SessionScene,
    config: &SimConfig,
    mut each: impl FnMut(
        usize,
        i64,
        &lts_core::Pose,
        &[crate::lidar::ScanPoint],
    ) -> Result<(), SimError>,
) -> Result<Truth, SimError> {
    let lidar: &LidarConfig = &config.lidar;
    let plan = &session.plan;
    let mut truth = Truth::default();
    for (k, pose) in session.trajectory.site_from_sensor.iter().enumerate() {
        let key = ScanKey {
            seed: config.seed,
            session: plan.index as u64,
            scan: k as u64,
        };
        let points = cast_scan(&session.scene, lidar, pose, key);
        for p in &points {
            let w = plan.world_from_site * Point3::from(p.site);
            truth.xyz.push([w.x, w.y, w.z]);
            truth.class.push(p.class.id());
            truth.instance.push(p.instance);
            truth.scan.push(k as u32);
            truth.intensity.push(p.intensity);
            truth.ring.push(p.beam);
        }
        let stamp = plan.stamp_ns() + k as i64 * SCAN_PERIOD_NS;
        each(k, stamp, pose, &points)?;
    }
    Ok(truth)
}

/// Records one session: `out_dir/<id>.<ext>` and `out_dir/<id>.truth.ply`; returns its manifest
/// entry.
pub fn record_session(
    session: &SessionScene,
    config: &SimConfig,
    out_dir: &Path,
    format: OutputFormat,
    progress: &dyn lts_core::Progress,
) -> Result<SessionEntry, SimError> {
    let plan = &session.plan;
    let recording = format!("{}.{}", plan.id, format.extension());
    let truth_name = format!("{}.truth.ply", plan.id);
    let rec_path = out_dir.join(&recording);
    let scans = session.trajectory.len();
    let report = |scan: usize, _points: usize| progress.position(scan as u64 + 1);
    let truth = match format {
        OutputFormat::Mcap => crate::mcap_rec::record_mcap(session, config, &rec_path, &report)?,
        OutputFormat::Ply | OutputFormat::Pcd => {
            let truth = cast_session(session, config, |k, _, _, pts| {
                report(k, pts.len());
                Ok(())
            })?;
            let map = truth.map_points();
            if format == OutputFormat::Ply {
                write_ply(&rec_path, &map, &PlyWriteOptions::default())?;
            } else {
                write_pcd(&rec_path, &map, PcdEncoding::Binary)?;
            }
            truth
        }
    };
    write_ply(
        &out_dir.join(&truth_name),
        &truth.truth_points(),
        &PlyWriteOptions::default(),
    )?;

    let mut per_class = [0u64; Class::ALL.len()];
    for &c in &truth.class {
        per_class[c as usize] += 1;
    }
    let points_per_class = Class::ALL
        .iter()
        .map(|c| (c.name().to_owned(), per_class[c.id() as usize]))
        .collect();
    let dynamic_points: u64 = Class::ALL
        .iter()
        .filter(|c| c.is_dynamic())
        .map(|c| per_class[c.id() as usize])
        .sum();
    let n = truth.xyz.len();
    let mut objects = BTreeMap::new();
    for o in &session.objects {
        *objects.entry(kind_name(o.kind)).or_insert(0) += 1;
    }
    let m = plan.world_from_site.to_homogeneous();
    let mut rows = [[0.0; 4]; 4];
    for (r, row) in rows.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    let t = plan.world_from_site.translation.vector;
    Ok(SessionEntry {
        id: plan.id.clone(),
        recorded_at: plan
            .recorded_at
            .to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        seed: plan.seed,
        world_from_site: rows,
        translation_m: [t.x, t.y, t.z],
        yaw_deg: plan.yaw_deg,
        recording,
        truth: truth_name,
        scans,
        points: n,
        points_per_class,
        dynamic_points,
        dynamic_fraction: if n == 0 {
            0.0
        } else {
            dynamic_points as f64 / n as f64
        },
        objects,
        permanent_cars: session.permanent_cars,
        permanent_car_instances: session.cars[..session.permanent_cars]
            .iter()
            .map(|c| crate::site::FLEET_INSTANCE_BASE + c.vehicle as u32)
            .collect(),
    })
}
