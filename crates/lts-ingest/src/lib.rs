//! Ingest: recordings in, session maps in the lake out.
//!
//! [`ingest`] reads the files of one session ([`source`]: MCAP with poses from a topic or TF,
//! PCD / PLY maps or scans, KITTI scans with a pose file), puts every scan in the world frame,
//! accumulates them in bounded memory and spatial order ([`binner`]), writes the points as data
//! files and commits the session ([`lts_lake::Lake::commit_session`]). Nothing is committed
//! until every input has been read; bad input leaves the lake as it was.

pub mod binner;
pub mod inspect;
pub mod source;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use chrono::{DateTime, Utc};
use lts_core::{Aabb, LocalFrame, Pose, Progress, Scan, SessionId, SessionMap, SiteId, Unit};
use lts_lake::{CommitReport, Lake, PoseRow, SessionRecord, SkippedScan, SourceFile};
use rayon::prelude::*;

use crate::binner::{Binner, TileGroups};
use crate::source::{McapSource, ScanSink, SourceKind, Unplaced, WorldScan};

/// Why an ingest failed.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// A file could not be read or decoded.
    #[error(transparent)]
    Format(#[from] lts_formats::FormatError),
    /// The lake refused.
    #[error(transparent)]
    Lake(#[from] lts_lake::LakeError),
    /// The input is not usable as asked.
    #[error("{}: {message}", path.display())]
    Input {
        /// The file (or argument) at fault.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Spill files or similar could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

impl IngestError {
    /// An [`IngestError::Input`].
    pub fn input(path: &Path, message: impl Into<String>) -> Self {
        IngestError::Input {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

impl From<std::io::Error> for IngestError {
    fn from(source: std::io::Error) -> Self {
        IngestError::Io {
            path: PathBuf::from("spill"),
            source,
        }
    }
}

/// Result of this crate.
pub type Result<T, E = IngestError> = std::result::Result<T, E>;

/// What to ingest and how.
#[derive(Debug, Clone)]
pub struct IngestOptions {
    /// Site of the session.
    pub site: SiteId,
    /// Session id.
    pub session: SessionId,
    /// Recording time; default: the first scan's stamp (or the first file's modification time).
    pub recorded_at: Option<DateTime<Utc>>,
    /// MCAP: the PointCloud2 topic, when there are several.
    pub cloud_topic: Option<String>,
    /// MCAP: the pose topic (PoseStamped, Odometry or `/tf`), when there are several.
    pub pose_topic: Option<String>,
    /// KITTI / PCD / PLY scans: a KITTI pose file, one 3x4 pose per scan file, in order.
    pub poses_file: Option<PathBuf>,
    /// Voxel size for downsampling the session map; `None` keeps every point.
    pub voxel_m: Option<f64>,
    /// Replace the session if it exists.
    pub replace: bool,
    /// Points buffered in memory before the map spills to disk.
    pub memory_budget_points: usize,
    /// Points of a binary PLY or PCD map read at a time (the file is memory-mapped and read in
    /// chunks, so that a map of any size is held a chunk at a time).
    pub map_chunk_points: usize,
}

impl IngestOptions {
    /// Options with the defaults for everything but the ids.
    pub fn new(site: SiteId, session: SessionId) -> Self {
        Self {
            site,
            session,
            recorded_at: None,
            cloud_topic: None,
            pose_topic: None,
            poses_file: None,
            voxel_m: None,
            replace: false,
            memory_budget_points: std::env::var("LTS_INGEST_BUDGET_POINTS")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or(2 << 20),
            map_chunk_points: 1 << 20,
        }
    }
}

/// What an ingest did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct IngestSummary {
    /// Site.
    pub site: SiteId,
    /// Session.
    pub session: SessionId,
    /// Points stored.
    pub points: u64,
    /// Finite points read, less those without a return.
    pub input_points: u64,
    /// Points at exactly (0, 0, 0) in their file's coordinates, a driver's mark for no return:
    /// dropped.
    pub no_return: u64,
    /// Scans stored.
    pub scans: u32,
    /// Clouds not ingested.
    pub skipped: Vec<SkippedScan>,
    /// Seconds from start to commit.
    pub seconds: f64,
    /// Bytes read.
    pub input_bytes: u64,
    /// Bytes spilled to disk while accumulating.
    pub spilled_bytes: u64,
    /// What the commit did.
    pub commit: CommitReport,
}

impl IngestSummary {
    /// What was read, for a summary line: "1200 read", or "1200 read, 34 without a return left
    /// out".
    pub fn read_text(&self) -> String {
        match self.no_return {
            0 => format!("{} read", self.input_points),
            n => format!("{} read, {n} without a return left out", self.input_points),
        }
    }
}

struct Accumulator<'p> {
    frame: Option<LocalFrame>,
    binner: Binner,
    poses: Vec<PoseRow>,
    skipped: Vec<SkippedScan>,
    bbox: Aabb,
    first_stamp: Option<i64>,
    sensor_frame: Option<String>,
    progress: &'p dyn Progress,
    /// Scans read so far, and how many the sources hold (0: unknown).
    scans: (u64, u64),
    /// Points dropped as no-return marks.
    no_return: u64,
}

/// A scan moved into the site frame and grouped by tile, not yet binned.
struct Placed {
    groups: TileGroups,
    /// The box of its world coordinates.
    bbox: Aabb,
    /// Its points kept, and the no-return marks left out.
    points: usize,
    no_return: u64,
}

impl Placed {
    /// Moves `points` by `t` into the world and the site frame `frame`, leaving out the
    /// no-return marks, and groups them by tile as scan `scan` of `binner`.
    fn new(
        binner: &Binner,
        frame: LocalFrame,
        t: &Pose,
        points: &[[f64; 3]],
        intensity: Option<&[f32]>,
        scan: u32,
    ) -> Self {
        // Drivers write a no-return as a point at zero range, (0, 0, 0) in the sensor's
        // coordinates (an organised Ouster cloud: a seventh of a street scan): a knot of
        // thousands of copies that no surface holds. They are dropped and counted.
        let kept: (Vec<[f64; 3]>, Option<Vec<f32>>);
        let mut no_return = 0;
        let (points, intensity) = if points.par_iter().any(is_no_return) {
            let keep: Vec<usize> = (0..points.len())
                .filter(|&i| !is_no_return(&points[i]))
                .collect();
            no_return = (points.len() - keep.len()) as u64;
            kept = (
                keep.iter().map(|&i| points[i]).collect(),
                intensity.map(|v| keep.iter().map(|&i| v[i]).collect()),
            );
            (&kept.0[..], kept.1.as_deref())
        } else {
            (points, intensity)
        };
        // In parallel; the box of the world coordinates is the same whatever order they are
        // grown in.
        const PART: usize = 16 * 1024;
        let mut local = vec![[0f32; 3]; points.len()];
        let bbox = local
            .par_chunks_mut(PART)
            .zip(points.par_chunks(PART))
            .map(|(out, points)| {
                let mut bbox = Aabb::empty();
                for (o, p) in out.iter_mut().zip(points) {
                    let w = t * nalgebra::Point3::new(p[0], p[1], p[2]);
                    let w = [w.x, w.y, w.z];
                    bbox.grow(w);
                    *o = frame.to_local(w);
                }
                bbox
            })
            .reduce(Aabb::empty, |mut a, b| {
                a.union(&b);
                a
            });
        Placed {
            groups: binner.group(scan, &local, intensity),
            bbox,
            points: local.len(),
            no_return,
        }
    }
}

impl Accumulator<'_> {
    /// One more scan read (placed or skipped): the count beside the bar.
    fn count_scan(&mut self) {
        self.scans.0 += 1;
        let (n, total) = self.scans;
        if total > 0 {
            self.progress.status(&format!("scan {n}/{total}"));
        } else {
            self.progress.status(&format!("scan {n}"));
        }
    }

    /// The site frame: the one the site or an earlier scan gave, else one around this scan's
    /// pose `t`, or, for a scan without one (a world-frame map saved as PLY, PCD or KITTI),
    /// around its first finite point `first`, so that f32 keeps sub-millimetre precision with
    /// UTM-sized coordinates there too.
    fn frame_for(&mut self, t: &Pose, first: Option<[f64; 3]>) -> LocalFrame {
        *self.frame.get_or_insert_with(|| {
            let unposed = t.translation.vector == nalgebra::Vector3::zeros()
                && t.rotation == nalgebra::UnitQuaternion::identity();
            match (unposed, first) {
                (true, Some(p)) => LocalFrame::around(p),
                _ => LocalFrame::around(t.translation.vector.into()),
            }
        })
    }

    /// Moves `points` by `t` into the world and the site frame `frame` and bins them as scan
    /// `scan`, growing the session's box.
    fn place(
        &mut self,
        frame: LocalFrame,
        t: &Pose,
        points: &[[f64; 3]],
        intensity: Option<&[f32]>,
        scan: u32,
    ) -> Result<usize> {
        let placed = Placed::new(&self.binner, frame, t, points, intensity, scan);
        self.bin(placed)
    }

    /// Bins a placed scan (the scans in the order they are numbered) and grows the box;
    /// returns its points.
    fn bin(&mut self, placed: Placed) -> Result<usize> {
        self.no_return += placed.no_return;
        self.bbox.union(&placed.bbox);
        let points = placed.points;
        self.binner.add_groups(placed.groups)?;
        Ok(points)
    }

    /// [`ScanSink::scan`] for several scans at once: their frames in order, then each moved
    /// into the site frame and grouped by tile side by side, then binned and recorded in
    /// order. The same session as one scan at a time; small scans keep both cores busy.
    fn scans(&mut self, batch: Vec<WorldScan>) -> Result<()> {
        let base = self.poses.len();
        let frames: Vec<LocalFrame> = batch
            .iter()
            .map(|s| {
                let first = s
                    .scan
                    .points
                    .iter()
                    .find(|p| p.iter().all(|v| v.is_finite()))
                    .copied();
                self.frame_for(&s.world_from_points, first)
            })
            .collect();
        let binner = &self.binner;
        let placed: Vec<Placed> = batch
            .par_iter()
            .zip(frames)
            .enumerate()
            .map(|(k, (s, frame))| {
                let (points, intensity) = (&s.scan.points, s.scan.intensity.as_deref());
                let scan = (base + k) as u32;
                Placed::new(binner, frame, &s.world_from_points, points, intensity, scan)
            })
            .collect();
        for (k, (s, placed)) in batch.into_iter().zip(placed).enumerate() {
            let points = self.bin(placed)?;
            let scan = (base + k) as u32;
            self.record(scan, &s.scan, s.world_from_sensor, points, s.bytes);
        }
        Ok(())
    }

    /// Records scan `scan` (its `points` placed): its pose row, the first stamp and sensor
    /// frame, the progress.
    fn record(&mut self, scan: u32, s: &Scan, world_from_sensor: Pose, points: usize, bytes: u64) {
        let frame = self.frame.unwrap_or_else(LocalFrame::identity);
        let origin =
            nalgebra::Translation3::new(-frame.origin[0], -frame.origin[1], -frame.origin[2]);
        self.poses.push(PoseRow {
            scan,
            stamp_ns: s.stamp_ns,
            local_from_sensor: origin * world_from_sensor,
            points: points as u64,
        });
        self.first_stamp.get_or_insert(s.stamp_ns);
        if self.sensor_frame.is_none() {
            self.sensor_frame = Some(s.frame_id.clone());
        }
        self.progress.inc(bytes);
        self.count_scan();
    }

    /// A map read in parts ([`lts_formats::ply::PlyChunks`], [`lts_formats::pcd::PcdChunks`])
    /// as one scan: the same pose row, points, order and frame as [`ScanSink::scan`] of the
    /// whole map, a part in memory at a time. `header` is the scan without its points (stamp,
    /// frame id).
    fn scan_in_parts(
        &mut self,
        parts: impl Iterator<Item = Result<(Vec<[f64; 3]>, Option<Vec<f32>>)>>,
        header: Scan,
        world_from_points: Pose,
        world_from_sensor: Pose,
        bytes: u64,
    ) -> Result<()> {
        let scan = self.poses.len() as u32;
        let t = world_from_points;
        let mut points = 0;
        for part in parts {
            let (xyz, intensity) = part?;
            let Some(&first) = xyz.first() else {
                continue;
            };
            let frame = self.frame_for(&t, Some(first));
            points += self.place(frame, &t, &xyz, intensity.as_deref(), scan)?;
        }
        self.frame_for(&t, None);
        self.record(scan, &header, world_from_sensor, points, bytes);
        Ok(())
    }
}

impl ScanSink for Accumulator<'_> {
    fn scan(&mut self, s: WorldScan) -> Result<()> {
        self.scans(vec![s])
    }

    fn unplaced(&mut self, u: Unplaced) -> Result<()> {
        tracing::warn!(
            "{}: cloud {} (stamp {} ns) skipped: {}",
            u.file.display(),
            u.index,
            u.stamp_ns,
            u.reason
        );
        self.skipped.push(SkippedScan {
            index: u.index,
            stamp_ns: u.stamp_ns,
            reason: format!("{}: {}", u.file.display(), u.reason),
        });
        self.count_scan();
        Ok(())
    }
}

/// Whether `p`, in the coordinates its file gives, is a driver's mark for no return: exactly the
/// origin, zero range.
pub fn is_no_return(p: &[f64; 3]) -> bool {
    *p == [0.0; 3]
}

fn absolute(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}

/// Checks the inputs before any work: they exist, are files, have known formats, agree on kind.
fn check_inputs(files: &[PathBuf], opts: &IngestOptions) -> Result<Vec<SourceKind>> {
    if files.is_empty() {
        return Err(IngestError::input(
            Path::new("<files>"),
            "no input file given",
        ));
    }
    let mut kinds = Vec::with_capacity(files.len());
    for f in files {
        let meta = std::fs::metadata(f).map_err(|e| IngestError::Io {
            path: f.clone(),
            source: e,
        })?;
        if !meta.is_file() {
            return Err(IngestError::input(f, "not a file"));
        }
        if meta.len() == 0 {
            return Err(IngestError::input(f, "empty file"));
        }
        kinds.push(SourceKind::of(f)?);
    }
    let mcap = kinds.iter().filter(|k| **k == SourceKind::Mcap).count();
    if mcap > 0 && mcap != kinds.len() {
        return Err(IngestError::input(
            &files[0],
            "MCAP recordings cannot be mixed with PCD/PLY/KITTI files in one session",
        ));
    }
    if kinds.contains(&SourceKind::KittiBin) && opts.poses_file.is_none() && files.len() > 1 {
        return Err(IngestError::input(
            &files[0],
            "several KITTI .bin scans need a pose file (--poses FILE, one 3x4 pose a line)",
        ));
    }
    if let Some(v) = opts.voxel_m
        && !(v.is_finite() && v > 0.0)
    {
        return Err(IngestError::input(
            Path::new("--voxel"),
            format!("voxel size {v} must be > 0"),
        ));
    }
    Ok(kinds)
}

/// The sources of a session read into the binner, not yet written anywhere.
struct ReadSession<'p> {
    acc: Accumulator<'p>,
    frame_id: String,
    input_points: u64,
    total_bytes: u64,
    /// The spill folder and its lock, held until the points are written.
    _spill: (tempfile::TempDir, std::fs::File),
}

/// The site's frame (None for a new site) and where a session of it spills its points.
fn lake_inputs(lake: &Lake, opts: &IngestOptions) -> Result<(Option<LocalFrame>, PathBuf)> {
    let site_frame = lake.site_frame(&opts.site)?;
    let spill_root = match lake.local_root() {
        Some(r) => r.join("_lts").join("tmp"),
        None => std::env::temp_dir(),
    };
    Ok((site_frame, spill_root))
}

/// Reads `files` (checked by [`check_inputs`] as `kinds`) into a binner, in the site's frame
/// (`site_frame`; a new site's frame comes from the first pose, or the first point of an
/// unposed scan), spilling under `spill_root`.
fn read_session<'p>(
    site_frame: Option<LocalFrame>,
    spill_root: PathBuf,
    files: &[PathBuf],
    kinds: &[SourceKind],
    opts: &IngestOptions,
    progress: &'p dyn Progress,
) -> Result<ReadSession<'p>> {
    let total_bytes: u64 = files
        .iter()
        .map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0))
        .sum();

    std::fs::create_dir_all(&spill_root).map_err(|e| IngestError::Io {
        path: spill_root.clone(),
        source: e,
    })?;
    let spill = tempfile::Builder::new()
        .prefix("ingest-")
        .tempdir_in(&spill_root)
        .map_err(|e| IngestError::Io {
            path: spill_root.clone(),
            source: e,
        })?;
    // Held while the spill folder is in use: `lts vacuum` removes spill folders of dead ingests
    // only (the kernel drops the lock with its holder).
    let spill_lock_path = spill.path().join(".lock");
    let spill_lock = std::fs::File::create(&spill_lock_path).map_err(|e| IngestError::Io {
        path: spill_lock_path.clone(),
        source: e,
    })?;
    spill_lock.lock().map_err(|e| IngestError::Io {
        path: spill_lock_path,
        source: e,
    })?;
    let mut acc = Accumulator {
        frame: site_frame,
        binner: Binner::new(spill.path(), opts.memory_budget_points, opts.voxel_m),
        poses: Vec::new(),
        skipped: Vec::new(),
        bbox: Aabb::empty(),
        first_stamp: None,
        sensor_frame: None,
        progress,
        scans: (0, 0),
        no_return: 0,
    };

    let mut frame_id = String::from("map");
    if kinds[0] == SourceKind::Mcap {
        let mut total_clouds = 0;
        let mut sources = Vec::new();
        for f in files {
            let (src, plan) = McapSource::open(f, opts)?;
            total_clouds += plan.clouds.unwrap_or(0);
            if acc.frame.is_none()
                && let Some(p) = plan.first_pose
            {
                acc.frame = Some(LocalFrame::around(p.translation.vector.into()));
            }
            sources.push(src);
        }
        acc.scans.1 = total_clouds;
        progress.phase("reading", Some(total_bytes), Unit::Bytes);
        let (read, frame) = run_beside(&sources, acc)?;
        acc = read;
        if let Some(f) = frame {
            frame_id = f;
        }
    } else {
        let poses = match &opts.poses_file {
            Some(p) => {
                let poses = lts_formats::kitti::read_kitti_poses(p)?;
                if poses.len() != files.len() {
                    return Err(IngestError::input(
                        p,
                        format!(
                            "{} poses for {} scan files: need one pose per file",
                            poses.len(),
                            files.len()
                        ),
                    ));
                }
                Some(poses)
            }
            None => None,
        };
        acc.scans.1 = files.len() as u64;
        progress.phase("reading", Some(total_bytes), Unit::Bytes);
        for (k, (f, kind)) in files.iter().zip(kinds).enumerate() {
            let bytes = std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
            let stamp_ns = k as i64 * 100_000_000;
            // The points moved by the pose file's pose, else by none, the sensor at the
            // file's viewpoint.
            let placed = |viewpoint: Pose| match &poses {
                Some(p) => (p[k], p[k]),
                None => (Pose::identity(), viewpoint),
            };
            // A binary PLY or PCD map a chunk at a time.
            if let Some((chunks, viewpoint)) = source::map_chunks(f, *kind, opts.map_chunk_points)?
            {
                let (world_from_points, world_from_sensor) = placed(viewpoint);
                let parts = chunks.map(|c| Ok(source::scan_points(c?)));
                let header = Scan {
                    stamp_ns,
                    ..Scan::default()
                };
                acc.scan_in_parts(parts, header, world_from_points, world_from_sensor, bytes)?;
                continue;
            }
            let (mut scan, viewpoint) = match kind {
                SourceKind::KittiBin => (lts_formats::kitti::read_kitti_bin(f)?, Pose::identity()),
                other => source::read_point_file(f, *other)?,
            };
            scan.stamp_ns = stamp_ns;
            let (world_from_points, world_from_sensor) = placed(viewpoint);
            acc.scan(WorldScan {
                scan,
                world_from_points,
                world_from_sensor,
                bytes,
            })?;
        }
    }

    if acc.poses.is_empty() {
        let why = acc
            .skipped
            .first()
            .map(|s| format!(": {}", s.reason))
            .unwrap_or_default();
        return Err(IngestError::input(
            &files[0],
            format!(
                "no cloud could be ingested ({} skipped){why}",
                acc.skipped.len()
            ),
        ));
    }
    let input_points = acc.binner.added;
    if input_points == 0 {
        return Err(IngestError::input(
            &files[0],
            if acc.no_return > 0 {
                "no finite point with a return in the input (every point at (0, 0, 0))"
            } else {
                "no finite point in the input"
            },
        ));
    }

    Ok(ReadSession {
        acc,
        frame_id,
        input_points,
        total_bytes,
        _spill: (spill, spill_lock),
    })
}

/// A scan or a cloud left out, on its way from the decoding to the accumulator.
enum Item {
    Scan(WorldScan),
    Unplaced(Unplaced),
}

/// Hands the sources' scans to the accumulator on another thread, a few at a time.
struct Forward(std::sync::mpsc::SyncSender<Item>);

impl Forward {
    fn send(&self, item: Item) -> Result<()> {
        // The accumulator stopped: its own error is the one reported.
        self.0
            .send(item)
            .map_err(|_| IngestError::input(Path::new("<ingest>"), "the accumulator stopped"))
    }
}

impl ScanSink for Forward {
    fn scan(&mut self, scan: WorldScan) -> Result<()> {
        self.send(Item::Scan(scan))
    }

    fn unplaced(&mut self, u: Unplaced) -> Result<()> {
        self.send(Item::Unplaced(u))
    }
}

/// Runs the MCAP `sources` into `acc`: the decoding (chunk decompression, PointCloud2 fields,
/// poses) on this thread, the placing and binning of the scans on another, at most a few scans
/// between them, in the order they were read. Returns the accumulator and the last frame id the
/// sources named. An error of either side stops both.
fn run_beside<'p>(
    sources: &[McapSource],
    acc: Accumulator<'p>,
) -> Result<(Accumulator<'p>, Option<String>)> {
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Item>(8);
        let consumer = scope.spawn(move || -> Result<Accumulator<'p>> {
            let mut acc = acc;
            // The scans waiting when the accumulator gets to them are placed together
            // (`Accumulator::scans`), up to a few hundred thousand points.
            const BATCH_POINTS: usize = 1 << 18;
            let mut batch: Vec<WorldScan> = Vec::new();
            let mut points = 0;
            let mut next = rx.recv().ok();
            while let Some(item) = next {
                match item {
                    Item::Scan(s) => {
                        points += s.scan.points.len();
                        batch.push(s);
                    }
                    Item::Unplaced(u) => {
                        acc.scans(std::mem::take(&mut batch))?;
                        points = 0;
                        acc.unplaced(u)?;
                    }
                }
                next = if points < BATCH_POINTS {
                    rx.try_recv().ok()
                } else {
                    None
                };
                if next.is_none() {
                    acc.scans(std::mem::take(&mut batch))?;
                    points = 0;
                    next = rx.recv().ok();
                }
            }
            Ok(acc)
        });
        let mut sink = Forward(tx);
        let mut frame = None;
        let mut produced = Ok(());
        for src in sources {
            match src.run(&mut sink) {
                Ok(f) if !f.is_empty() => frame = Some(f),
                Ok(_) => {}
                Err(e) => {
                    produced = Err(e);
                    break;
                }
            }
        }
        drop(sink);
        let acc = consumer
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        produced.map(|()| (acc, frame))
    })
}

/// Drains `binner` (its tiles loaded, sorted and cut into chunks on a thread of its own) into
/// `write`, which gets the chunks in order, as many at a time as the thread pool has threads, to
/// encode them in parallel; the drain runs at most twice that many chunks ahead. An error of
/// either side stops both.
fn drain_beside(binner: Binner, mut write: impl FnMut(&[SessionMap]) -> Result<()>) -> Result<()> {
    let batch = rayon::current_num_threads().max(1);
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<SessionMap>(2 * batch);
        let drain = scope.spawn(move || {
            binner.drain::<IngestError>(|chunk| {
                tx.send(chunk).map_err(|_| {
                    IngestError::input(Path::new("<ingest>"), "the points writer stopped")
                })
            })
        });
        let mut written = Ok(());
        let mut chunks = Vec::with_capacity(batch);
        for chunk in rx.iter() {
            chunks.push(chunk);
            if chunks.len() == batch {
                written = write(&chunks);
                chunks.clear();
                if written.is_err() {
                    break;
                }
            }
        }
        if written.is_ok() && !chunks.is_empty() {
            written = write(&chunks);
        }
        drop(rx);
        let drained = drain
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        written?;
        drained.map(|_| ())
    })
}

/// Ingests `files` as one session of the lake.
pub fn ingest(
    lake: &Lake,
    files: &[PathBuf],
    opts: &IngestOptions,
    progress: &dyn Progress,
) -> Result<IngestSummary> {
    let start = Instant::now();
    let kinds = check_inputs(files, opts)?;
    if !opts.replace && lake.session(&opts.site, &opts.session)?.is_some() {
        return Err(lts_lake::LakeError::SessionExists {
            site: opts.site.clone(),
            session: opts.session.clone(),
        }
        .into());
    }
    let (site_frame, spill_root) = lake_inputs(lake, opts)?;
    // The sources are hashed beside the reading (a thread of its own, reading the files a second
    // time, mostly from the page cache), not after it.
    let stop_hashing = AtomicBool::new(false);
    let (read, sources) = std::thread::scope(|scope| {
        let hashing = scope.spawn(|| hash_sources(files, &kinds, &stop_hashing));
        let read = read_session(site_frame, spill_root, files, &kinds, opts, progress);
        if read.is_err() {
            stop_hashing.store(true, Ordering::Relaxed);
        }
        let sources = hashing
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        (read, sources)
    });
    let ReadSession {
        acc,
        frame_id,
        input_points,
        total_bytes,
        _spill,
    } = read?;
    let sources = sources?;
    tracing::debug!(
        seconds = start.elapsed().as_secs_f64(),
        points = input_points,
        "ingest: sources read and hashed"
    );
    if acc.no_return > 0 {
        tracing::info!(
            "{}: {} points at (0, 0, 0), the mark for no return, left out",
            files[0].display(),
            acc.no_return
        );
    }

    progress.status("writing points");
    let frame = acc.frame.unwrap_or_else(LocalFrame::identity);
    let spilled_bytes = acc.binner.spilled_bytes;
    let mut writer = lake.points_writer(&opts.site, &opts.session)?;
    drain_beside(acc.binner, |chunks| Ok(writer.write_chunks(chunks)?))?;
    let pending = writer.finish()?;
    tracing::debug!(
        seconds = start.elapsed().as_secs_f64(),
        files = pending.files(),
        "ingest: points written"
    );

    let recorded_at = match opts.recorded_at {
        Some(t) => t,
        None => recorded_at_default(acc.first_stamp, &files[0]),
    };
    let record = SessionRecord {
        site: opts.site.clone(),
        session: opts.session.clone(),
        recorded_at,
        ingested_at: Utc::now(),
        origin: frame.origin,
        frame_id,
        sensor_frame_id: acc.sensor_frame.clone().unwrap_or_default(),
        num_points: pending.rows,
        num_scans: acc.poses.len() as u32,
        num_input_points: input_points,
        voxel_m: opts.voxel_m,
        has_intensity: pending.has_intensity,
        bbox: acc.bbox,
        sources,
        skipped: acc.skipped.clone(),
        stages: Default::default(),
        points_version: -1,
    };
    progress.status("committing");
    let commit = lake.commit_session(record, pending.clone(), &acc.poses, opts.replace)?;
    drop(_spill);
    tracing::debug!(seconds = start.elapsed().as_secs_f64(), "ingest: committed");
    Ok(IngestSummary {
        site: opts.site.clone(),
        session: opts.session.clone(),
        points: pending.rows,
        input_points,
        no_return: acc.no_return,
        scans: acc.poses.len() as u32,
        skipped: acc.skipped,
        seconds: start.elapsed().as_secs_f64(),
        input_bytes: total_bytes,
        spilled_bytes,
        commit,
    })
}

/// The catalog's record of each source file: its absolute path, size, SHA-256 and format. Given
/// up once `stop` is set (the reading failed; the error is the reading's). One file after the
/// other, on the calling thread: it runs beside the reading, which has the thread pool.
fn hash_sources(
    files: &[PathBuf],
    kinds: &[SourceKind],
    stop: &AtomicBool,
) -> Result<Vec<SourceFile>> {
    files
        .iter()
        .zip(kinds)
        .map(|(f, k)| {
            let io = |e| IngestError::Io {
                path: f.clone(),
                source: e,
            };
            let sha256 = lts_lake::hash::sha256_file_unless(f, stop)
                .map_err(io)?
                .ok_or_else(|| IngestError::input(f, "hashing given up"))?;
            Ok(SourceFile {
                path: absolute(f).display().to_string(),
                size_bytes: std::fs::metadata(f).map(|m| m.len()).unwrap_or(0),
                sha256,
                format: k.name().to_owned(),
            })
        })
        .collect()
}

/// Damaged raw files of one session, as paths inside the points and poses tables.
#[derive(Debug, Clone, Default)]
pub struct RestoreTargets {
    /// Damaged points files.
    pub points: Vec<String>,
    /// Damaged poses files.
    pub poses: Vec<String>,
}

/// Reads a session's sources again, as [`ingest`] read them with `opts`, and puts back the
/// damaged files of `targets` that they reproduce bit for bit (nothing else is written and
/// nothing is committed: the lake's log already describes those files). Returns the paths
/// restored; a target missing from them was not reproduced (other sources or options).
pub fn restore(
    lake: &Lake,
    files: &[PathBuf],
    opts: &IngestOptions,
    targets: &RestoreTargets,
    progress: &dyn Progress,
) -> Result<Vec<String>> {
    let kinds = check_inputs(files, opts)?;
    let (site_frame, spill_root) = lake_inputs(lake, opts)?;
    let ReadSession { acc, _spill, .. } =
        read_session(site_frame, spill_root, files, &kinds, opts, progress)?;
    let mut restored = Vec::new();
    if !targets.points.is_empty() {
        progress.status("restoring points");
        let mut writer = lake.points_restorer(&opts.site, &opts.session, targets.points.clone())?;
        drain_beside(acc.binner, |chunks| Ok(writer.write_chunks(chunks)?))?;
        restored.extend(writer.finish()?.restored);
    }
    if !targets.poses.is_empty() {
        restored.extend(lake.restore_poses(
            &opts.site,
            &opts.session,
            &acc.poses,
            &targets.poses,
        )?);
    }
    Ok(restored)
}

/// The first scan's stamp when it is a plausible date (after 2000), else the file's mtime.
fn recorded_at_default(first_stamp: Option<i64>, file: &Path) -> DateTime<Utc> {
    const Y2000_NS: i64 = 946_684_800_000_000_000;
    if let Some(ns) = first_stamp.filter(|ns| *ns > Y2000_NS) {
        return DateTime::<Utc>::from_timestamp_nanos(ns);
    }
    std::fs::metadata(file)
        .and_then(|m| m.modified())
        .map(DateTime::<Utc>::from)
        .unwrap_or_else(|_| Utc::now())
}

/// A recording read as `lts ingest` reads it, in memory: the frame a new site would get, the
/// points in the order the lake would keep them, and the scans' poses.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The frame the points are in (world minus its origin).
    pub frame: LocalFrame,
    /// The points, as `Lake::read_points` would give them back after an ingest.
    pub map: lts_core::SessionMap,
    /// One row per scan, as `Lake::read_poses` would give them back.
    pub poses: Vec<PoseRow>,
}

/// Reads `files` as `lts ingest` would into a new site (the same readers, poses, voxel filter
/// and point order), without a lake: what `lts predict --input` scores, so that a session's own
/// recording is scored as the session is. Spills to the system's temporary folder.
pub fn read_recording(
    files: &[PathBuf],
    opts: &IngestOptions,
    progress: &dyn Progress,
) -> Result<Recording> {
    let kinds = check_inputs(files, opts)?;
    let ReadSession { acc, _spill, .. } =
        read_session(None, std::env::temp_dir(), files, &kinds, opts, progress)?;
    let frame = acc.frame.unwrap_or_else(LocalFrame::identity);
    let poses = acc.poses;
    let mut map = lts_core::SessionMap::default();
    acc.binner.drain::<IngestError>(|chunk| {
        map.extend(&chunk);
        Ok(())
    })?;
    Ok(Recording { frame, map, poses })
}

#[cfg(test)]
mod tests {
    use super::*;
    use lts_core::{NoProgress, PointSet, ScalarKind};
    use lts_formats::ply::{PlyEncoding, PlyWriteOptions, write_ply};

    #[test]
    fn a_map_read_in_chunks_is_the_map_read_whole() {
        // A world-frame map in UTM-sized coordinates, a non-finite point first (the frame comes
        // from the first finite one), with intensity. The ASCII copy is read whole; the binary one
        // in chunks of 333 rows (and in one chunk), and the same for PCD: the lake must hold the
        // same session.
        let dir = tempfile::tempdir().unwrap();
        let mut map = PointSet::default();
        let mut s = 7u64;
        let mut next = || {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (s >> 40) as f64 / (1u64 << 24) as f64
        };
        map.xyz.push([f64::NAN, 0.0, 0.0]);
        for _ in 0..5000 {
            map.xyz.push([
                650_000.0 + 80.0 * next(),
                5_800_000.0 + 60.0 * next(),
                40.0 + 5.0 * next(),
            ]);
        }
        let intensity = (0..map.xyz.len()).map(|i| (i % 97) as f64).collect();
        map.set_scalar("intensity", ScalarKind::F32, intensity);
        let write = |name: &str, encoding| {
            let f = dir.path().join(name);
            let opts = PlyWriteOptions {
                encoding,
                xyz_kind: ScalarKind::F64,
            };
            write_ply(&f, &map, &opts).unwrap();
            f
        };
        let ascii = write("map-ascii.ply", PlyEncoding::Ascii);
        let binary = write("map-binary.ply", PlyEncoding::BinaryLittleEndian);
        assert!(lts_formats::ply::ply_chunks(&ascii, 10).unwrap().is_none());
        let pcd = |name: &str, encoding| {
            let f = dir.path().join(name);
            lts_formats::pcd::write_pcd(&f, &map, encoding).unwrap();
            f
        };
        let pcd_ascii = pcd("map-ascii.pcd", lts_formats::pcd::PcdEncoding::Ascii);
        let pcd_binary = pcd("map-binary.pcd", lts_formats::pcd::PcdEncoding::Binary);
        assert!(
            lts_formats::pcd::pcd_chunks(&pcd_ascii, 10)
                .unwrap()
                .is_none()
        );

        let lake = Lake::open(dir.path().join("lake").to_str().unwrap()).unwrap();
        // A site each: each run chooses the site's frame.
        let run = |site: &str, file: &Path, chunk: usize| {
            let site = SiteId::new(site).unwrap();
            let session = SessionId::new("s0").unwrap();
            let mut opts = IngestOptions::new(site.clone(), session.clone());
            opts.map_chunk_points = chunk;
            opts.memory_budget_points = 1500;
            let sum = ingest(&lake, &[file.to_path_buf()], &opts, &NoProgress).unwrap();
            let rec = lake.session(&site, &session).unwrap().unwrap();
            let points = lake.read_points(&site, &session, None).unwrap();
            let poses = lake.read_poses(&site, &session, None).unwrap();
            (
                sum.points,
                sum.input_points,
                rec.origin,
                rec.bbox,
                points,
                poses,
            )
        };
        let whole = run("whole", &ascii, 0);
        assert_eq!(whole.0, 5000);
        assert_eq!(run("chunks", &binary, 333), whole);
        assert_eq!(run("one-chunk", &binary, 1 << 20), whole);
        assert_eq!(run("pcd-whole", &pcd_ascii, 0), whole);
        assert_eq!(run("pcd-chunks", &pcd_binary, 333), whole);
    }
    #[test]
    fn no_return_marks_are_left_out_and_the_intensities_stay_with_their_points() {
        // A scan as an Ouster driver writes it: every seventh point a no-return at (0, 0, 0),
        // its intensity -1. Ingested whole (ASCII) and in chunks (binary), and inspected.
        let dir = tempfile::tempdir().unwrap();
        let mut scan = PointSet::default();
        let mut intensity = Vec::new();
        for i in 0..1000 {
            let a = i as f64 * 0.05;
            if i % 7 == 3 {
                scan.xyz.push([0.0; 3]);
                intensity.push(-1.0);
            } else {
                scan.xyz
                    .push([(5.0 + a) * a.cos(), (5.0 + a) * a.sin(), 0.1 * a]);
                intensity.push(i as f64);
            }
        }
        let marks = intensity.iter().filter(|v| **v < 0.0).count();
        scan.set_scalar("intensity", ScalarKind::F32, intensity.clone());
        let lake = Lake::open(dir.path().join("lake").to_str().unwrap()).unwrap();
        let want: Vec<f32> = intensity
            .iter()
            .filter(|v| **v >= 0.0)
            .map(|v| *v as f32)
            .collect();
        for (k, encoding) in [
            lts_formats::pcd::PcdEncoding::Ascii,
            lts_formats::pcd::PcdEncoding::Binary,
        ]
        .into_iter()
        .enumerate()
        {
            let f = dir.path().join(format!("scan{k}.pcd"));
            lts_formats::pcd::write_pcd(&f, &scan, encoding).unwrap();
            let site = SiteId::new(format!("s{k}")).unwrap();
            let session = SessionId::new("a").unwrap();
            let mut opts = IngestOptions::new(site.clone(), session.clone());
            opts.map_chunk_points = 100;
            let sum = ingest(&lake, std::slice::from_ref(&f), &opts, &NoProgress).unwrap();
            assert_eq!(sum.no_return as usize, marks);
            assert_eq!(sum.points as usize, 1000 - marks);
            assert!(
                sum.read_text()
                    .contains(&format!("{marks} without a return"))
            );
            let points = lake.read_points(&site, &session, None).unwrap();
            let mut got = points.intensity.unwrap();
            got.sort_by(f32::total_cmp);
            assert_eq!(got, want, "{}", f.display());
            let check = crate::inspect::inspect(&f, &opts).unwrap();
            assert_eq!((check.points, check.no_return), (sum.points, sum.no_return));
            assert_eq!(check.sample.len(), 1000 - marks);
        }
    }
}
