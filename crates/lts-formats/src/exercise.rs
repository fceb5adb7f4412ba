//! Every reader of this crate driven over untrusted bytes, the way lts uses it.
//!
//! The cargo-fuzz targets (`fuzz/fuzz_targets/`) and the hostile-input tests
//! (`tests/hostile_input.rs`, which also replays `fuzz/regressions/`) call these functions, so
//! fuzzing and CI exercise exactly the same paths. Each returns how much it read (points, poses
//! or messages) or the reader's error as text; none may panic, hang, or allocate more than the
//! input justifies, whatever the bytes.

use std::path::Path;

use crate::mcap_ros2::McapFile;
use crate::ros2::{
    Odometry, PointCloud2, PoseStamped, Ros2Message, TfBuffer, TfMessage, cloud_to_scan,
};
use crate::{kitti, lzf, pcd, ply};

/// The fuzz targets, one per reader, as named in `fuzz/Cargo.toml` and `fuzz/regressions/`.
pub const TARGETS: [&str; 7] = [
    "mcap",
    "cdr_pointcloud2",
    "pcd",
    "lzf",
    "ply",
    "kitti_bin",
    "kitti_poses",
];

/// Runs the reader of `target` (one of [`TARGETS`]) over `bytes`; `None` for an unknown target.
pub fn run(target: &str, bytes: &[u8]) -> Option<Result<usize, String>> {
    Some(match target {
        "mcap" => mcap(bytes),
        "cdr_pointcloud2" => cdr_pointcloud2(bytes),
        "pcd" => pcd(bytes),
        "lzf" => lzf(bytes),
        "ply" => ply(bytes),
        "kitti_bin" => kitti_bin(bytes),
        "kitti_poses" => kitti_poses(bytes),
        _ => return None,
    })
}

/// An MCAP recording: its topics, then every topic read as clouds and as poses (a topic of
/// another schema is refused quickly), and the transforms. Returns clouds + poses read.
pub fn mcap(bytes: &[u8]) -> Result<usize, String> {
    let path = Path::new("fuzz.mcap");
    let f = McapFile::from_bytes(bytes.to_vec(), path).map_err(|e| e.to_string())?;
    let topics = f.topics().map_err(|e| e.to_string())?;
    let mut read = 0usize;
    let mut first_error = None;
    for t in &topics {
        match f.clouds(&t.name) {
            Ok(clouds) => {
                for c in clouds {
                    match c {
                        Ok(_) => read += 1,
                        Err(e) => {
                            first_error.get_or_insert(e.to_string());
                        }
                    }
                }
            }
            Err(e) => {
                first_error.get_or_insert(e.to_string());
            }
        }
        match f.read_poses(&t.name) {
            Ok(p) => read += p.poses.len(),
            Err(e) => {
                first_error.get_or_insert(e.to_string());
            }
        }
    }
    match f.read_tf() {
        Ok(tf) => {
            let frames: Vec<String> = tf.frames().into_iter().map(str::to_owned).collect();
            if let (Some(a), Some(b)) = (frames.first(), frames.last()) {
                let _ = tf.lookup(a, b, 0);
            }
        }
        Err(e) => {
            first_error.get_or_insert(e.to_string());
        }
    }
    match first_error {
        Some(e) if read == 0 => Err(e),
        _ => Ok(read),
    }
}

/// The message types of [`cdr_pointcloud2`], by the value of its first byte (`% 4`).
pub const CDR_KINDS: [&str; 4] = [
    "sensor_msgs/msg/PointCloud2",
    "geometry_msgs/msg/PoseStamped",
    "nav_msgs/msg/Odometry",
    "tf2_msgs/msg/TFMessage",
];

/// One CDR message: the first byte picks its type in [`CDR_KINDS`] (`% 4`), the rest is the
/// CDR buffer. A PointCloud2 is then read as a scan, a pose checked, a TFMessage put in a
/// transform buffer and looked up. Returns the points (clouds), poses or transforms read.
pub fn cdr_pointcloud2(bytes: &[u8]) -> Result<usize, String> {
    let Some((&kind, cdr)) = bytes.split_first() else {
        return Err("no message type byte".to_owned());
    };
    let s = |e: crate::ros2::CdrError| e.to_string();
    match kind % 4 {
        0 => {
            let cloud = PointCloud2::from_cdr(cdr).map_err(s)?;
            let scan = cloud_to_scan(&cloud).map_err(|e| e.to_string())?;
            Ok(scan.points.len())
        }
        1 => {
            let p = PoseStamped::from_cdr(cdr).map_err(s)?;
            p.pose
                .to_pose()
                .map(|_| 1)
                .ok_or_else(|| "invalid pose".to_owned())
        }
        2 => {
            let o = Odometry::from_cdr(cdr).map_err(s)?;
            o.pose
                .pose
                .to_pose()
                .map(|_| 1)
                .ok_or_else(|| "invalid pose".to_owned())
        }
        _ => {
            let tf = TfMessage::from_cdr(cdr).map_err(s)?;
            let buffer = TfBuffer::from_messages([(&tf, false)]);
            for t in &tf.transforms {
                let _ = buffer.lookup(
                    &t.header.frame_id,
                    &t.child_frame_id,
                    t.header.stamp.to_ns(),
                );
                let _ = buffer.root_of(&t.child_frame_id);
            }
            Ok(tf.transforms.len())
        }
    }
}

/// A PCD file (any `DATA` encoding). Returns its points.
pub fn pcd(bytes: &[u8]) -> Result<usize, String> {
    pcd::parse_pcd(bytes, Path::new("fuzz.pcd"))
        .map(|p| p.points.len())
        .map_err(|e| e.to_string())
}

/// An LZF stream: the first 4 bytes are the expected decoded size (u32, little endian), the rest
/// the stream. Returns the decoded size.
pub fn lzf(bytes: &[u8]) -> Result<usize, String> {
    let Some((size, stream)) = bytes.split_first_chunk::<4>() else {
        return Err("no size word".to_owned());
    };
    let size = u32::from_le_bytes(*size) as usize;
    lzf::decompress(stream, size)
        .map(|v| v.len())
        .map_err(|e| e.to_string())
}

/// A PLY file (any format). Returns its vertices.
pub fn ply(bytes: &[u8]) -> Result<usize, String> {
    ply::parse_ply(bytes, Path::new("fuzz.ply"))
        .map(|p| p.len())
        .map_err(|e| e.to_string())
}

/// A KITTI Velodyne `.bin` scan. Returns its points.
pub fn kitti_bin(bytes: &[u8]) -> Result<usize, String> {
    kitti::parse_kitti_bin(bytes, Path::new("fuzz.bin"))
        .map(|s| s.points.len())
        .map_err(|e| e.to_string())
}

/// A KITTI pose file. Returns its poses.
pub fn kitti_poses(bytes: &[u8]) -> Result<usize, String> {
    kitti::parse_kitti_poses(bytes, Path::new("fuzz_poses.txt"))
        .map(|p| p.len())
        .map_err(|e| e.to_string())
}
