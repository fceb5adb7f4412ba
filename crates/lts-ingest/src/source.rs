//! Turning the files of a session into scans with world poses, whatever their format.

use std::path::{Path, PathBuf};

use lts_core::pose::PoseMatch;
use lts_core::{PointSet, Pose, PoseTrack, Scan};
use lts_formats::mcap_ros2::{McapFile, TopicInfo};
use lts_formats::ros2::tf::TfBuffer;

use crate::{IngestError, IngestOptions, Result};

/// A nearest pose this close in time is used as is (ns).
pub const POSE_TOLERANCE_NS: i64 = 50_000_000;
/// Two poses at most this far apart are interpolated between (ns).
pub const POSE_MAX_GAP_NS: i64 = 1_000_000_000;

const POINTCLOUD2: &str = "sensor_msgs/msg/PointCloud2";
const POSE_STAMPED: &str = "geometry_msgs/msg/PoseStamped";
const ODOMETRY: &str = "nav_msgs/msg/Odometry";
const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";

/// The kind of a source file, from its extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceKind {
    /// ROS 2 MCAP recording.
    Mcap,
    /// PCD file.
    Pcd,
    /// PLY file.
    Ply,
    /// KITTI Velodyne scan.
    KittiBin,
}

impl SourceKind {
    /// The kind of `path`, or an error naming it.
    pub fn of(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        match ext.as_deref() {
            Some("mcap") => Ok(SourceKind::Mcap),
            Some("pcd") => Ok(SourceKind::Pcd),
            Some("ply") => Ok(SourceKind::Ply),
            Some("bin") => Ok(SourceKind::KittiBin),
            _ => Err(IngestError::input(
                path,
                "unknown format: expected .mcap, .pcd, .ply or KITTI .bin",
            )),
        }
    }

    /// Name stored in the catalog.
    pub fn name(self) -> &'static str {
        match self {
            SourceKind::Mcap => "mcap",
            SourceKind::Pcd => "pcd",
            SourceKind::Ply => "ply",
            SourceKind::KittiBin => "kitti",
        }
    }
}

/// One scan with the pose that puts it in the world frame.
#[derive(Debug, Clone)]
pub struct WorldScan {
    /// The points, in the frame `world_from_points` maps to the world.
    pub scan: Scan,
    /// Transform applied to the points: `world_from_sensor` for sensor scans, identity for maps
    /// whose points are already in the world frame.
    pub world_from_points: Pose,
    /// The sensor pose recorded in the poses table (for maps: the file's viewpoint).
    pub world_from_sensor: Pose,
    /// Bytes of the source this scan accounts for (for progress).
    pub bytes: u64,
}

/// A scan that could not be placed in the world.
#[derive(Debug, Clone)]
pub struct Unplaced {
    /// The file.
    pub file: PathBuf,
    /// Index of the cloud in the file (message index on its topic).
    pub index: u64,
    /// Its stamp.
    pub stamp_ns: i64,
    /// Why.
    pub reason: String,
}

/// Counts and the first pose of a source, known before its scans are read.
#[derive(Debug, Clone, Default)]
pub struct SourcePlan {
    /// Clouds expected (for progress), when known.
    pub clouds: Option<u64>,
    /// The first pose (to choose a local frame before any point arrives).
    pub first_pose: Option<Pose>,
}

/// What to call for each scan (placed or not).
pub trait ScanSink {
    /// A scan with its pose.
    fn scan(&mut self, scan: WorldScan) -> Result<()>;
    /// A cloud with no usable pose.
    fn unplaced(&mut self, u: Unplaced) -> Result<()>;
}

fn choose_topic<'t>(
    file: &Path,
    topics: &'t [TopicInfo],
    wanted: Option<&str>,
    schemas: &[&str],
    what: &str,
    flag: &str,
) -> Result<Option<&'t TopicInfo>> {
    if let Some(name) = wanted {
        let t = topics.iter().find(|t| t.name == name).ok_or_else(|| {
            IngestError::input(
                file,
                format!(
                    "no topic {name}; topics: {}",
                    topics
                        .iter()
                        .map(|t| t.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })?;
        if !schemas.contains(&t.schema_name.as_str()) {
            return Err(IngestError::input(
                file,
                format!("topic {name} carries {}, not a {what}", t.schema_name),
            ));
        }
        return Ok(Some(t));
    }
    let candidates: Vec<&TopicInfo> = topics
        .iter()
        .filter(|t| schemas.contains(&t.schema_name.as_str()))
        .collect();
    match candidates.as_slice() {
        [] => Ok(None),
        [one] => Ok(Some(one)),
        many => Err(IngestError::input(
            file,
            format!(
                "{} {what} topics ({}); choose one with {flag}",
                many.len(),
                many.iter()
                    .map(|t| t.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// How an MCAP recording's clouds get their poses.
enum PoseSource {
    /// A PoseStamped / Odometry topic, with the extrinsic from TF when the frames differ.
    Topic {
        track: PoseTrack,
        frame_id: String,
        child_frame_id: String,
        topic: String,
    },
    /// The TF tree, chained from the cloud's frame to the fixed frame.
    Tf,
}

/// Reads an MCAP recording: plans it, then streams its clouds to `sink`.
pub struct McapSource {
    file: McapFile,
    cloud_topic: String,
    poses: PoseSource,
    tf: TfBuffer,
}

impl McapSource {
    /// Opens the recording and chooses its topics.
    pub fn open(path: &Path, opts: &IngestOptions) -> Result<(Self, SourcePlan)> {
        let file = McapFile::open(path)?;
        let topics = file.topics()?;
        let cloud = choose_topic(
            path,
            &topics,
            opts.cloud_topic.as_deref(),
            &[POINTCLOUD2],
            "sensor_msgs/msg/PointCloud2",
            "--cloud-topic",
        )?
        .ok_or_else(|| IngestError::input(path, "no sensor_msgs/msg/PointCloud2 topic"))?;
        if cloud.message_count == 0 {
            return Err(IngestError::input(
                path,
                format!("cloud topic {} has no messages", cloud.name),
            ));
        }
        let has_tf = topics.iter().any(|t| t.schema_name == TF_MESSAGE);
        let tf = if has_tf {
            file.read_tf()?
        } else {
            TfBuffer::default()
        };
        let wanted_tf = opts
            .pose_topic
            .as_deref()
            .and_then(|n| topics.iter().find(|t| t.name == n))
            .is_some_and(|t| t.schema_name == TF_MESSAGE);
        let pose_topic = if wanted_tf {
            None
        } else {
            choose_topic(
                path,
                &topics,
                opts.pose_topic.as_deref(),
                &[POSE_STAMPED, ODOMETRY],
                "pose (PoseStamped or Odometry)",
                "--pose-topic",
            )?
        };
        let (poses, first_pose) = match pose_topic {
            Some(t) => {
                let series = file.read_poses(&t.name)?;
                let first = series.poses.first().map(|p| p.pose);
                (
                    PoseSource::Topic {
                        track: PoseTrack::new(series.poses),
                        frame_id: series.frame_id,
                        child_frame_id: series.child_frame_id,
                        topic: t.name.clone(),
                    },
                    first,
                )
            }
            None if has_tf => (PoseSource::Tf, None),
            None => {
                return Err(IngestError::input(
                    path,
                    "no pose topic (geometry_msgs/msg/PoseStamped, nav_msgs/msg/Odometry or tf2_msgs/msg/TFMessage)",
                ));
            }
        };
        let plan = SourcePlan {
            clouds: Some(cloud.message_count),
            first_pose,
        };
        Ok((
            Self {
                cloud_topic: cloud.name.clone(),
                file,
                poses,
                tf,
            },
            plan,
        ))
    }

    fn place(&self, scan: &Scan) -> std::result::Result<(Pose, String), String> {
        match &self.poses {
            PoseSource::Topic {
                track,
                frame_id,
                child_frame_id,
                topic,
            } => {
                let m = track
                    .at(scan.stamp_ns, POSE_TOLERANCE_NS, POSE_MAX_GAP_NS)
                    .ok_or_else(|| {
                        format!("no pose on {topic} within 50 ms or bracketing it within 1 s")
                    })?;
                let world_from_body = match m {
                    PoseMatch::Interpolated(p) | PoseMatch::Nearest(p) => p,
                };
                let body = if child_frame_id.is_empty() {
                    scan.frame_id.as_str()
                } else {
                    child_frame_id.as_str()
                };
                let body_from_sensor = if body == scan.frame_id || scan.frame_id.is_empty() {
                    Pose::identity()
                } else {
                    self.tf
                        .lookup(body, &scan.frame_id, scan.stamp_ns)
                        .unwrap_or_else(Pose::identity)
                };
                Ok((world_from_body * body_from_sensor, frame_id.clone()))
            }
            PoseSource::Tf => {
                let root = self
                    .tf
                    .root_of(&scan.frame_id)
                    .ok_or_else(|| format!("frame {:?} is not in /tf", scan.frame_id))?;
                let p = self
                    .tf
                    .lookup(&root, &scan.frame_id, scan.stamp_ns)
                    .ok_or_else(|| {
                        format!("no transform {root} <- {} at this time", scan.frame_id)
                    })?;
                Ok((p, root))
            }
        }
    }

    /// Streams the clouds; returns the fixed frame used.
    pub fn run(&self, sink: &mut dyn ScanSink) -> Result<String> {
        let mut frame = String::new();
        for msg in self.file.clouds(&self.cloud_topic)? {
            let msg = msg?;
            match self.place(&msg.scan) {
                Ok((world_from_sensor, f)) => {
                    frame = f;
                    sink.scan(WorldScan {
                        scan: msg.scan,
                        world_from_points: world_from_sensor,
                        world_from_sensor,
                        bytes: msg.data_bytes,
                    })?
                }
                Err(reason) => sink.unplaced(Unplaced {
                    file: self.file.path().to_path_buf(),
                    index: msg.index,
                    stamp_ns: msg.scan.stamp_ns,
                    reason,
                })?,
            }
        }
        Ok(frame)
    }
}

/// The points of a map file, a chunk at a time, and its viewpoint.
pub type MapChunks = (
    Box<dyn Iterator<Item = lts_formats::Result<PointSet>>>,
    Pose,
);

/// A binary PLY or PCD map read `rows` points at a time from a memory map, with its viewpoint
/// (PLY has none: the identity); `None` for the files read whole ([`read_point_file`]: ASCII,
/// `binary_compressed`, vertices with a list property, KITTI scans).
pub fn map_chunks(path: &Path, kind: SourceKind, rows: usize) -> Result<Option<MapChunks>> {
    Ok(match kind {
        SourceKind::Ply => lts_formats::ply::ply_chunks(path, rows)?
            .map(|c| (Box::new(c) as Box<dyn Iterator<Item = _>>, Pose::identity())),
        SourceKind::Pcd => lts_formats::pcd::pcd_chunks(path, rows)?.map(|c| {
            let viewpoint = c.viewpoint();
            (Box::new(c) as Box<dyn Iterator<Item = _>>, viewpoint)
        }),
        SourceKind::Mcap | SourceKind::KittiBin => None,
    })
}

/// Reads a PCD or PLY file as one scan.
pub fn read_point_file(path: &Path, kind: SourceKind) -> Result<(Scan, Pose)> {
    let (set, viewpoint) = match kind {
        SourceKind::Pcd => {
            let pcd = lts_formats::pcd::read_pcd(path)?;
            (pcd.points, pcd.viewpoint)
        }
        SourceKind::Ply => (lts_formats::ply::read_ply(path)?, Pose::identity()),
        _ => return Err(IngestError::input(path, "not a PCD or PLY file")),
    };
    let (points, intensity) = scan_points(set);
    Ok((
        Scan {
            stamp_ns: 0,
            frame_id: String::new(),
            points,
            intensity,
        },
        viewpoint,
    ))
}

/// What a scan keeps of a map's points: their coordinates and, where the file has it, their
/// intensity as f32.
pub fn scan_points(set: PointSet) -> (Vec<[f64; 3]>, Option<Vec<f32>>) {
    let intensity = set
        .intensity()
        .map(|v| v.iter().map(|x| *x as f32).collect::<Vec<f32>>());
    (set.xyz, intensity)
}
