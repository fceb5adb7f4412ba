//! The k nearest neighbours of every point of a cloud among its own points, exact, on a grid.
//!
//! Normals and the outlier filter ask the same question of every point of a session; a k-d tree
//! answers each query alone, descending from the root. Here the points are binned in cubic cells
//! as wide as the k-th neighbour distance of most points (measured on a sample), and all the
//! queries of a cell share one list of candidates: the points of the 27 cells around it. A
//! query's answer is the `k` candidates nearest to it, nearest first, ties by index (only the
//! candidates within reach of the previous query's answer are ordered); it is kept when its k-th
//! distance is below the distance from the query to the outside of those 27 cells, where no
//! point could be nearer. On a 2.6 M-point session this took the normals from 12.0 s to 4.5 s and
//! the outlier filter's distances from 2.8 s to 1.4 s.
//!
//! A cell whose 27 cells hold many more candidates than `k` (the ground near a spinning sensor,
//! whose density falls with the square of the range, so one cell size cannot suit a single scan)
//! is split in eight, and each half-width cell's queries are answered from the candidates of its
//! own 27 cells, which lie among its parent's; so on down, each level keeping what it answers
//! exactly and handing the rest back to the level above. What no level answers (sparse places,
//! the edges of the cloud) is tried once more on the 125 cells within two cells of its own,
//! unless they hold more than [`MAX_CANDIDATES`]; on an 8.2 M-point session that left the k-d
//! tree 120 k of the normals' queries instead of 646 k. What is left (knots of duplicates, the
//! sparsest places) the k-d tree answers. Both give the same neighbours, up to the choice between
//! points at exactly the same distance.

use std::cmp::Ordering;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

// `dist2` sums as kiddo's `SquaredEuclidean` does: the same bits as the tree's distances.
use lts_core::dist2;
use lts_core::voxel::{VoxelGrid, VoxelMap, VoxelRounding};
use rayon::prelude::*;

use crate::knn::Tree;

/// Queries whose k-th neighbour distance is measured to size the cells.
const SIZING_SAMPLE: usize = 2000;
/// The cells are as wide as the k-th neighbour distance of this share of the sample: those
/// queries, and any nearer, are answered on the grid.
const SIZING_QUANTILE: f64 = 0.9;
/// A block of candidates more than this many times `k` is split (on a surface the k-th
/// neighbour then lies within half a cell, so the half-width cells answer most queries).
const SPLIT_FACTOR: usize = 32;
/// Cells with fewer queries than this are not split: binning the candidates would cost more than
/// it saves.
const SPLIT_MIN_QUERIES: usize = 4;
/// Levels of halving below the first grid (cells down to 1/256 of its width).
const MAX_DEPTH: u32 = 8;
/// A block holding more candidates than this leaves its queries to the level above, or the k-d
/// tree (a knot of duplicates, where no split thins it out).
const MAX_CANDIDATES: usize = 4096;
/// The cells are answered in this many batches, each put in place before the next, so that the
/// answers waiting to be placed are a sixteenth of the cloud's.
const ANSWER_BATCHES: usize = 16;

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

/// Orders points by x, then y, then z: points at the same place are neighbours.
fn by_place(a: &[f32; 3], b: &[f32; 3]) -> Ordering {
    (0..3)
        .map(|k| a[k].total_cmp(&b[k]))
        .find(|o| o.is_ne())
        .unwrap_or(Ordering::Equal)
}

/// The grid of cells `edge` wide, a point's cell `floor(p / edge)`. Halving `edge` doubles
/// `p / edge` exactly, so a cell's eight halves are exactly the points whose coarser key is the
/// cell's.
fn grid(edge: f64) -> VoxelGrid {
    VoxelGrid::new(edge, VoxelRounding::Divided)
}

/// The keys within `reach` cells of `key` on every axis, itself included, in x, y, z order: 27
/// for a reach of 1 (the block a cell's queries are answered from), 125 for 2 (the wider block
/// its leftover queries are tried on before the k-d tree).
fn block_of(key: [i64; 3], reach: i64) -> impl Iterator<Item = [i64; 3]> {
    let side = 2 * reach + 1;
    (0..side * side * side).map(move |c: i64| {
        [
            key[0] + c / (side * side) - reach,
            key[1] + (c / side) % side - reach,
            key[2] + c % side - reach,
        ]
    })
}

/// The cells within `reach` cells of the cell `key` of the grid `edge` wide.
#[derive(Debug, Clone, Copy)]
struct Block {
    key: [i64; 3],
    edge: f64,
    reach: i64,
}

/// What a search did, for the log and the tests.
#[derive(Debug, Default)]
struct Tally {
    /// Queries answered by the k-d tree.
    from_tree: AtomicUsize,
    /// Candidates measured, over all queries and levels.
    candidates: AtomicUsize,
    /// Cells split into halves.
    splits: AtomicUsize,
}

/// One search: the cloud, `k` and the callback shared by every cell.
struct Search<'a, F> {
    points: &'a [[f32; 3]],
    k: usize,
    f: &'a F,
    tally: &'a Tally,
}

impl<R, F> Search<'_, F>
where
    F: Fn(usize, &[(usize, f32)]) -> R + Sync,
{
    /// Answers what it can of `queries`, every one in the cell `key` of the grid `edge` wide, from
    /// `cand`, every point of the 27 cells around it: first from the half-width cells when the
    /// block is crowded, then directly. Appends `(query, result)` to `out` and the queries it
    /// cannot answer exactly to `missed`.
    #[allow(clippy::too_many_arguments)]
    fn block(
        &self,
        key: [i64; 3],
        edge: f64,
        depth: u32,
        queries: &[usize],
        cand: &[usize],
        out: &mut Vec<(u32, R)>,
        missed: &mut Vec<usize>,
    ) {
        let crowded = cand.len() > SPLIT_FACTOR * self.k;
        let mut pending = if crowded && depth < MAX_DEPTH && queries.len() >= SPLIT_MIN_QUERIES {
            self.tally.splits.fetch_add(1, Relaxed);
            self.split(edge, depth, queries, cand, out)
        } else {
            queries.to_vec()
        };
        if pending.is_empty() {
            return;
        }
        // Queries at the same place share one measurement: a crowded block is still measured
        // when its queries are a few places many times over (duplicated points).
        pending.sort_unstable_by(|&a, &b| by_place(&self.points[a], &self.points[b]));
        if cand.len() > MAX_CANDIDATES {
            let places = 1 + pending
                .windows(2)
                .filter(|w| self.points[w[0]] != self.points[w[1]])
                .count();
            if places * cand.len() > MAX_CANDIDATES * pending.len() {
                missed.extend(pending);
                return;
            }
        }
        let block = Block {
            key,
            edge,
            reach: 1,
        };
        self.direct(block, &pending, cand, out, missed);
    }

    /// Hands `queries` to the halves of their cell, each with the candidates of its own block
    /// (all among `cand`); returns the queries none of them answered.
    fn split(
        &self,
        edge: f64,
        depth: u32,
        queries: &[usize],
        cand: &[usize],
        out: &mut Vec<(u32, R)>,
    ) -> Vec<usize> {
        let half = edge / 2.0;
        let cells = grid(half);
        let mut binned: Vec<([i64; 3], usize)> = cand
            .iter()
            .map(|&j| (cells.key(self.points[j]), j))
            .collect();
        binned.sort_unstable();
        let mut by_cell: Vec<([i64; 3], usize)> = queries
            .iter()
            .map(|&i| (cells.key(self.points[i]), i))
            .collect();
        by_cell.sort_unstable();
        let mut pending = Vec::new();
        let mut sub_cand: Vec<usize> = Vec::new();
        for run in by_cell.chunk_by(|a, b| a.0 == b.0) {
            let sub = run[0].0;
            sub_cand.clear();
            for nb in block_of(sub, 1) {
                let from = binned.partition_point(|(k, _)| *k < nb);
                let to = from + binned[from..].partition_point(|(k, _)| *k == nb);
                sub_cand.extend(binned[from..to].iter().map(|&(_, j)| j));
            }
            let sub_queries: Vec<usize> = run.iter().map(|&(_, i)| i).collect();
            self.block(
                sub,
                half,
                depth + 1,
                &sub_queries,
                &sub_cand,
                out,
                &mut pending,
            );
        }
        pending
    }

    /// Answers `queries` from `cand` by measuring every candidate, keeping each answer whose
    /// k-th neighbour lies nearer than the outside of `block`, which holds every candidate. A
    /// query at the place of the one before it gets the same answer without measuring again.
    fn direct(
        &self,
        block: Block,
        queries: &[usize],
        cand: &[usize],
        out: &mut Vec<(u32, R)>,
        missed: &mut Vec<usize>,
    ) {
        let (points, k) = (self.points, self.k);
        self.tally
            .candidates
            .fetch_add(cand.len() * queries.len(), Relaxed);
        let whole = cand.len() == points.len();
        // The block's faces: a point outside it is at least this far on some axis.
        let lo = block.key.map(|v| (v - block.reach) as f64 * block.edge);
        let hi = block.key.map(|v| (v + 1 + block.reach) as f64 * block.edge);
        let slack = block.edge * 1e-4;
        let cand_xyz: Vec<[f32; 3]> = cand.iter().map(|&j| points[j]).collect();
        let mut buf: Vec<(usize, f32)> = Vec::with_capacity(cand.len());
        // The previous query and its k-th distance among the candidates: by the triangle
        // inequality, this query's k nearest candidates are no farther than that distance plus
        // the step between the two, so the others need not be ordered.
        let mut prev: Option<([f32; 3], f32)> = None;
        let mut last: Option<([f32; 3], bool)> = None;
        for &i in queries {
            let q = &points[i];
            if let Some((at, inside)) = last
                && at == *q
            {
                if inside {
                    out.push((i as u32, (self.f)(i, &buf)));
                } else {
                    missed.push(i);
                }
                continue;
            }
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
            last = Some((*q, inside));
            if inside {
                out.push((i as u32, (self.f)(i, &buf)));
            } else {
                missed.push(i);
            }
        }
    }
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
    search(points, tree, k, f).0
}

/// [`map_knn`], with what the search did.
fn search<R, F>(points: &[[f32; 3]], tree: &Tree, k: usize, f: F) -> (Vec<R>, Tally)
where
    R: Send + Copy + Default,
    F: Fn(usize, &[(usize, f32)]) -> R + Sync,
{
    let n = points.len();
    let k = k.min(n);
    let tally = Tally::default();
    let from_tree = |i: usize| {
        let mut nn = tree.knn(&points[i], k);
        nn.sort_by(by_distance);
        f(i, &nn)
    };
    let all_from_tree = |tally: Tally| {
        tally.from_tree.store(n, Relaxed);
        ((0..n).into_par_iter().map(from_tree).collect(), tally)
    };
    let Some(cell) = (k > 0).then(|| cell_edge(points, tree, k)).flatten() else {
        return all_from_tree(tally);
    };
    // Keys as i32 (16 bytes a point with its index): a grid too fine for them is left to the tree.
    let reach = points
        .par_iter()
        .map(|p| p.iter().fold(0.0f64, |m, v| m.max(f64::from(*v).abs())))
        .reduce(|| 0.0, f64::max);
    if reach / cell >= f64::from(1u32 << 30) {
        return all_from_tree(tally);
    }
    // The points in cell order: runs of equal keys. Once the runs are found only the indices are
    // kept (4 bytes a point rather than 16 through the search).
    let top = grid(cell);
    let mut keyed: Vec<([i32; 3], u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| (top.key(*p).map(|v| v as i32), i as u32))
        .collect();
    keyed.par_sort_unstable();
    let mut cells: Vec<([i32; 3], usize, usize)> = Vec::new();
    for (at, (key, _)) in keyed.iter().enumerate() {
        match cells.last_mut() {
            Some(last) if last.0 == *key => last.2 = at + 1,
            _ => cells.push((*key, at, at + 1)),
        }
    }
    let order: Vec<u32> = keyed.par_iter().map(|&(_, i)| i).collect();
    drop(keyed);
    let wide = |k: [i32; 3]| k.map(i64::from);
    let mut index: VoxelMap<usize> = VoxelMap::default();
    index.reserve(cells.len());
    for (c, (key, _, _)) in cells.iter().enumerate() {
        index.insert(wide(*key), c);
    }
    let run = Search {
        points,
        k,
        f: &f,
        tally: &tally,
    };
    // The points of the cells within `reach` of `key` into `cand`; false, and stopped, once they
    // are more than `cap`.
    let gather = |key: [i64; 3], reach: i64, cap: usize, cand: &mut Vec<usize>| {
        cand.clear();
        for nb in block_of(key, reach) {
            if let Some(&c) = index.get(&nb) {
                let (s, e) = (cells[c].1, cells[c].2);
                cand.extend(order[s..e].iter().map(|&j| j as usize));
                if cand.len() > cap {
                    return false;
                }
            }
        }
        true
    };
    let answer_cell = |&(key, start, end): &([i32; 3], usize, usize)| {
        let key = wide(key);
        let mut cand: Vec<usize> = Vec::new();
        gather(key, 1, usize::MAX, &mut cand);
        let queries: Vec<usize> = order[start..end].iter().map(|&i| i as usize).collect();
        let mut got = Vec::with_capacity(queries.len());
        let mut missed = Vec::new();
        run.block(key, cell, 0, &queries, &cand, &mut got, &mut missed);
        // The leftovers on the block two cells wide, unless it is crowded.
        if !missed.is_empty() && gather(key, 2, MAX_CANDIDATES, &mut cand) {
            let left = std::mem::take(&mut missed);
            let block = Block {
                key,
                edge: cell,
                reach: 2,
            };
            run.direct(block, &left, &cand, &mut got, &mut missed);
        }
        tally.from_tree.fetch_add(missed.len(), Relaxed);
        got.extend(missed.into_iter().map(|i| (i as u32, from_tree(i))));
        got
    };
    // The cells a batch at a time, each batch's answers put in place before the next: the
    // answers in flight (index and result) stay a fraction of the cloud's.
    let mut out = vec![R::default(); n];
    for batch in cells.chunks(cells.len().div_ceil(ANSWER_BATCHES).max(1)) {
        let answers: Vec<(u32, R)> = batch.par_iter().flat_map_iter(answer_cell).collect();
        for (i, r) in answers {
            out[i as usize] = r;
        }
    }
    tracing::debug!(
        points = n,
        k,
        cell,
        cells = cells.len(),
        splits = tally.splits.load(Relaxed),
        from_tree = tally.from_tree.load(Relaxed),
        mean_candidates = tally.candidates.load(Relaxed) as f64 / n as f64,
        "k nearest on a grid"
    );
    (out, tally)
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
    fn sparse_places_are_answered_on_the_wider_block() {
        // A dense plane sizes the cells; beside it a sparser patch, whose k-th neighbours lie one
        // to two cells away: the 27 cells cannot vouch for them (the plane lies about a cell
        // from the faces of its block), the 125 within two cells can, so the k-d tree answers
        // fewer of them than there are. Every answer is brute force's.
        let mut r = Rng::new(12);
        let k = 8;
        let mut pts: Vec<[f32; 3]> = (0..4000)
            .map(|_| [r.range(0.0, 2.0) as f32, r.range(0.0, 2.0) as f32, 0.0])
            .collect();
        for i in 0..20 {
            for j in 0..20 {
                pts.push([
                    (3.0 + 0.07 * f64::from(i) + r.range(-0.005, 0.005)) as f32,
                    (0.07 * f64::from(j) + r.range(-0.005, 0.005)) as f32,
                    0.0,
                ]);
            }
        }
        let tree = Tree::new(&pts).unwrap();
        let edge = cell_edge(&pts, &tree, k).unwrap();
        let (got, tally) = search(&pts, &tree, k, |i, nn| {
            assert_eq!(nn, &brute(&pts, i, k)[..], "point {i}");
            f64::from(nn[k - 1].1).sqrt()
        });
        let beyond_a_cell = got[4000..]
            .iter()
            .filter(|&&d| d > edge && d < 1.9 * edge)
            .count();
        assert!(
            beyond_a_cell > 100,
            "{beyond_a_cell} of the patch's queries, cells {edge}"
        );
        assert!(
            tally.from_tree.load(Relaxed) < beyond_a_cell,
            "{} from the tree",
            tally.from_tree.load(Relaxed)
        );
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

    /// The ground around a spinning sensor: rings at an equal angular step, so the density falls
    /// with the square of the range (a thousand times from 1 m to 30 m), and a wall far out.
    fn scan(seed: u64) -> Vec<[f32; 3]> {
        let mut r = Rng::new(seed);
        let mut pts = Vec::new();
        for ring in 0..40 {
            let range = 1.0 * 1.09f64.powi(ring);
            for step in 0..360 {
                let t = (step as f64 + r.range(-0.2, 0.2)) * std::f64::consts::TAU / 360.0;
                pts.push([
                    (range * t.cos()) as f32,
                    (range * t.sin()) as f32,
                    r.range(-0.01, 0.01) as f32,
                ]);
            }
        }
        pts.extend((0..600).map(|_| [25.0, r.range(-5.0, 5.0) as f32, r.range(0.0, 3.0) as f32]));
        pts
    }

    #[test]
    fn a_single_scan_is_answered_on_split_cells_as_brute_force_answers_it() {
        let pts = scan(11);
        let tree = Tree::new(&pts).unwrap();
        for k in [8, 20] {
            let (_, tally) = search(&pts, &tree, k, |i, nn| {
                assert_eq!(nn, &brute(&pts, i, k)[..], "point {i}, k {k}");
            });
            // The near rings are split, and answered there rather than by the tree.
            let (splits, from_tree) = (tally.splits.into_inner(), tally.from_tree.into_inner());
            assert!(splits > 0, "k {k}: no cell was split");
            assert!(
                from_tree < pts.len() / 5,
                "k {k}: {from_tree} of {} queries fell to the tree",
                pts.len()
            );
            // The near rings hold most points but are split until their blocks are small.
            let per_query = tally.candidates.into_inner() as f64 / pts.len() as f64;
            assert!(
                per_query < (SPLIT_FACTOR * k) as f64,
                "k {k}: {per_query} candidates a query"
            );
        }
    }

    #[test]
    fn a_knot_of_copies_is_measured_once_not_left_to_the_tree() {
        // A spinning sensor's no-return marks, if they were kept: 6000 copies of the origin
        // among a scan's rings.
        let mut pts = scan(3);
        pts.extend(std::iter::repeat_n([0.0, 0.0, 0.0], 6000));
        let tree = Tree::new(&pts).unwrap();
        let k = 20;
        let first = pts.len() - 6000;
        let copies_on_grid = AtomicUsize::new(0);
        search(&pts, &tree, k, |i, nn| {
            let want: Vec<f32> = brute(&pts, i, k).iter().map(|n| n.1).collect();
            let got: Vec<f32> = nn.iter().map(|n| n.1).collect();
            assert_eq!(got, want, "point {i}");
            // On the grid, ties go by index: every copy's answer is the first k copies (the
            // tree picks some k of the 6000).
            let firsts: Vec<usize> = (first..first + k).collect();
            if i >= first && nn.iter().map(|n| n.0).eq(firsts) {
                copies_on_grid.fetch_add(1, Relaxed);
            }
        });
        assert_eq!(copies_on_grid.into_inner(), 6000);
    }

    #[test]
    fn fewer_points_than_k_give_them_all() {
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]];
        let tree = Tree::new(&pts).unwrap();
        let got = map_knn(&pts, &tree, 20, |_, nn| nn.len());
        assert_eq!(got, vec![3, 3, 3]);
    }
}
