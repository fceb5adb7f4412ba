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

/// Reads a whole file, mapping the error to one that names it.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| FormatError::io(path, e))
}
