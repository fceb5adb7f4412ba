//! The error of this crate.

/// An input that cannot be processed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PrepError {
    /// The cloud has no points where some are required.
    #[error("empty point cloud ({what})")]
    Empty {
        /// Which input was empty.
        what: &'static str,
    },
    /// The cloud has fewer points than the operation needs.
    #[error("too few points: {got}, at least {need} needed ({what})")]
    TooFewPoints {
        /// Points given.
        got: usize,
        /// Points needed.
        need: usize,
        /// What needed them.
        what: &'static str,
    },
    /// A point has a NaN or infinite coordinate.
    #[error("point {index} has a non-finite coordinate")]
    NonFinite {
        /// Its index in the input.
        index: usize,
    },
    /// A parameter is out of its range.
    #[error("invalid parameter: {0}")]
    InvalidParam(String),
    /// The spatial index could not be built.
    #[error("spatial index: {0}")]
    Index(String),
    /// A per-point input has a length that does not match the points.
    #[error("length mismatch: {what} has {got} entries for {expected} points")]
    LengthMismatch {
        /// Which input.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The number of points.
        expected: usize,
    },
}
