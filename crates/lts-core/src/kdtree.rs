//! A thin wrapper over kiddo 6's immutable k-d tree, for f32 and f64 points.
//!
//! Items are indices into the slice the tree was built from; distances are squared Euclidean.
//! Ties are kiddo's (no re-ordering here).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Why a tree could not be built.
#[derive(Debug, thiserror::Error)]
pub enum KdTreeError {
    /// No point to index.
    #[error("a k-d tree needs at least one point")]
    Empty,
    /// kiddo refused the points (the message is kiddo's).
    #[error("{0}")]
    Build(String),
}

/// A k-d tree over 3-D points of `A` (f32 or f64).
pub struct KdTree<A> {
    tree: ImmutableKdTree<A, 3>,
    len: usize,
}

impl<A> std::fmt::Debug for KdTree<A> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KdTree").field("len", &self.len).finish()
    }
}

impl<A> KdTree<A> {
    /// The number of points indexed.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never true (an empty slice is refused), for symmetry with [`KdTree::len`].
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// The same methods for f32 and f64 (kiddo's bounds are per scalar type).
macro_rules! kd_tree_for {
    ($a:ty) => {
        impl KdTree<$a> {
            /// Builds the tree (in parallel for large inputs). Fails on an empty slice.
            pub fn new(points: &[[$a; 3]]) -> Result<Self, KdTreeError> {
                if points.is_empty() {
                    return Err(KdTreeError::Empty);
                }
                // kiddo 6.3: `new_from_slice` and `new_from_slice_parallel` both build with the
                // default parallel-construction threshold, so they give the same tree.
                let tree = ImmutableKdTree::<$a, 3>::new_from_slice(points)
                    .map_err(|e| KdTreeError::Build(e.to_string()))?;
                Ok(Self {
                    tree,
                    len: points.len(),
                })
            }

            /// The nearest point: (index, squared distance).
            pub fn nearest(&self, q: &[$a; 3]) -> (usize, $a) {
                let r = self
                    .tree
                    .query(q)
                    .nearest_one::<SquaredEuclidean<$a>>()
                    .execute();
                (r.item as usize, r.distance)
            }

            /// The `k` nearest points, nearest first: (index, squared distance).
            pub fn knn(&self, q: &[$a; 3], k: usize) -> Vec<(usize, $a)> {
                let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
                    return Vec::new();
                };
                self.tree
                    .query(q)
                    .nearest_n::<SquaredEuclidean<$a>>(k)
                    .execute()
                    .into_iter()
                    .map(|r| (r.item as usize, r.distance))
                    .collect()
            }

            /// The points within `radius` (not squared), unordered: (index, squared distance).
            pub fn within(&self, q: &[$a; 3], radius: $a) -> Vec<(usize, $a)> {
                self.tree
                    .query(q)
                    .within::<SquaredEuclidean<$a>>(radius * radius)
                    .execute()
                    .into_iter()
                    .map(|r| (r.item as usize, r.distance))
                    .collect()
            }
        }
    };
}

kd_tree_for!(f32);
kd_tree_for!(f64);

#[cfg(test)]
mod tests {
    use super::*;

    fn brute<A: Copy + Into<f64>>(pts: &[[A; 3]], q: [A; 3]) -> Vec<(usize, f64)> {
        let mut d: Vec<(usize, f64)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let s: f64 = (0..3).map(|k| (p[k].into() - q[k].into()).powi(2)).sum();
                (i, s)
            })
            .collect();
        d.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        d
    }

    #[test]
    fn queries_agree_with_brute_force() {
        let pts: Vec<[f64; 3]> = (0..500)
            .map(|i| {
                let t = i as f64 * 0.37;
                [t.sin() * 10.0, (t * 1.3).cos() * 10.0, (i % 11) as f64]
            })
            .collect();
        let tree = KdTree::<f64>::new(&pts).expect("tree");
        assert_eq!(tree.len(), 500);
        let q = [0.5, -1.0, 3.0];
        let b = brute(&pts, q);
        assert_eq!(tree.nearest(&q).0, b[0].0);
        let k: Vec<usize> = tree.knn(&q, 5).into_iter().map(|r| r.0).collect();
        assert_eq!(k, b[..5].iter().map(|r| r.0).collect::<Vec<_>>());
        assert!(tree.knn(&q, 0).is_empty());
        assert_eq!(tree.knn(&q, 10_000).len(), 500);
        let mut w: Vec<usize> = tree.within(&q, 3.0).into_iter().map(|r| r.0).collect();
        w.sort_unstable();
        let mut e: Vec<usize> = b.iter().filter(|r| r.1 <= 9.0).map(|r| r.0).collect();
        e.sort_unstable();
        assert_eq!(w, e);

        let p32: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|v| v as f32)).collect();
        let t32 = KdTree::<f32>::new(&p32).expect("tree");
        let q32 = q.map(|v| v as f32);
        assert_eq!(t32.nearest(&q32).0, brute(&p32, q32)[0].0);
    }

    #[test]
    fn empty_input_is_refused() {
        assert!(matches!(KdTree::<f32>::new(&[]), Err(KdTreeError::Empty)));
        assert!(matches!(KdTree::<f64>::new(&[]), Err(KdTreeError::Empty)));
    }
}
