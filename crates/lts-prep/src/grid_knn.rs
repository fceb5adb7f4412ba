//! The k nearest neighbours of every point of a cloud among its own points, exact, on a grid.
//!
//! Normals and the outlier filter ask the same question of every point of a session; a k-d tree
//! answers each query alone, descending from the root. Here the points are binned in cubic cells
//! as wide as the k-th neighbour distance of most points (measured on a sample), and all the
//! queries of a cell share one list of candidates: the points of the 27 cells around it. A
//! query's answer is the `k` candidates nearest to it, nearest first, ties by index (only the
//! candidates within reach of the previous query's answer are ordered); it is kept when its k-th
//! distance is below the distance from the query to the outside of those 27 cells, where no
//! point could be nearer. Otherwise (sparse places, the edges of the cloud) and in cells with
//! too many candidates, the k-d tree answers. Both give the same neighbours, up to the choice
//! between points at exactly the same distance. On a 2.6 M-point session this took the normals
//! from 12.0 s to 4.5 s and the outlier filter's distances from 2.8 s to 1.4 s.

use std::cmp::Ordering;

// `dist2` sums as kiddo's `SquaredEuclidean` does: the same bits as the tree's distances.
use lts_core::dist2;
use lts_core::voxel::VoxelMap;
use rayon::prelude::*;

use crate::knn::Tree;

/// Queries whose k-th neighbour distance is measured to size the cells.
const SIZING_SAMPLE: usize = 2000;
/// The cells are as wide as the k-th neighbour distance of this share of the sample: those
/// queries, and any nearer, are answered on the grid.
const SIZING_QUANTILE: f64 = 0.9;
/// A cell whose block holds more candidates than this leaves its queries to the k-d tree (a
/// dense knot of points, where distances to every candidate would cost more than the tree).
const MAX_CANDIDATES: usize = 4096;

/// Orders neighbours by squared distance, then by index.
fn by_distance(a: &(usize, f32), b: &(usize, f32)) -> Ordering {
    a.1.total_cmp(&b.1).then(a.0.cmp(&b.0))
}

/// The cell edge for `k` neighbours: the [`SIZING_QUANTILE`] of the k-th neighbour distance
/// over an even sample of the queries; `None` when that gives no usable grid (duplicates).
fn cell_edge(points: &[[f32; 3]], tree: &Tree, k: usize) -> Option<f64> {
    let stride = points.len().div_ceil(SIZING_SAMPLE).max(1);
    let mut kth: Vec<f64> = points
        .par_iter()
        .step_by(stride)
        .map(|q| {
            tree.knn(q, k)
                .last()
                .map_or(0.0, |&(_, d2)| f64::from(d2).sqrt())
        })
        .collect();
    if kth.is_empty() {
        return None;
    }
    let at = ((kth.len() - 1) as f64 * SIZING_QUANTILE).round() as usize;
    let (_, c, _) = kth.select_nth_unstable_by(at, f64::total_cmp);
    (c.is_finite() && *c > 1e-6).then_some(*c)
}

/// Calls `f(i, neighbours)` for every point `i` of `points` with its `k` nearest points (the
/// point itself included, at most all of them), nearest first as `(index, squared distance)`,
/// and returns the results in point order. `tree` is a k-d tree over exactly `points`. Runs in
/// parallel.
pub(crate) fn map_knn<R, F>(points: &[[f32; 3]], tree: &Tree, k: usize, f: F) -> Vec<R>
where
    R: Send + Copy + Default,
    F: Fn(usize, &[(usize, f32)]) -> R + Sync,
{
    let n = points.len();
    let k = k.min(n);
    let from_tree = |i: usize| {
        let mut nn = tree.knn(&points[i], k);
        nn.sort_by(by_distance);
        f(i, &nn)
    };
    let Some(cell) = (k > 0).then(|| cell_edge(points, tree, k)).flatten() else {
        return (0..n).into_par_iter().map(from_tree).collect();
    };
    // Keys as i32 (16 bytes a point with its index): a grid too fine for them is left to the tree.
    let reach = points
        .par_iter()
        .map(|p| p.iter().fold(0.0f64, |m, v| m.max(f64::from(*v).abs())))
        .reduce(|| 0.0, f64::max);
    if reach / cell >= f64::from(1u32 << 30) {
        return (0..n).into_par_iter().map(from_tree).collect();
    }
    let key_of =
        |p: &[f32; 3]| -> [i32; 3] { [0, 1, 2].map(|a| (f64::from(p[a]) / cell).floor() as i32) };
    // The points in cell order: runs of equal keys.
    let mut order: Vec<([i32; 3], u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| (key_of(p), i as u32))
        .collect();
    order.par_sort_unstable();
    let mut cells: Vec<([i32; 3], usize, usize)> = Vec::new();
    for (at, (key, _)) in order.iter().enumerate() {
        match cells.last_mut() {
            Some(last) if last.0 == *key => last.2 = at + 1,
            _ => cells.push((*key, at, at + 1)),
        }
    }
    let wide = |k: [i32; 3]| k.map(i64::from);
    let mut index: VoxelMap<usize> = VoxelMap::default();
    index.reserve(cells.len());
    for (c, (key, _, _)) in cells.iter().enumerate() {
        index.insert(wide(*key), c);
    }
    let fallback = std::sync::atomic::AtomicUsize::new(0);
    let candidates = std::sync::atomic::AtomicUsize::new(0);
    // The answers in cell order (that of `order`), cell by cell.
    let answers: Vec<R> = cells
        .par_iter()
        .flat_map_iter(|&(key, start, end)| {
            let mut cand: Vec<usize> = Vec::new();
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let nb = [0, 1, 2].map(|a| i64::from(key[a]) + [dx, dy, dz][a]);
                        if let Some(&c) = index.get(&nb) {
                            let (s, e) = (cells[c].1, cells[c].2);
                            cand.extend(order[s..e].iter().map(|&(_, j)| j as usize));
                        }
                    }
                }
            }
            let queries = order[start..end].iter().map(|&(_, i)| i as usize);
            let mut got: Vec<R> = Vec::with_capacity(end - start);
            candidates.fetch_add(
                cand.len() * (end - start),
                std::sync::atomic::Ordering::Relaxed,
            );
            if cand.len() > MAX_CANDIDATES {
                fallback.fetch_add(end - start, std::sync::atomic::Ordering::Relaxed);
                got.extend(queries.map(from_tree));
                return got;
            }
            let whole = cand.len() == n;
            // The block's faces: a point outside it is at least this far on some axis.
            let lo = key.map(|v| (f64::from(v) - 1.0) * cell);
            let hi = key.map(|v| (f64::from(v) + 2.0) * cell);
            let slack = cell * 1e-4;
            let cand_xyz: Vec<[f32; 3]> = cand.iter().map(|&j| points[j]).collect();
            let mut buf: Vec<(usize, f32)> = Vec::with_capacity(cand.len());
            // The previous query and its k-th distance among the candidates: by the triangle
            // inequality, this query's k nearest candidates are no farther than that distance
            // plus the step between the two, so the others need not be ordered.
            let mut prev: Option<([f32; 3], f32)> = None;
            got.extend(queries.map(|i| {
                let q = &points[i];
                buf.clear();
                if let Some((pq, dk)) = prev {
                    let b = dk + dist2(*q, pq).sqrt();
                    let b2 = b * b * (1.0 + 1e-5) + f32::MIN_POSITIVE;
                    buf.extend(cand.iter().zip(&cand_xyz).filter_map(|(&j, p)| {
                        let d = dist2(*q, *p);
                        (d <= b2).then_some((j, d))
                    }));
                }
                if buf.len() < k {
                    buf.clear();
                    buf.extend(cand.iter().zip(&cand_xyz).map(|(&j, p)| (j, dist2(*q, *p))));
                }
                if buf.len() > k {
                    buf.select_nth_unstable_by(k - 1, by_distance);
                    buf.truncate(k);
                }
                buf.sort_unstable_by(by_distance);
                if buf.len() == k {
                    prev = Some((*q, buf[k - 1].1.sqrt()));
                }
                let inside = whole || {
                    let margin = (0..3)
                        .map(|a| {
                            let v = f64::from(q[a]);
                            (v - lo[a]).min(hi[a] - v)
                        })
                        .fold(f64::INFINITY, f64::min)
                        - slack;
                    buf.len() == k && f64::from(buf[k - 1].1).sqrt() < margin
                };
                if !inside {
                    fallback.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                if inside { f(i, &buf) } else { from_tree(i) }
            }));
            got
        })
        .collect();
    tracing::debug!(
        points = n,
        k,
        cell,
        cells = cells.len(),
        from_tree = fallback.into_inner(),
        mean_candidates = candidates.into_inner() as f64 / n as f64,
        "k nearest on a grid"
    );
    drop((cells, index));
    let mut out = vec![R::default(); n];
    for ((_, i), r) in order.into_iter().zip(answers) {
        out[i as usize] = r;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use lts_core::rng::SplitMix64 as Rng;

    fn brute(points: &[[f32; 3]], i: usize, k: usize) -> Vec<(usize, f32)> {
        let mut all: Vec<(usize, f32)> = points
            .iter()
            .enumerate()
            .map(|(j, p)| (j, dist2(points[i], *p)))
            .collect();
        if all.len() > k {
            all.select_nth_unstable_by(k - 1, by_distance);
            all.truncate(k);
        }
        all.sort_by(by_distance);
        all
    }

    /// A plane of points about 2 cm apart, a dense knot, a few far points, a wall.
    fn cloud(seed: u64) -> Vec<[f32; 3]> {
        let mut r = Rng::new(seed);
        let mut pts: Vec<[f32; 3]> = (0..2000)
            .map(|_| [r.range(0.0, 2.0) as f32, r.range(0.0, 1.5) as f32, 0.0])
            .collect();
        pts.extend((0..800).map(|_| {
            [
                1.0 + r.range(0.0, 0.05) as f32,
                0.7 + r.range(0.0, 0.05) as f32,
                r.range(0.0, 0.05) as f32,
            ]
        }));
        pts.extend((0..30).map(|_| {
            [
                r.range(-20.0, 20.0) as f32,
                r.range(-20.0, 20.0) as f32,
                r.range(0.0, 5.0) as f32,
            ]
        }));
        pts.extend((0..700).map(|_| [2.0, r.range(0.0, 1.5) as f32, r.range(0.0, 1.0) as f32]));
        pts
    }

    #[test]
    fn every_answer_equals_brute_force() {
        let pts = cloud(5);
        let tree = Tree::new(&pts).unwrap();
        for k in [1, 2, 8, 20] {
            let got: Vec<[f32; 2]> = map_knn(&pts, &tree, k, |i, nn| {
                let want = brute(&pts, i, k);
                assert_eq!(nn, &want[..], "point {i}, k {k}");
                [nn.len() as f32, nn[nn.len() - 1].1]
            });
            assert_eq!(got.len(), pts.len());
            assert!(got.iter().all(|g| g[0] == k as f32));
        }
    }

    #[test]
    fn points_on_a_line_and_duplicates_are_answered_too() {
        // Rings of a spinning sensor: dense along, sparse across; and every point twice.
        let mut pts: Vec<[f32; 3]> = (0..1500)
            .map(|i| {
                let ring = (i / 300) as f32;
                let t = (i % 300) as f32 * 0.021;
                [t.cos() * (5.0 + ring), t.sin() * (5.0 + ring), 0.013 * ring]
            })
            .collect();
        let tree = Tree::new(&pts).unwrap();
        map_knn(&pts, &tree, 12, |i, nn| {
            assert_eq!(nn, &brute(&pts, i, 12)[..], "point {i}");
        });
        pts.extend_from_slice(&pts.clone());
        let tree = Tree::new(&pts).unwrap();
        map_knn(&pts, &tree, 12, |i, nn| {
            // Between two copies the order of equal distances is the grid's or the tree's:
            // the distances are the same.
            let want: Vec<f32> = brute(&pts, i, 12).iter().map(|n| n.1).collect();
            let got: Vec<f32> = nn.iter().map(|n| n.1).collect();
            assert_eq!(got, want, "point {i}");
        });
    }

    #[test]
    fn fewer_points_than_k_give_them_all() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]];
        let tree = Tree::new(&pts).unwrap();
        let got = map_knn(&pts, &tree, 20, |_, nn| nn.len());
        assert_eq!(got, vec![3, 3, 3]);
    }
}
