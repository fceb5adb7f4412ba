//! Sampling and grouping, which depend on coordinates only: farthest point sampling, ball query
//! and 3-nearest-neighbour interpolation weights, computed in Rust (in parallel over submaps) and
//! handed to the network as index tensors, outside the autograd graph.

use lts_core::spatial::{Aabb32, dist2};
use rayon::prelude::*;

use crate::config::SaConfig;

/// Farthest point sampling: `m` indices into `pts`, starting from index 0, each next one the
/// point farthest from those chosen so far (ties: the lowest index). With `m > pts.len()` the
/// result repeats the order from the start.
pub fn farthest_point_sampling(pts: &[[f32; 3]], m: usize) -> Vec<u32> {
    let n = pts.len();
    if n == 0 || m == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(m);
    if n >= GRID_FPS_POINTS && pts.iter().flatten().all(|v| v.is_finite()) {
        let mut grid = FpsGrid::new(pts);
        let mut cur = 0usize;
        for _ in 0..m.min(n) {
            out.push(cur as u32);
            cur = grid.farthest_after(pts[cur]);
        }
    } else {
        // Coordinates apart and distances in lanes, so that each step's update and search for
        // the farthest run on vectors.
        let axes: [Vec<f32>; 3] = [0, 1, 2].map(|a| pts.iter().map(|p| p[a]).collect());
        let mut best = vec![f32::INFINITY; n];
        let mut cur = 0usize;
        for _ in 0..m.min(n) {
            out.push(cur as u32);
            cur = farthest_after(&axes, &mut best, pts[cur]);
        }
    }
    let k = out.len();
    for i in k..m {
        out.push(out[i % k]);
    }
    out
}

/// Points from which [`farthest_point_sampling`] works cell by cell ([`FpsGrid`]).
const GRID_FPS_POINTS: usize = 256;

/// Farthest point sampling's state on a planar grid of about 16 points a cell: each cell's
/// points (in index order), their distances to the chosen set, and per cell the largest of
/// those with its first point and the box of its points in x and y. A new centre can only lower
/// the distances of the cells it is nearer to than their largest: the others are left as they
/// are, so later steps touch a few cells instead of every point.
struct FpsGrid {
    /// Where each cell's points start (one more than the cells).
    starts: Vec<u32>,
    /// The points' coordinates and indices, cell after cell.
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    index: Vec<u32>,
    /// Squared distance of each point (same order) to the nearest chosen centre.
    best: Vec<f32>,
    /// Per cell: the largest of its `best` and its first point with it (-1 where empty).
    top: Vec<(f32, u32)>,
    /// Per cell: the least and the largest x and y of its points.
    bounds: Vec<[f32; 4]>,
}

impl FpsGrid {
    fn new(pts: &[[f32; 3]]) -> Self {
        let grid = PlanarGrid::per_cell(pts, 16.0);
        let cells = grid.starts.len() - 1;
        let coord = |a: usize| grid.entries.iter().map(|(p, _)| p[a]).collect::<Vec<f32>>();
        let (xs, ys, zs) = (coord(0), coord(1), coord(2));
        let bounds = (0..cells)
            .map(|c| {
                let (s, e) = (grid.starts[c] as usize, grid.starts[c + 1] as usize);
                let mut b = [
                    f32::INFINITY,
                    f32::NEG_INFINITY,
                    f32::INFINITY,
                    f32::NEG_INFINITY,
                ];
                for j in s..e {
                    b = [
                        b[0].min(xs[j]),
                        b[1].max(xs[j]),
                        b[2].min(ys[j]),
                        b[3].max(ys[j]),
                    ];
                }
                b
            })
            .collect();
        let top = (0..cells)
            .map(|c| {
                if grid.starts[c] < grid.starts[c + 1] {
                    (f32::INFINITY, grid.entries[grid.starts[c] as usize].1)
                } else {
                    (-1.0, u32::MAX)
                }
            })
            .collect();
        FpsGrid {
            best: vec![f32::INFINITY; xs.len()],
            index: grid.entries.iter().map(|&(_, i)| i).collect(),
            starts: grid.starts,
            xs,
            ys,
            zs,
            top,
            bounds,
        }
    }

    /// Lowers the distances to the chosen set by the centre `c` and returns the first point
    /// whose distance is then the largest, as [`farthest_after`] does over every point. A cell
    /// whose box lies at least as far from `c` (squared, computed as a point's distance is, so
    /// never above any of its points') as its largest distance cannot change.
    fn farthest_after(&mut self, c: [f32; 3]) -> usize {
        let (mut far_d, mut far) = (-1.0f32, u32::MAX);
        for cell in 0..self.top.len() {
            let (s, e) = (self.starts[cell] as usize, self.starts[cell + 1] as usize);
            if s == e {
                continue;
            }
            let b = self.bounds[cell];
            let gx = (b[0] - c[0]).max(c[0] - b[1]).max(0.0);
            let gy = (b[2] - c[1]).max(c[1] - b[3]).max(0.0);
            let reach = gx * gx + gy * gy;
            if reach < self.top[cell].0 {
                let mut top = (-1.0f32, u32::MAX);
                for j in s..e {
                    let (dx, dy, dz) = (self.xs[j] - c[0], self.ys[j] - c[1], self.zs[j] - c[2]);
                    let d = dx * dx + dy * dy + dz * dz;
                    let nb = if d < self.best[j] { d } else { self.best[j] };
                    self.best[j] = nb;
                    // Points in index order within a cell: the first of equal largest stays.
                    if nb > top.0 {
                        top = (nb, self.index[j]);
                    }
                }
                self.top[cell] = top;
            }
            let (d, i) = self.top[cell];
            if d > far_d || (d == far_d && i < far) {
                (far_d, far) = (d, i);
            }
        }
        far as usize
    }
}

/// Lanes of [`farthest_after`]'s search.
const LANES: usize = 8;

/// Lowers each point's distance to the chosen set, `best`, to its squared distance from `c`
/// where that is nearer, and returns the first point whose distance is then the largest.
fn farthest_after(axes: &[Vec<f32>; 3], best: &mut [f32], c: [f32; 3]) -> usize {
    let [xs, ys, zs] = axes;
    // Each lane keeps its largest distance and the first point with it; a point's distance is
    // never below 0, so -1 is below all of them.
    let mut top = [-1.0f32; LANES];
    let mut at = [0u32; LANES];
    let whole = best.len() / LANES * LANES;
    let lanes = |v: &[f32]| -> [f32; LANES] { v.try_into().unwrap_or([0.0; LANES]) };
    for (base, ((b, x), (y, z))) in best[..whole]
        .chunks_exact_mut(LANES)
        .zip(xs.chunks_exact(LANES))
        .zip(ys.chunks_exact(LANES).zip(zs.chunks_exact(LANES)))
        .enumerate()
    {
        // Whole arrays and selects rather than branches, so that the lanes compile to vector
        // instructions.
        let (x, y, z, mut nb) = (lanes(x), lanes(y), lanes(z), lanes(b));
        let first = (base * LANES) as u32;
        for l in 0..LANES {
            let (dx, dy, dz) = (x[l] - c[0], y[l] - c[1], z[l] - c[2]);
            let d = dx * dx + dy * dy + dz * dz;
            nb[l] = if d < nb[l] { d } else { nb[l] };
            let further = nb[l] > top[l];
            top[l] = if further { nb[l] } else { top[l] };
            at[l] = if further { first + l as u32 } else { at[l] };
        }
        b.copy_from_slice(&nb);
    }
    let (mut far_d, mut far) = (-1.0f32, 0usize);
    for l in 0..LANES {
        let i = at[l] as usize;
        if top[l] > far_d || (top[l] == far_d && i < far) {
            (far_d, far) = (top[l], i);
        }
    }
    for i in whole..best.len() {
        let d = dist2([xs[i], ys[i], zs[i]], c);
        if d < best[i] {
            best[i] = d;
        }
        if best[i] > far_d {
            (far_d, far) = (best[i], i);
        }
    }
    far
}

/// Ball query: for each centroid, the first `k` points of `pts` (in index order) within
/// `radius`, padded with the first one found; a centroid with no point in its ball (impossible
/// when it is one of `pts`) gets its nearest point. Returns `centroids.len() * k` indices.
/// The points are found on a grid of cells about the radius wide, then put in index order.
pub fn ball_query(pts: &[[f32; 3]], centroids: &[[f32; 3]], radius: f32, k: usize) -> Vec<u32> {
    let grid = PlanarGrid::with_cell(pts, radius);
    let mut out = Vec::with_capacity(centroids.len() * k);
    let mut inside = Vec::new();
    for c in centroids {
        let start = out.len();
        grid.ball(c, radius, &mut inside);
        inside.sort_unstable();
        out.extend(inside.iter().take(k));
        if out.len() == start {
            let nearest = pts
                .iter()
                .enumerate()
                .min_by(|a, b| dist2(*a.1, *c).total_cmp(&dist2(*b.1, *c)))
                .map(|(i, _)| i as u32)
                .unwrap_or(0);
            out.push(nearest);
        }
        let first = out[start];
        while out.len() - start < k {
            out.push(first);
        }
    }
    out
}

/// Puts `c` into `best` (the three lexicographically smallest (squared distance, index) pairs
/// so far, in order) where it belongs.
#[inline(always)]
fn offer(best: &mut [(f32, u32); 3], c: (f32, u32)) {
    let less = |a: (f32, u32), b: (f32, u32)| a.0 < b.0 || (a.0 == b.0 && a.1 < b.1);
    if !less(c, best[2]) {
        return;
    }
    if less(c, best[1]) {
        best[2] = best[1];
        if less(c, best[0]) {
            best[1] = best[0];
            best[0] = c;
        } else {
            best[1] = c;
        }
    } else {
        best[2] = c;
    }
}

/// The three lexicographically smallest (squared distance, index) pairs of `d` and `index`
/// (in order; infinite where there are fewer), without a branch per pair: a distance is never
/// below 0, so its bits order as it does, and with the index below them one `u64` key orders as
/// the pair.
fn three_smallest(d: &[f32], index: &[u32]) -> [(f32, u32); 3] {
    let mut k = [u64::MAX; 3];
    for (&dj, &j) in d.iter().zip(index) {
        let key = (u64::from(dj.to_bits()) << 32) | u64::from(j);
        k[2] = k[2].min(k[1].max(key));
        k[1] = k[1].min(k[0].max(key));
        k[0] = k[0].min(key);
    }
    k.map(|key| {
        if key == u64::MAX {
            (f32::INFINITY, u32::MAX)
        } else {
            (f32::from_bits((key >> 32) as u32), key as u32)
        }
    })
}

/// The points of a cloud binned on a grid of square cells in x and y, for [`three_nn`]'s and
/// [`ball_query`]'s searches.
struct PlanarGrid {
    origin: [f32; 2],
    cell: f32,
    dims: [usize; 2],
    /// Where each cell's entries start in `entries` (one more than the cells).
    starts: Vec<u32>,
    /// The points, cell after cell: coordinates and index.
    entries: Vec<([f32; 3], u32)>,
}

/// Cells along one side of a [`PlanarGrid`], at most.
const MAX_GRID_SIDE: usize = 1024;

impl PlanarGrid {
    /// A grid of about `per` points a cell.
    fn per_cell(points: &[[f32; 3]], per: f32) -> PlanarGrid {
        let (extent, _) = Self::extent(points);
        let widest = extent[0].max(extent[1]);
        let n = points.len().max(1) as f32 / per;
        Self::with_cell(points, (extent[0] * extent[1] / n).sqrt().max(widest / n))
    }

    /// The extent of `points` in x and y and their least corner.
    fn extent(points: &[[f32; 3]]) -> ([f32; 2], [f32; 2]) {
        let bbox = Aabb32::of(points.iter().copied());
        let extent = [0, 1].map(|a| (bbox.max[a] - bbox.min[a]).max(0.0));
        let origin = if points.is_empty() {
            [0.0; 2]
        } else {
            [bbox.min[0], bbox.min[1]]
        };
        (extent, origin)
    }

    /// A grid of cells `cell` wide, or wider where that would take more than
    /// [`MAX_GRID_SIDE`] cells a side.
    fn with_cell(points: &[[f32; 3]], cell: f32) -> PlanarGrid {
        let (extent, origin) = Self::extent(points);
        let widest = extent[0].max(extent[1]);
        let mut cell = cell.max(widest / (MAX_GRID_SIDE - 1) as f32);
        if !(cell.is_finite() && cell > 0.0) {
            cell = 1.0;
        }
        let dims = extent.map(|e| ((e / cell) as usize + 1).min(MAX_GRID_SIDE));
        let mut grid = PlanarGrid {
            origin,
            cell,
            dims,
            starts: Vec::new(),
            entries: Vec::new(),
        };
        let (starts, order) = grid.by_cell(points);
        grid.entries = order.iter().map(|&i| (points[i as usize], i)).collect();
        grid.starts = starts;
        grid
    }

    /// The indices of `points` put in order of their cells (a counting sort, so each cell keeps
    /// the points' order), and where each cell's start in that order (one more than the cells).
    fn by_cell(&self, points: &[[f32; 3]]) -> (Vec<u32>, Vec<u32>) {
        let cells = self.dims[0] * self.dims[1];
        let of: Vec<usize> = points.iter().map(|p| self.cell_of(p)).collect();
        let mut starts = vec![0u32; cells + 1];
        for &c in &of {
            starts[c + 1] += 1;
        }
        for c in 0..cells {
            starts[c + 1] += starts[c];
        }
        let mut next = starts[..cells].to_vec();
        let mut order = vec![0u32; points.len()];
        for (i, &c) in of.iter().enumerate() {
            order[next[c] as usize] = i as u32;
            next[c] += 1;
        }
        (starts, order)
    }

    /// The cell of `p`'s column, clamped to the grid.
    fn coords(&self, p: &[f32; 3]) -> [usize; 2] {
        [0, 1].map(|a| {
            let v = ((p[a] - self.origin[a]) / self.cell).floor();
            (v.max(0.0) as usize).min(self.dims[a] - 1)
        })
    }

    fn cell_of(&self, p: &[f32; 3]) -> usize {
        let [x, y] = self.coords(p);
        y * self.dims[0] + x
    }

    /// The indices of the points within `radius` of `c` (squared distance at most its square),
    /// in `out`, in the grid's order.
    fn ball(&self, c: &[f32; 3], radius: f32, out: &mut Vec<u32>) {
        out.clear();
        let r2 = radius * radius;
        // Every point within the radius lies in a column between these two, clamped as the
        // points' own columns are (a little wider, for rounding).
        let reach = radius * 1.001 + (c[0].abs() + c[1].abs()) * 4.0 * f32::EPSILON;
        let lo = self.coords(&[c[0] - reach, c[1] - reach, c[2]]);
        let hi = self.coords(&[c[0] + reach, c[1] + reach, c[2]]);
        for y in lo[1]..=hi[1] {
            let row = y * self.dims[0];
            let (s, e) = (
                self.starts[row + lo[0]] as usize,
                self.starts[row + hi[0] + 1] as usize,
            );
            for &(q, j) in &self.entries[s..e] {
                if dist2(q, *c) <= r2 {
                    out.push(j);
                }
            }
        }
    }

    /// [`PlanarGrid::three_nearest`] of every query, a cell's queries at a time: each against
    /// the points of the 3 x 3 cells around its own at once (a vector of distances, then the
    /// three smallest), and ring by ring only where the third lies too far for the block to be
    /// sure of it: every point outside the block lies beyond one of its edges (none beyond an
    /// edge of the grid, where the points' columns are clamped), so at least as far from the
    /// query as the nearest of those edges.
    fn three_nearest_all(&self, queries: &[[f32; 3]]) -> Vec<[(f32, u32); 3]> {
        let cells = self.dims[0] * self.dims[1];
        let (qstart, order) = self.by_cell(queries);
        let mut out = vec![[(f32::INFINITY, u32::MAX); 3]; queries.len()];
        // The block's points, an axis at a time, so that the distances run on vectors.
        let (mut axes, mut index, mut d) = ([vec![], vec![], vec![]], vec![], vec![]);
        let slack = self.cell * 0.001;
        for c in 0..cells {
            let mine = &order[qstart[c] as usize..qstart[c + 1] as usize];
            if mine.is_empty() {
                continue;
            }
            let at = [c % self.dims[0], c / self.dims[0]];
            let lo = at.map(|v| v.saturating_sub(1));
            let hi = [0, 1].map(|a| (at[a] + 1).min(self.dims[a] - 1));
            axes.iter_mut().for_each(Vec::clear);
            index.clear();
            for row in lo[1]..=hi[1] {
                let row = row * self.dims[0];
                let (s, e) = (self.starts[row + lo[0]], self.starts[row + hi[0] + 1]);
                for &(q, j) in &self.entries[s as usize..e as usize] {
                    for (axis, v) in axes.iter_mut().zip(q) {
                        axis.push(v);
                    }
                    index.push(j);
                }
            }
            d.resize(index.len(), 0f32);
            let edges = self.block_edges(lo, hi);
            let [xs, ys, zs] = &axes;
            for &qi in mine {
                let qi = qi as usize;
                let p = queries[qi];
                for (dj, ((&x, &y), &z)) in d.iter_mut().zip(xs.iter().zip(ys).zip(zs)) {
                    let (a, b, c) = (x - p[0], y - p[1], z - p[2]);
                    *dj = a * a + b * b + c * c;
                }
                let best = three_smallest(&d, &index);
                let clear = [0, 1]
                    .map(|a| (p[a] - edges[a][0]).min(edges[a][1] - p[a]))
                    .into_iter()
                    .fold(f32::INFINITY, f32::min)
                    - slack;
                out[qi] = if clear > 0.0 && clear * clear > best[2].0 {
                    best
                } else {
                    self.three_nearest(&p)
                };
            }
        }
        out
    }

    /// Where the block of columns `lo..=hi` ends on each axis, low and high, a little inside
    /// for rounding: infinitely far where it reaches the grid's edge (no point lies beyond).
    fn block_edges(&self, lo: [usize; 2], hi: [usize; 2]) -> [[f32; 2]; 2] {
        [0, 1].map(|a| {
            let slack =
                (self.origin[a].abs() + self.cell * self.dims[a] as f32) * 4.0 * f32::EPSILON;
            let low = if lo[a] == 0 {
                f32::NEG_INFINITY
            } else {
                self.origin[a] + lo[a] as f32 * self.cell + slack
            };
            let high = if hi[a] + 1 == self.dims[a] {
                f32::INFINITY
            } else {
                self.origin[a] + (hi[a] + 1) as f32 * self.cell - slack
            };
            [low, high]
        })
    }

    /// The three lexicographically smallest (squared distance, index) pairs from `p`, searched
    /// ring by ring of cells around its column until the next ring lies farther than the third.
    fn three_nearest(&self, p: &[f32; 3]) -> [(f32, u32); 3] {
        let mut best = [(f32::INFINITY, u32::MAX); 3];
        let [cx, cy] = self.coords(p).map(|v| v as i64);
        let [nx, ny] = self.dims.map(|v| v as i64);
        let visit = |x: i64, y: i64, best: &mut [(f32, u32); 3]| {
            if (0..nx).contains(&x) && (0..ny).contains(&y) {
                let c = (y * nx + x) as usize;
                let (s, e) = (self.starts[c] as usize, self.starts[c + 1] as usize);
                for &(q, j) in &self.entries[s..e] {
                    offer(best, (dist2(*p, q), j));
                }
            }
        };
        for r in 0..=nx.max(ny) {
            // Every cell of ring r is at least r - 1 cells from `p` across x or y (`p` lies in
            // its clamped column or beyond it, away from the grid); a little less, for rounding.
            let reach = (r - 1).max(0) as f32 * self.cell * 0.999;
            if r > 0 && reach * reach > best[2].0 {
                break;
            }
            if r == 0 {
                visit(cx, cy, &mut best);
                continue;
            }
            for x in cx - r..=cx + r {
                visit(x, cy - r, &mut best);
                visit(x, cy + r, &mut best);
            }
            for y in cy - r + 1..cy + r {
                visit(cx - r, y, &mut best);
                visit(cx + r, y, &mut best);
            }
        }
        best
    }
}

/// For each point of `fine`, its 3 nearest points of `coarse` (fewer when `coarse` has fewer,
/// the list then padded with the nearest) and inverse-distance weights summing to 1. Ties go
/// to the lower index, as a scan of `coarse` in order gives them: on a grid over `coarse`'s x
/// and y (about two points a cell), each query is measured against the 3 x 3 cells around its
/// own, and where the third nearest of those could be beaten from beyond them, the search
/// visits the cells ring by ring and stops where the next ring lies farther than the third
/// nearest, which finds the same three.
pub fn three_nn(fine: &[[f32; 3]], coarse: &[[f32; 3]]) -> (Vec<u32>, Vec<f32>) {
    let mut idx = Vec::with_capacity(fine.len() * 3);
    let mut w = Vec::with_capacity(fine.len() * 3);
    let grid = PlanarGrid::per_cell(coarse, 4.0);
    let found = coarse.len().min(3);
    for mut best in grid.three_nearest_all(fine) {
        for slot in found..3 {
            best[slot] = best[0];
        }
        let recip = best.map(|(d, _)| 1.0 / (d.sqrt() + 1e-8));
        let sum: f32 = recip[..found.max(1)].iter().sum();
        for (slot, (r, (_, j))) in recip.iter().zip(best).enumerate() {
            idx.push(if j == u32::MAX { 0 } else { j });
            w.push(if slot < found.max(1) { r / sum } else { 0.0 });
        }
    }
    (idx, w)
}

/// The geometry of one set-abstraction level for a whole batch, with indices global to the
/// batch (submap `b`'s point `i` of a level with `n` points per submap is row `b * n + i`).
#[derive(Debug, Clone, Default)]
pub struct LevelPlan {
    /// Points per submap at this level.
    pub points: usize,
    /// Coordinates of the level's points (its centroids), `[batch * points]`.
    pub xyz: Vec<[f32; 3]>,
    /// For each centroid, its ball's members in the finer level, `[batch * points * k]`.
    pub group: Vec<u32>,
    /// Neighbours per ball.
    pub k: usize,
    /// For each point of the finer level, its 3 nearest centroids here, `[batch * fine * 3]`.
    pub interp_idx: Vec<u32>,
    /// The matching inverse-distance weights.
    pub interp_w: Vec<f32>,
}

/// Sampling and grouping of a batch of submaps for every level of the network.
#[derive(Debug, Clone, Default)]
pub struct BatchPlan {
    /// Submaps in the batch.
    pub batch: usize,
    /// Input points per submap.
    pub points: usize,
    /// Input coordinates, `[batch * points]`.
    pub xyz: Vec<[f32; 3]>,
    /// One entry per set-abstraction layer, finest first.
    pub levels: Vec<LevelPlan>,
}

struct SubmapPlan {
    xyz: Vec<[f32; 3]>,
    group: Vec<u32>,
    interp_idx: Vec<u32>,
    interp_w: Vec<f32>,
}

fn plan_submap(pts: &[[f32; 3]], layers: &[SaConfig]) -> Vec<SubmapPlan> {
    let mut out = Vec::with_capacity(layers.len());
    let mut prev: Vec<[f32; 3]> = pts.to_vec();
    for l in layers {
        let picks = farthest_point_sampling(&prev, l.centroids);
        let xyz: Vec<[f32; 3]> = picks.iter().map(|&i| prev[i as usize]).collect();
        let group = ball_query(&prev, &xyz, l.radius, l.neighbours);
        let (interp_idx, interp_w) = three_nn(&prev, &xyz);
        out.push(SubmapPlan {
            xyz: xyz.clone(),
            group,
            interp_idx,
            interp_w,
        });
        prev = xyz;
    }
    out
}

impl BatchPlan {
    /// Plans a batch: `submaps[b]` are the input coordinates of submap `b` (all the same length).
    pub fn new(submaps: &[Vec<[f32; 3]>], layers: &[SaConfig]) -> BatchPlan {
        let batch = submaps.len();
        let points = submaps.first().map_or(0, Vec::len);
        let per: Vec<Vec<SubmapPlan>> =
            submaps.par_iter().map(|s| plan_submap(s, layers)).collect();
        let mut levels = Vec::with_capacity(layers.len());
        let mut fine = points;
        for (li, l) in layers.iter().enumerate() {
            let n = l.centroids;
            let mut lp = LevelPlan {
                points: n,
                k: l.neighbours,
                ..Default::default()
            };
            for (b, p) in per.iter().enumerate() {
                let s = &p[li];
                lp.xyz.extend_from_slice(&s.xyz);
                let off_fine = (b * fine) as u32;
                lp.group.extend(s.group.iter().map(|&i| i + off_fine));
                let off = (b * n) as u32;
                lp.interp_idx.extend(s.interp_idx.iter().map(|&i| i + off));
                lp.interp_w.extend_from_slice(&s.interp_w);
            }
            levels.push(lp);
            fine = n;
        }
        BatchPlan {
            batch,
            points,
            xyz: submaps.concat(),
            levels,
        }
    }
}

/// The interpolation of a batch's first level to query points other than the submaps' own:
/// for each query, its 3 nearest centroids of its submap's first set-abstraction level (rows
/// global to the batch, as in [`LevelPlan::interp_idx`]) and their inverse-distance weights,
/// found as [`three_nn`] finds them for a submap's input points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DensePlan {
    /// `[queries * 3]` rows of the first level, the queries of all submaps submap after submap.
    pub interp_idx: Vec<u32>,
    /// The matching weights, summing to 1 per query.
    pub interp_w: Vec<f32>,
}

/// Queries per parallel piece of a [`DensePlan`].
const DENSE_CHUNK: usize = 2048;

impl DensePlan {
    /// Plans `queries[b]`, coordinates in submap `b`'s frame (as its input points), against
    /// `plan`'s first level; in parallel over submaps and pieces of their queries.
    pub fn new(plan: &BatchPlan, queries: &[&[[f32; 3]]]) -> DensePlan {
        let Some(first) = plan.levels.first() else {
            return DensePlan::default();
        };
        let n = first.points;
        let pieces: Vec<(usize, &[[f32; 3]])> = queries
            .iter()
            .enumerate()
            .flat_map(|(b, q)| q.chunks(DENSE_CHUNK).map(move |c| (b, c)))
            .collect();
        let parts: Vec<(Vec<u32>, Vec<f32>)> = pieces
            .par_iter()
            .map(|&(b, q)| {
                let coarse = &first.xyz[b * n..(b + 1) * n];
                let (mut idx, w) = three_nn(q, coarse);
                let off = (b * n) as u32;
                idx.iter_mut().for_each(|i| *i += off);
                (idx, w)
            })
            .collect();
        let mut out = DensePlan::default();
        for (idx, w) in parts {
            out.interp_idx.extend(idx);
            out.interp_w.extend(w);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut s = seed;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f32 / (1u64 << 53) as f32
        };
        (0..n)
            .map(|_| [next() * 4.0, next() * 4.0, next()])
            .collect()
    }

    /// The textbook definition, written independently: pick by maximum of minimum distances.
    fn fps_brute(pts: &[[f32; 3]], m: usize) -> Vec<u32> {
        let mut chosen = vec![0usize];
        while chosen.len() < m {
            let mut best = (-1.0f32, 0usize);
            for i in 0..pts.len() {
                let dmin = chosen
                    .iter()
                    .map(|&c| dist2(pts[i], pts[c]))
                    .fold(f32::INFINITY, f32::min);
                if dmin > best.0 {
                    best = (dmin, i);
                }
            }
            chosen.push(best.1);
        }
        chosen.into_iter().map(|i| i as u32).collect()
    }

    #[test]
    fn fps_equals_brute_force() {
        let pts = cloud(300, 7);
        assert_eq!(farthest_point_sampling(&pts, 40), fps_brute(&pts, 40));
        // Counts around the lanes', and a lattice whose distances tie everywhere (the lowest
        // index must win, within and across lanes).
        for n in [1, 7, 8, 9, 17, 63] {
            let pts = cloud(n, n as u64);
            let m = n.min(12);
            assert_eq!(farthest_point_sampling(&pts, m), fps_brute(&pts, m), "{n}");
        }
        let lattice: Vec<[f32; 3]> = (0..90)
            .map(|i| [(i % 5) as f32, (i / 5 % 6) as f32, (i / 30) as f32])
            .collect();
        assert_eq!(
            farthest_point_sampling(&lattice, 40),
            fps_brute(&lattice, 40)
        );
        // More centroids than points repeat the order.
        let few = cloud(5, 3);
        let f = farthest_point_sampling(&few, 8);
        assert_eq!(&f[5..], &f[..3]);
        // From GRID_FPS_POINTS points on, the sampling works cell by cell: a cloud, a cloud
        // whose points repeat, clusters far apart with empty cells between, and a lattice
        // whose distances tie everywhere (also across cells), every centroid of each.
        let mut repeated = cloud(400, 11);
        repeated.extend_from_within(..300);
        let clusters: Vec<[f32; 3]> = cloud(900, 12)
            .into_iter()
            .enumerate()
            .map(|(i, p)| [p[0] + (i % 3) as f32 * 40.0, p[1], p[2]])
            .collect();
        let lattice: Vec<[f32; 3]> = (0..600)
            .map(|i| [(i % 10) as f32, (i / 10 % 12) as f32, (i / 120) as f32])
            .collect();
        for (name, pts, m) in [
            ("cloud", cloud(GRID_FPS_POINTS, 10), 90),
            ("repeated", repeated, 120),
            ("clusters", clusters, 150),
            ("lattice", lattice, 600),
        ] {
            assert!(pts.len() >= GRID_FPS_POINTS);
            assert_eq!(
                farthest_point_sampling(&pts, m),
                fps_brute(&pts, m),
                "{name}"
            );
        }
    }

    #[test]
    fn ball_query_equals_brute_force() {
        let pts = cloud(400, 11);
        let cents: Vec<[f32; 3]> = farthest_point_sampling(&pts, 30)
            .iter()
            .map(|&i| pts[i as usize])
            .collect();
        for (r, k) in [(0.6f32, 12usize), (0.05, 4), (0.3, 32), (10.0, 16)] {
            assert_eq!(
                ball_query(&pts, &cents, r, k),
                ball_brute(&pts, &cents, r, k),
                "radius {r}"
            );
        }
        // Centroids that are not points (one far outside, so its ball holds nothing), and
        // points on a lattice whose distances fall exactly on the radius and the cells' edges.
        let off = [[2.05, 1.93, 0.5], [-7.0, 30.0, 0.0], [0.0, 0.0, 0.0]];
        assert_eq!(
            ball_query(&pts, &off, 0.4, 8),
            ball_brute(&pts, &off, 0.4, 8)
        );
        let lattice: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32 * 0.25, (i / 20) as f32 * 0.25, 0.0])
            .collect();
        for r in [0.25f32, 0.5, 0.75] {
            assert_eq!(
                ball_query(&lattice, &lattice, r, 16),
                ball_brute(&lattice, &lattice, r, 16),
                "radius {r}"
            );
        }
    }

    /// The ball query as a scan of every point in order.
    fn ball_brute(pts: &[[f32; 3]], cents: &[[f32; 3]], r: f32, k: usize) -> Vec<u32> {
        let mut out = Vec::new();
        for c in cents {
            let mut inside: Vec<u32> = (0..pts.len() as u32)
                .filter(|&i| dist2(pts[i as usize], *c) <= r * r)
                .take(k)
                .collect();
            if inside.is_empty() {
                let d = |i: u32| dist2(pts[i as usize], *c);
                let nearest = (0..pts.len() as u32).min_by(|&a, &b| d(a).total_cmp(&d(b)));
                inside.push(nearest.unwrap_or(0));
            }
            while inside.len() < k {
                inside.push(inside[0]);
            }
            out.extend(inside);
        }
        out
    }

    /// The three lexicographically smallest (squared distance, index) of `coarse` from `p`.
    fn brute_three(p: [f32; 3], coarse: &[[f32; 3]]) -> Vec<u32> {
        let mut all: Vec<(f32, u32)> = coarse
            .iter()
            .enumerate()
            .map(|(j, q)| (dist2(p, *q), j as u32))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.iter().take(3).map(|&(_, j)| j).collect()
    }

    #[test]
    fn three_nn_on_the_grid_is_brute_force_on_ties_lines_and_far_queries() {
        // Coarse points on a lattice (many exact ties), on a line (no area), one, two; queries
        // inside, on the lattice and far outside the coarse points' box.
        let lattice: Vec<[f32; 3]> = (0..400)
            .map(|i| [(i % 20) as f32 * 0.5, (i / 20) as f32 * 0.5, 0.0])
            .collect();
        let line: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.2, 3.0, 1.0]).collect();
        let mut queries = cloud(3000, 7)
            .iter()
            .map(|p| [p[0] * 3.0 - 1.0, p[1] * 3.0 - 1.0, p[2]])
            .collect::<Vec<_>>();
        queries.extend(lattice.iter().step_by(7).copied());
        queries.extend([[-40.0, 5.0, 0.0], [5.0, 60.0, 2.0], [100.0, -100.0, -3.0]]);
        for coarse in [
            lattice.clone(),
            line,
            cloud(512, 3),
            vec![[1.0, 1.0, 1.0]],
            vec![[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]],
        ] {
            let (idx, w) = three_nn(&queries, &coarse);
            for (i, p) in queries.iter().enumerate() {
                let want = brute_three(*p, &coarse);
                let got = &idx[i * 3..i * 3 + want.len()];
                assert_eq!(
                    got,
                    &want[..],
                    "query {p:?} of {} coarse points",
                    coarse.len()
                );
                let s: f32 = w[i * 3..i * 3 + 3].iter().sum();
                assert!((s - 1.0).abs() < 1e-5, "{s}");
            }
        }
    }

    #[test]
    fn three_nn_equals_brute_force_and_weights_sum_to_one() {
        let fine = cloud(200, 5);
        let coarse = cloud(25, 9);
        let (idx, w) = three_nn(&fine, &coarse);
        for (i, p) in fine.iter().enumerate() {
            let mut order: Vec<usize> = (0..coarse.len()).collect();
            order.sort_by(|&a, &b| dist2(*p, coarse[a]).total_cmp(&dist2(*p, coarse[b])));
            let got: Vec<usize> = idx[i * 3..i * 3 + 3].iter().map(|&j| j as usize).collect();
            assert_eq!(got, order[..3].to_vec());
            let s: f32 = w[i * 3..i * 3 + 3].iter().sum();
            assert!((s - 1.0).abs() < 1e-5);
            let d: Vec<f32> = got.iter().map(|&j| dist2(*p, coarse[j]).sqrt()).collect();
            let r: Vec<f32> = d.iter().map(|d| 1.0 / (d + 1e-8)).collect();
            let rs: f32 = r.iter().sum();
            for s in 0..3 {
                assert!((w[i * 3 + s] - r[s] / rs).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn a_dense_plan_is_three_nn_of_each_submaps_first_level() {
        let layers = crate::config::ModelConfig::tiny().sa;
        let subs = vec![cloud(256, 1), cloud(256, 2)];
        let plan = BatchPlan::new(&subs, &layers);
        let queries = [cloud(5000, 3), cloud(700, 4)];
        let query_refs: Vec<&[[f32; 3]]> = queries.iter().map(Vec::as_slice).collect();
        let dense = DensePlan::new(&plan, &query_refs);
        let n = layers[0].centroids;
        assert_eq!(dense.interp_idx.len(), 5700 * 3);
        let mut row = 0;
        for (b, q) in queries.iter().enumerate() {
            let coarse = &plan.levels[0].xyz[b * n..(b + 1) * n];
            for p in q {
                // Brute force: the three nearest centroids of the query's own submap.
                let mut order: Vec<usize> = (0..n).collect();
                order.sort_by(|&x, &y| dist2(*p, coarse[x]).total_cmp(&dist2(*p, coarse[y])));
                let got = &dense.interp_idx[row * 3..row * 3 + 3];
                for s in 0..3 {
                    assert_eq!(got[s] as usize, b * n + order[s], "query {row}");
                }
                let r: Vec<f32> = order[..3]
                    .iter()
                    .map(|&j| 1.0 / (dist2(*p, coarse[j]).sqrt() + 1e-8))
                    .collect();
                let rs: f32 = r.iter().sum();
                for (w, r) in dense.interp_w[row * 3..row * 3 + 3].iter().zip(&r) {
                    assert!((w - r / rs).abs() < 1e-5);
                }
                row += 1;
            }
        }
        // A submap's own points get the interpolation its plan gives them.
        let own_refs: Vec<&[[f32; 3]]> = subs.iter().map(Vec::as_slice).collect();
        let own = DensePlan::new(&plan, &own_refs);
        assert_eq!(own.interp_idx, plan.levels[0].interp_idx);
        assert_eq!(own.interp_w, plan.levels[0].interp_w);
    }

    #[test]
    fn batch_plan_offsets_indices_per_submap() {
        let layers = crate::config::ModelConfig::tiny().sa;
        let subs = vec![cloud(256, 1), cloud(256, 2)];
        let plan = BatchPlan::new(&subs, &layers);
        assert_eq!(plan.levels.len(), layers.len());
        let l0 = &plan.levels[0];
        assert_eq!(l0.xyz.len(), 2 * layers[0].centroids);
        // Submap 1's groups point into submap 1's rows only.
        let half = l0.group.len() / 2;
        assert!(l0.group[half..].iter().all(|&i| (256..512).contains(&i)));
        assert!(l0.group[..half].iter().all(|&i| i < 256));
        let single = BatchPlan::new(&subs[1..], &layers);
        assert_eq!(single.levels[0].xyz[..], l0.xyz[layers[0].centroids..]);
    }
}
