//! Readers and writers of the LiDAR formats lts ingests and exports.
//!
//! - [`pcd`]: Point Cloud Library files, ascii, binary and binary_compressed (LZF, see [`lzf`]).
//! - [`ply`]: Stanford PLY, ascii and binary in both byte orders.
//! - [`kitti`]: KITTI Velodyne `.bin` scans and KITTI pose files.
//! - [`ros2`]: CDR-encoded ROS 2 messages (`sensor_msgs/msg/PointCloud2`, `geometry_msgs/msg/PoseStamped`,
//!   `nav_msgs/msg/Odometry`, `tf2_msgs/msg/TFMessage`) and a transform buffer for `/tf`.
//! - [`mcap_ros2`]: reading ROS 2 recordings from MCAP files, and writing them.
//! - [`raster`]: PNG images (top-down maps, figures).
//! - [`exercise`]: every reader driven over untrusted bytes, for the fuzz targets and the
//!   hostile-input tests.
//!
//! Every reader returns a [`FormatError`] that names the file and the problem; none panics on bad
//! input, and none allocates more than the input's size justifies (claimed counts and lengths are
//! checked against the bytes that follow them first). `tests/hostile_input.rs` checks this with
//! thousands of mutated inputs per reader, and `fuzz/` holds cargo-fuzz targets for longer runs.
//! Every writer writes atomically (temporary file, fsync, rename).

use std::path::{Path, PathBuf};

pub mod exercise;
pub mod kitti;
pub mod lzf;
pub mod mcap_ros2;
pub mod pcd;
pub mod ply;
pub mod raster;
pub mod ros2;

/// An error reading or writing a file, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// The operating system refused (missing file, permissions, disk full...).
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file's content is not what its format requires.
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, in one line.
        message: String,
    },
    /// The file is valid but uses something lts does not read.
    #[error("{}: unsupported: {message}", path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// What is not supported, in one line.
        message: String,
    },
}

impl FormatError {
    /// An [`FormatError::Io`] for `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        FormatError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// An [`FormatError::Invalid`] for `path`.
    pub fn invalid(path: &Path, message: impl Into<String>) -> Self {
        FormatError::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// An [`FormatError::Unsupported`] for `path`.
    pub fn unsupported(path: &Path, message: impl Into<String>) -> Self {
        FormatError::Unsupported {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            FormatError::Io { path, .. }
            | FormatError::Invalid { path, .. }
            | FormatError::Unsupported { path, .. } => path,
        }
    }
}

/// Result of this crate.
pub type Result<T, E = FormatError> = std::result::Result<T, E>;

/// Maps `file` into memory.
#[allow(unsafe_code)]
pub(crate) fn map_file(file: &std::fs::File) -> std::io::Result<memmap2::Mmap> {
    // SAFETY: the file is opened read-only and lts never modifies a recording while reading it;
    // the map is only read through bounds-checked slices. (Another process truncating the file
    // meanwhile could still fault the reader; recordings are treated as immutable inputs.)
    unsafe { memmap2::Mmap::map(file) }
}

/// The rows of a file read a chunk at a time: which come next. A file of no rows gives one empty
/// chunk (which still names the fields).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ChunkRows {
    next: u64,
    total: u64,
    chunk: u64,
    started: bool,
}

impl ChunkRows {
    /// `total` rows, `chunk` (at least one) at a time.
    pub(crate) fn new(total: u64, chunk: usize) -> Self {
        Self {
            next: 0,
            total,
            chunk: chunk.max(1) as u64,
            started: false,
        }
    }

    /// The next chunk's first row and row count; `None` after the last.
    pub(crate) fn take(&mut self) -> Option<(u64, u64)> {
        let rows = self.chunk.min(self.total - self.next);
        let first = self.next;
        self.next += rows;
        let started = std::mem::replace(&mut self.started, true);
        (rows > 0 || !started).then_some((first, rows))
    }
}

/// A file mapped into memory for a reader of chunks, with its path for errors.
pub(crate) struct MappedFile {
    pub(crate) map: memmap2::Mmap,
    pub(crate) path: PathBuf,
}

impl std::fmt::Debug for MappedFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The bytes are not worth printing.
        write!(
            f,
            "{} ({} bytes mapped)",
            self.path.display(),
            self.map.len()
        )
    }
}

impl MappedFile {
    /// Maps the file at `path`; an empty file is an error saying it is not a `what` (as the
    /// whole-file parsers say).
    pub(crate) fn open(path: &Path, what: &str) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
        let len = file.metadata().map_err(|e| FormatError::io(path, e))?.len();
        if len == 0 {
            let message = format!("empty file, not a {what}");
            return Err(FormatError::invalid(path, message));
        }
        let map = map_file(&file).map_err(|e| FormatError::io(path, e))?;
        Ok(Self {
            map,
            path: path.to_path_buf(),
        })
    }
}

/// Damaged copies of `good` (tests): its truncations every `step` bytes, then `flips` copies with
/// one byte changed, where and to what drawn by a xorshift from `seed`.
#[cfg(test)]
pub(crate) fn damaged(good: &[u8], step: usize, flips: usize, mut seed: u64) -> Vec<Vec<u8>> {
    let mut out: Vec<Vec<u8>> = (0..good.len())
        .step_by(step.max(1))
        .map(|c| good[..c].to_vec())
        .collect();
    for _ in 0..flips {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        let mut b = good.to_vec();
        let i = (seed as usize) % b.len();
        b[i] = (seed >> 40) as u8;
        out.push(b);
    }
    out
}

/// Writes each of `variants` to `file` and checks that reading it in chunks (`chunks`, `None`
/// when not read in chunks) never panics, fails where the whole read (`whole`) fails, and
/// otherwise gives the same points (tests).
#[cfg(test)]
pub(crate) fn chunks_agree(
    file: &Path,
    variants: Vec<Vec<u8>>,
    whole: impl Fn(&Path) -> Result<Vec<[f64; 3]>>,
    chunks: impl Fn(&Path) -> Result<Option<Box<dyn Iterator<Item = Result<lts_core::PointSet>>>>>,
) {
    let bits = |v: &[[f64; 3]]| v.iter().map(|q| q.map(f64::to_bits)).collect::<Vec<_>>();
    for b in variants {
        std::fs::write(file, &b).unwrap();
        let chunked = chunks(file).and_then(|c| match c {
            Some(c) => c
                .collect::<Result<Vec<_>>>()
                .map(|v| Some(concat(v.into_iter().map(Ok)))),
            None => Ok(None),
        });
        match (whole(file), chunked) {
            (Ok(w), Ok(Some(c))) => assert_eq!(bits(&c.xyz), bits(&w)),
            (Err(_), Ok(Some(_))) => panic!("chunks read a file the whole read refuses"),
            (Ok(_), Err(e)) => panic!("chunks refuse a file the whole read reads: {e}"),
            _ => {}
        }
    }
}

/// The chunks of a reader of chunks put back together (tests): every chunk must carry the same
/// fields, in the same order.
#[cfg(test)]
pub(crate) fn concat(
    chunks: impl Iterator<Item = Result<lts_core::PointSet>>,
) -> lts_core::PointSet {
    let mut all = lts_core::PointSet::default();
    for (k, c) in chunks.enumerate() {
        let c = c.unwrap();
        all.xyz.extend(c.xyz);
        if k == 0 {
            all.scalars = c.scalars;
            continue;
        }
        assert_eq!(all.scalars.len(), c.scalars.len());
        for (a, b) in all.scalars.iter_mut().zip(c.scalars) {
            assert_eq!((&a.name, a.kind), (&b.name, b.kind));
            a.values.extend(b.values);
        }
    }
    all
}

/// Reads a whole file, mapping the error to one that names it.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| FormatError::io(path, e))
}
