//! The k-d tree of lts-core over f32 points, with its errors as [`PrepError`]s.

use lts_core::kdtree::{KdTree, KdTreeError};

use crate::PrepError;

/// A k-d tree over f32 points; items are indices into the slice it was built from.
pub(crate) type Tree = KdTree<f32>;

impl From<KdTreeError> for PrepError {
    fn from(e: KdTreeError) -> Self {
        match e {
            KdTreeError::Empty => PrepError::Empty { what: "k-d tree" },
            KdTreeError::Build(message) => PrepError::Index(message),
        }
    }
}
