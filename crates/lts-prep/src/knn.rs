//! A thin wrapper over kiddo 6's immutable k-d tree.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::{PrepError, Result};

/// A k-d tree over f32 points; items are indices into the slice it was built from.
pub(crate) struct Tree {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl Tree {
    /// Builds the tree (in parallel for large inputs). Fails on an empty slice.
    pub(crate) fn new(points: &[[f32; 3]]) -> Result<Self> {
        if points.is_empty() {
            return Err(PrepError::Empty { what: "k-d tree" });
        }
        let tree = ImmutableKdTree::<f32, 3>::new_from_slice_parallel(points)
            .map_err(|e| PrepError::Index(e.to_string()))?;
        Ok(Self {
            tree,
            len: points.len(),
        })
    }

    /// The nearest point: (index, squared distance).
    pub(crate) fn nearest(&self, q: &[f32; 3]) -> (usize, f32) {
        let r = self
            .tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (r.item as usize, r.distance)
    }

    /// The `k` nearest points, nearest first: (index, squared distance).
    pub(crate) fn knn(&self, q: &[f32; 3], k: usize) -> Vec<(usize, f32)> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return Vec::new();
        };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }

    /// The points within `radius` (not squared), unordered: (index, squared distance).
    pub(crate) fn within(&self, q: &[f32; 3], radius: f32) -> Vec<(usize, f32)> {
        self.tree
            .query(q)
            .within::<SquaredEuclidean<f32>>(radius * radius)
            .execute()
            .into_iter()
            .map(|r| (r.item as usize, r.distance))
            .collect()
    }
}
