//! Evaluation of stability scores against binary truth (1 = dynamic / unstable, 0 = stable).
//!
//! - [`roc`]: the ROC curve with tied scores handled exactly, its area, the G-mean-optimal
//!   threshold.
//! - [`classes`]: confusion counts after thresholding, IoU per class and mIoU, the static /
//!   dynamic / associated accuracy of stable-only maps, and RMSE of predictions against labels.
//! - [`matching`]: pairing the points of two files by nearest neighbour within a distance.

pub mod classes;
pub mod matching;
pub mod roc;

pub use classes::{Confusion, rmse};
pub use roc::{RocCurve, RocPoint};

/// Why metrics cannot be computed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EvalError {
    /// Scores and truth differ in length.
    #[error("{scores} scores for {truth} truth values")]
    LengthMismatch {
        /// Number of scores.
        scores: usize,
        /// Number of truth values.
        truth: usize,
    },
    /// A score is NaN.
    #[error("score {index} is NaN")]
    NaN {
        /// Its index.
        index: usize,
    },
    /// There is nothing to match against.
    #[error("no truth points to match against")]
    NoTruth,
    /// The truth has only one class, so a ROC curve does not exist.
    #[error("the truth has {positives} dynamic and {negatives} stable points: ROC needs both")]
    OneClass {
        /// Positives.
        positives: usize,
        /// Negatives.
        negatives: usize,
    },
}
