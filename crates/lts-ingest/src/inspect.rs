//! What lts sees in a recording before ingesting it (`lts check`): for MCAP the topics, frames,
//! the TF tree and which clouds get a pose; for point files the points, fields and viewpoint;
//! for both the extent, density and warnings for what usually goes wrong.
//!
//! It reads with the same code as ingest ([`McapSource`], the format readers), so what it
//! reports is what an ingest would do, and it writes nothing.

use std::path::{Path, PathBuf};

use lts_core::{Aabb, Pose};
use lts_formats::mcap_ros2::McapFile;
use serde::Serialize;

use crate::source::{McapSource, ScanSink, SourceKind, Unplaced, WorldScan};
use crate::{IngestOptions, Result};

/// One topic of a recording.
#[derive(Debug, Clone, Serialize)]
pub struct Topic {
    /// The topic name.
    pub name: String,
    /// Its message type.
    pub schema: String,
    /// Messages on it.
    pub messages: u64,
}

/// What lts sees in one recording file.
#[derive(Debug, Clone, Serialize)]
pub struct FileCheck {
    /// The file.
    pub path: PathBuf,
    /// Its format (`mcap`, `pcd`, `ply`, `kitti`).
    pub format: String,
    /// Its size in bytes.
    pub size_bytes: u64,
    /// MCAP: every topic with its type and message count.
    pub topics: Vec<Topic>,
    /// MCAP: the frame the poses are in (the session's map frame).
    pub fixed_frame: Option<String>,
    /// MCAP: the clouds' frames.
    pub cloud_frames: Vec<String>,
    /// MCAP: the TF tree, one `child <- parent` per frame (static ones marked).
    pub tf: Vec<String>,
    /// Clouds (scans) in the file.
    pub clouds: u64,
    /// Clouds that get a pose (and would be ingested).
    pub placed: u64,
    /// Clouds without a usable pose: the first few, as `index: reason`.
    pub unplaced: Vec<String>,
    /// Seconds from the first to the last placed cloud.
    pub time_span_s: f64,
    /// The longest time between two consecutive placed clouds, seconds.
    pub largest_gap_s: f64,
    /// Points per scan: smallest, median, largest.
    pub points_per_scan: [u64; 3],
    /// Finite points in all, less those without a return.
    pub points: u64,
    /// Points at exactly (0, 0, 0) in their file's coordinates, a driver's mark for no return,
    /// which ingest leaves out.
    pub no_return: u64,
    /// Per-point values besides x, y, z (point files).
    pub fields: Vec<String>,
    /// The bounding box of the points in the world frame.
    pub bbox: Aabb,
    /// Points per square metre of the box's x-y extent.
    pub density_per_m2: f64,
    /// The length of the sensor's path, metres (MCAP).
    pub trajectory_m: f64,
    /// The file's viewpoint (PCD), as translation x, y, z.
    pub viewpoint: Option<[f64; 3]>,
    /// How far the ground's vertical is from the frame's z, degrees, where it was found: filled
    /// by the check above this crate (lts-prep's levelling of [`FileCheck::sample`]), `None`
    /// from [`inspect`] alone.
    pub tilt_deg: Option<f64>,
    /// An even sample of the points that ingest would keep (at most [`SAMPLE_POINTS`]),
    /// relative to the first of them, for the checks made above this crate.
    #[serde(skip)]
    pub sample: Vec<[f32; 3]>,
    /// What usually goes wrong, found here.
    pub warnings: Vec<String>,
}

impl FileCheck {
    fn new(path: &Path, format: &str) -> Self {
        FileCheck {
            path: path.to_path_buf(),
            format: format.to_owned(),
            size_bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
            topics: Vec::new(),
            fixed_frame: None,
            cloud_frames: Vec::new(),
            tf: Vec::new(),
            clouds: 0,
            placed: 0,
            unplaced: Vec::new(),
            time_span_s: 0.0,
            largest_gap_s: 0.0,
            points_per_scan: [0; 3],
            points: 0,
            no_return: 0,
            fields: Vec::new(),
            bbox: Aabb::empty(),
            density_per_m2: 0.0,
            trajectory_m: 0.0,
            viewpoint: None,
            tilt_deg: None,
            sample: Vec::new(),
            warnings: Vec::new(),
        }
    }
}

/// Points kept in [`FileCheck::sample`], at most: twice what the levelling samples.
pub const SAMPLE_POINTS: usize = 200_000;

/// An even sample of a stream of points of unknown length: every `stride`-th, the stride
/// doubling (and every other point kept dropped) whenever the sample would outgrow
/// [`SAMPLE_POINTS`].
#[derive(Debug)]
struct Sampler {
    stride: u64,
    seen: u64,
    origin: Option<[f64; 3]>,
    points: Vec<[f32; 3]>,
}

impl Default for Sampler {
    fn default() -> Self {
        Sampler {
            stride: 1,
            seen: 0,
            origin: None,
            points: Vec::new(),
        }
    }
}

impl Sampler {
    fn push(&mut self, p: [f64; 3]) {
        if self.seen.is_multiple_of(self.stride) {
            if self.points.len() == SAMPLE_POINTS {
                let mut k = 0;
                self.points.retain(|_| {
                    k += 1;
                    k % 2 == 1
                });
                self.stride *= 2;
            }
            if self.seen.is_multiple_of(self.stride) {
                let o = *self.origin.get_or_insert(p);
                self.points.push([0, 1, 2].map(|a| (p[a] - o[a]) as f32));
            }
        }
        self.seen += 1;
    }
}

/// A file whose points lie, by median, farther than this from its viewpoint (in x, y), or that
/// holds more than [`ONE_SCAN_POINTS`] points, is a map of many scans, not one scan around its
/// sensor.
const ONE_SCAN_MEDIAN_RANGE_M: f64 = 60.0;

/// More points than one scan of a 128-beam LiDAR holds.
const ONE_SCAN_POINTS: usize = 2_000_000;

/// Unplaced clouds listed by name in the report (the rest are counted).
const LISTED: usize = 5;

/// Reads `path` as ingest would (with `opts`' topic choices) and says what it finds.
pub fn inspect(path: &Path, opts: &IngestOptions) -> Result<FileCheck> {
    let kind = SourceKind::of(path)?;
    match kind {
        SourceKind::Mcap => inspect_mcap(path, opts),
        other => inspect_points(path, other),
    }
}

/// Collects what ingest would store, scan by scan, without storing it.
#[derive(Default)]
struct Collect {
    counts: Vec<u64>,
    stamps: Vec<i64>,
    sensors: Vec<Pose>,
    frames: Vec<String>,
    bbox: Option<Aabb>,
    unplaced: Vec<Unplaced>,
    no_return: u64,
    sample: Sampler,
}

impl ScanSink for Collect {
    fn scan(&mut self, s: WorldScan) -> Result<()> {
        self.stamps.push(s.scan.stamp_ns);
        self.sensors.push(s.world_from_sensor);
        if !self.frames.contains(&s.scan.frame_id) {
            self.frames.push(s.scan.frame_id.clone());
        }
        let b = self.bbox.get_or_insert_with(Aabb::empty);
        let mut returns = 0;
        for p in &s.scan.points {
            if crate::is_no_return(p) {
                self.no_return += 1;
                continue;
            }
            returns += 1;
            let w = s.world_from_points * nalgebra::Point3::new(p[0], p[1], p[2]);
            b.grow([w.x, w.y, w.z]);
            self.sample.push([w.x, w.y, w.z]);
        }
        self.counts.push(returns);
        Ok(())
    }

    fn unplaced(&mut self, u: Unplaced) -> Result<()> {
        self.unplaced.push(u);
        Ok(())
    }
}

fn inspect_mcap(path: &Path, opts: &IngestOptions) -> Result<FileCheck> {
    let mut out = FileCheck::new(path, "mcap");
    let file = McapFile::open(path)?;
    out.topics = file
        .topics()?
        .into_iter()
        .map(|t| Topic {
            name: t.name,
            schema: t.schema_name,
            messages: t.message_count,
        })
        .collect();
    if let Ok(tf) = file.read_tf() {
        for f in tf.frames() {
            if let Some(parent) = tf.parent_of(f) {
                let kind = if tf.is_static(f) { " (static)" } else { "" };
                out.tf.push(format!("{f} <- {parent}{kind}"));
            }
        }
    }
    let (source, _) = match McapSource::open(path, opts) {
        Ok(s) => s,
        Err(e) => {
            out.warnings.push(format!("ingest would stop here: {e}"));
            return Ok(out);
        }
    };
    let mut c = Collect::default();
    let fixed = source.run(&mut c)?;
    out.fixed_frame = (!fixed.is_empty()).then_some(fixed.clone());
    out.cloud_frames = c.frames.clone();
    fill(&mut out, &mut c);
    if c.sensors.len() >= 2 && c.sensors.iter().all(is_identity) {
        out.warnings.push(format!(
            "every one of the {} poses is the identity: the clouds would be stacked in one place; \
             is the pose topic the robot's (--pose-topic)?",
            c.sensors.len()
        ));
    }
    if !c.unplaced.is_empty() {
        out.warnings.push(format!(
            "{} of {} clouds have no usable pose and would be skipped (first: {})",
            c.unplaced.len(),
            out.clouds,
            c.unplaced[0].reason
        ));
    }
    if out.largest_gap_s > 1.0 {
        out.warnings.push(format!(
            "the placed clouds have a gap of {:.1} s: the poses may stop part way",
            out.largest_gap_s
        ));
    }
    for f in &c.frames {
        let connected = f == &fixed || out.tf.iter().any(|l| l.starts_with(&format!("{f} <- ")));
        if !connected && !out.tf.is_empty() {
            out.warnings.push(format!(
                "cloud frame {f:?} is not in /tf: its points are taken as given in the pose's \
                 child frame (no sensor extrinsic)"
            ));
        }
    }
    if !fixed.is_empty() && !["map", "world", "odom", "city"].contains(&fixed.as_str()) {
        out.warnings.push(format!(
            "the poses are in frame {fixed:?}, not a map frame (map, world, odom): sessions \
             recorded by separate runs will need registering from any offset"
        ));
    }
    Ok(out)
}

/// What [`inspect_points`] needs of a map or scan file: the field names, the viewpoint, the
/// points' count and box, and each point's distance from the vertical axis of the origin. A map
/// read in chunks is held a chunk at a time.
struct PointsSummary {
    fields: Vec<String>,
    viewpoint: Option<Pose>,
    points: u64,
    no_return: u64,
    bbox: Aabb,
    ranges: Vec<f64>,
    sample: Sampler,
}

impl PointsSummary {
    fn of(path: &Path, kind: SourceKind) -> Result<Self> {
        let mut out = PointsSummary {
            fields: Vec::new(),
            viewpoint: None,
            points: 0,
            no_return: 0,
            bbox: Aabb::empty(),
            ranges: Vec::new(),
            sample: Sampler::default(),
        };
        if let Some((chunks, viewpoint)) = crate::source::map_chunks(path, kind, 1 << 20)? {
            out.viewpoint = (kind == SourceKind::Pcd).then_some(viewpoint);
            for (k, chunk) in chunks.enumerate() {
                let set = chunk?;
                if k == 0 {
                    out.fields = set.scalars.iter().map(|s| s.name.clone()).collect();
                }
                out.add(&set.xyz);
            }
            return Ok(out);
        }
        let xyz = match kind {
            SourceKind::Pcd => {
                let pcd = lts_formats::pcd::read_pcd(path)?;
                out.fields = pcd.points.scalars.iter().map(|s| s.name.clone()).collect();
                out.viewpoint = Some(pcd.viewpoint);
                pcd.points.xyz
            }
            SourceKind::Ply => {
                let set = lts_formats::ply::read_ply(path)?;
                out.fields = set.scalars.iter().map(|s| s.name.clone()).collect();
                set.xyz
            }
            _ => {
                out.fields = vec!["intensity".to_owned()];
                lts_formats::kitti::read_kitti_bin(path)?.points
            }
        };
        out.add(&xyz);
        Ok(out)
    }

    fn add(&mut self, xyz: &[[f64; 3]]) {
        for p in xyz {
            if crate::is_no_return(p) {
                self.no_return += 1;
                continue;
            }
            self.points += 1;
            self.sample.push(*p);
            self.bbox.grow(*p);
            self.ranges.push(p[0].hypot(p[1]));
        }
    }
}

fn inspect_points(path: &Path, kind: SourceKind) -> Result<FileCheck> {
    let mut out = FileCheck::new(path, kind.name());
    let mut c = Collect::default();
    let PointsSummary {
        fields,
        viewpoint,
        points,
        no_return,
        bbox,
        ranges: mut r,
        sample,
    } = PointsSummary::of(path, kind)?;
    out.fields = fields;
    c.counts.push(points);
    c.stamps.push(0);
    c.bbox = Some(bbox);
    c.no_return = no_return;
    c.sample = sample;
    fill(&mut out, &mut c);
    out.clouds = 1;
    out.placed = 1;
    out.viewpoint = viewpoint.map(|v| v.translation.vector.into());
    let extent = (out.bbox.max[0] - out.bbox.min[0]).max(out.bbox.max[1] - out.bbox.min[1]);
    let unposed = viewpoint.is_none_or(|v| is_identity(&v));
    let median_range = {
        r.sort_unstable_by(f64::total_cmp);
        r.get(r.len() / 2).copied().unwrap_or(0.0)
    };
    if unposed && (median_range > ONE_SCAN_MEDIAN_RANGE_M || points > ONE_SCAN_POINTS as u64) {
        out.warnings.push(format!(
            "{} on what looks like a map of many scans ({extent:.0} m across, its points {median_range:.0} m \
             from the viewpoint by median): lts takes it as a map without a viewpoint (coverage \
             from its points); for a single scan give its pose with --poses",
            if kind == SourceKind::Pcd {
                "VIEWPOINT is zero"
            } else {
                "no viewpoint"
            }
        ));
    }
    let far = out
        .bbox
        .min
        .iter()
        .chain(&out.bbox.max)
        .any(|v| v.abs() > 10_000.0);
    if far {
        out.warnings.push(
            "coordinates are more than 10 km from the origin (a georeferenced map): lts stores \
             them relative to a site origin near the points"
                .into(),
        );
    }
    Ok(out)
}

/// Counts, span, gaps, extent and density from what was collected; the sample is moved over.
fn fill(out: &mut FileCheck, c: &mut Collect) {
    out.placed = c.counts.len() as u64;
    out.clouds = out.placed + c.unplaced.len() as u64;
    out.unplaced = c
        .unplaced
        .iter()
        .take(LISTED)
        .map(|u| format!("{}: {}", u.index, u.reason))
        .collect();
    out.points = c.counts.iter().sum();
    out.no_return = c.no_return;
    out.sample = std::mem::take(&mut c.sample.points);
    let mut counts = c.counts.clone();
    counts.sort_unstable();
    if let (Some(lo), Some(hi)) = (counts.first(), counts.last()) {
        out.points_per_scan = [*lo, counts[counts.len() / 2], *hi];
    }
    let mut stamps = c.stamps.clone();
    stamps.sort_unstable();
    if let (Some(a), Some(b)) = (stamps.first(), stamps.last()) {
        out.time_span_s = (b - a) as f64 * 1e-9;
    }
    out.largest_gap_s = stamps
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64 * 1e-9)
        .fold(0.0, f64::max);
    out.trajectory_m = c
        .sensors
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum();
    if let Some(b) = c.bbox {
        out.bbox = b;
        let area = ((b.max[0] - b.min[0]) * (b.max[1] - b.min[1])).max(1e-6);
        out.density_per_m2 = out.points as f64 / area;
    }
}

fn is_identity(p: &Pose) -> bool {
    p.translation.vector.norm() < 1e-9 && p.rotation.angle() < 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sample_is_even_and_bounded_whatever_the_length() {
        for n in [10u64, 199_999, 200_000, 200_001, 1_000_003] {
            let mut s = Sampler::default();
            for i in 0..n {
                s.push([1000.0 + i as f64, 0.0, 0.0]);
            }
            let xs: Vec<f64> = s.points.iter().map(|p| f64::from(p[0])).collect();
            assert!(xs.len() <= SAMPLE_POINTS, "{n}: {}", xs.len());
            assert!(
                xs.len() as u64 >= n.min(SAMPLE_POINTS as u64 / 2),
                "{n}: {}",
                xs.len()
            );
            // Relative to the first point, every stride-th.
            assert_eq!(xs[0], 0.0);
            assert!(xs.windows(2).all(|w| w[1] - w[0] == s.stride as f64), "{n}");
            assert_eq!(xs.len() as u64, n.div_ceil(s.stride), "{n}");
        }
    }
}
