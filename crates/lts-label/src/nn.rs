//! Exact, capped nearest-neighbour search over one session's points.
//!
//! [`GridIndex`] answers `d(q) = min(true nearest distance, cap)` where the nearest distance is
//! the minimum over all target points of `sqrt(dist2(q, p))`, with [`dist2`] evaluated in f32
//! exactly as written (`(dx*dx + dy*dy) + dz*dz`). The result is bit-identical to
//! [`brute_force_nearest`]; only the work differs.
//!
//! Layout: a uniform grid of cubic cells (a few point spacings wide), grouped in bricks of
//! 4 x 4 x 4 cells. A dense table maps a brick to its occupied-brick number; each occupied brick
//! keeps a 64-bit mask of its non-empty cells, and the points are stored sorted by (brick in
//! Morton order, cell) as three coordinate arrays, so a cell is a contiguous run found by a
//! popcount. Empty space is skipped a brick or a cell at a time.
//!
//! Search: the box `q +- r` (r = current best distance, at most the cap) is walked brick by brick,
//! cell by cell, skipping every brick or cell whose nearest possible point is farther than the
//! current best. A [`Cursor`] answers queries in sequence and seeds each search with the
//! previous answer's point: queries arriving in spatial (Morton) order have neighbouring answers,
//! so the starting bound is already close to the result and the search touches one or two cells.

use lts_core::Aabb32;
pub use lts_core::spatial::dist2;
use rayon::prelude::*;

/// The reference: `min(sqrt(min over targets of dist2(q, t)), cap)`; `cap` when there is no
/// target. Non-finite targets are ignored, as [`GridIndex::build`] ignores them.
pub fn brute_force_nearest(q: [f32; 3], targets: &[[f32; 3]], cap: f32) -> f32 {
    let mut best = f32::INFINITY;
    for t in targets {
        if t.iter().all(|v| v.is_finite()) {
            best = best.min(dist2(q, *t));
        }
    }
    best.sqrt().min(cap)
}

const EMPTY: u32 = u32::MAX;
const NONE: u32 = u32::MAX;
/// Largest dense brick table (entries).
const MAX_BRICKS: u64 = 1 << 24;
/// Largest number of bricks along one axis (Morton keys hold 19 bits per axis).
const MAX_BRICK_AXIS: f32 = (1u32 << 19) as f32;
/// Points per occupied cell the automatic cell size aims at.
const TARGET_PER_CELL: f32 = 6.0;
/// Queries per parallel task in [`GridIndex::nearest_many`].
const CHUNK: usize = 4096;

/// Mask of the bits (cells of a brick, bit = x | y << 2 | z << 4) whose `axis` coordinate is in
/// `lo..=hi`.
const fn axis_mask(axis: u32, lo: u32, hi: u32) -> u64 {
    let mut m = 0u64;
    let mut bit = 0u32;
    while bit < 64 {
        let c = (bit >> (2 * axis)) & 3;
        if c >= lo && c <= hi {
            m |= 1u64 << bit;
        }
        bit += 1;
    }
    m
}

const fn axis_masks(axis: u32) -> [[u64; 4]; 4] {
    let mut t = [[0u64; 4]; 4];
    let mut lo = 0;
    while lo < 4 {
        let mut hi = lo;
        while hi < 4 {
            t[lo as usize][hi as usize] = axis_mask(axis, lo, hi);
            hi += 1;
        }
        lo += 1;
    }
    t
}

const MASKS: [[[u64; 4]; 4]; 3] = [axis_masks(0), axis_masks(1), axis_masks(2)];

/// The grid's tables and the order of its points: sorted by brick (in Morton order of the
/// brick coordinates), then by cell within the brick, then by input index.
struct Layout {
    /// Dense brick table: occupied-brick number, or [`EMPTY`].
    brick_table: Vec<u32>,
    /// Non-empty cells of each occupied brick.
    brick_mask: Vec<u64>,
    /// Each occupied brick's first entry in `cell_start`.
    brick_first: Vec<u32>,
    /// Each non-empty cell's first position in `order`, and the point count at the end.
    cell_start: Vec<u32>,
    /// Input index of each stored point.
    order: Vec<u32>,
}

impl Layout {
    /// Lays out points given as `codes` (`brick << 6 | cell`: the brick's entry in the dense
    /// table of `bdims` bricks, the cell's bit in the brick). A counting sort by brick, then a
    /// counting sort of each brick's points by cell: linear in the points, where one comparison
    /// sort of all of them is not.
    fn new(codes: &[u32], bdims: [i32; 3]) -> Self {
        let nb_total = bdims.iter().map(|d| *d as usize).product::<usize>();
        let mut brick_table = vec![0u32; nb_total];
        for &c in codes {
            brick_table[(c >> 6) as usize] += 1;
        }
        // Occupied bricks with their Morton keys and counts; the rest of the table is EMPTY.
        let (bx, by) = (bdims[0] as usize, bdims[1] as usize);
        let mut occupied: Vec<(u64, u32, u32)> = brick_table
            .par_iter_mut()
            .enumerate()
            .filter_map(|(lin, v)| {
                if *v == 0 {
                    *v = EMPTY;
                    return None;
                }
                let (x, y, z) = (lin % bx, (lin / bx) % by, lin / (bx * by));
                let key = lts_core::spatial::morton3(x as u32, y as u32, z as u32);
                Some((key, lin as u32, *v))
            })
            .collect();
        occupied.par_sort_unstable();
        let mut start = Vec::with_capacity(occupied.len() + 1);
        let mut acc = 0u32;
        for (rank, &(_, lin, count)) in occupied.iter().enumerate() {
            start.push(acc);
            acc += count;
            brick_table[lin as usize] = rank as u32;
        }
        start.push(acc);
        drop(occupied);

        // Stable scatter by brick: each brick's points in input order.
        let mut order = vec![0u32; codes.len()];
        let mut fill = start[..start.len() - 1].to_vec();
        for (i, &c) in codes.iter().enumerate() {
            let f = &mut fill[brick_table[(c >> 6) as usize] as usize];
            order[*f as usize] = i as u32;
            *f += 1;
        }
        drop(fill);

        // Within each brick: a counting sort by cell, stable, so each cell keeps input order.
        let brick_mask: Vec<u64> = split_by(&mut order, &start)
            .into_par_iter()
            .map_init(Vec::new, |buf: &mut Vec<u32>, o| {
                let mut at = [0u32; 65];
                for &i in o.iter() {
                    at[(codes[i as usize] & 63) as usize + 1] += 1;
                }
                let mut mask = 0u64;
                for bit in 0..64 {
                    if at[bit + 1] != 0 {
                        mask |= 1u64 << bit;
                    }
                    at[bit + 1] += at[bit];
                }
                buf.clear();
                buf.resize(o.len(), 0);
                for &i in o.iter() {
                    let a = &mut at[(codes[i as usize] & 63) as usize];
                    buf[*a as usize] = i;
                    *a += 1;
                }
                o.copy_from_slice(buf);
                mask
            })
            .collect();
        let mut brick_first = Vec::with_capacity(brick_mask.len() + 1);
        let mut cells = 0u32;
        for m in &brick_mask {
            brick_first.push(cells);
            cells += m.count_ones();
        }
        brick_first.push(cells);
        let mut cell_start = vec![0u32; cells as usize + 1];
        let (cells_part, last) = cell_start.split_at_mut(cells as usize);
        last[0] = codes.len() as u32;
        split_by(cells_part, &brick_first)
            .into_par_iter()
            .zip(split_by(&mut order, &start))
            .zip(start.par_iter())
            .for_each(|((cs, o), &s)| {
                let mut c = 0usize;
                let mut prev = u32::MAX;
                for (k, &i) in o.iter().enumerate() {
                    let bit = codes[i as usize] & 63;
                    if bit != prev {
                        cs[c] = s + k as u32;
                        c += 1;
                        prev = bit;
                    }
                }
            });
        brick_first.pop();
        Self {
            brick_table,
            brick_mask,
            brick_first,
            cell_start,
            order,
        }
    }
}

/// Splits `v` into the consecutive runs `bounds[i]..bounds[i + 1]` (bounds start at 0 and end
/// at `v.len()`).
fn split_by<'a, T>(mut v: &'a mut [T], bounds: &[u32]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(bounds.len().saturating_sub(1));
    for w in bounds.windows(2) {
        let (a, b) = std::mem::take(&mut v).split_at_mut((w[1] - w[0]) as usize);
        out.push(a);
        v = b;
    }
    out
}

/// An exact nearest-neighbour index over one point set, for distances up to a cap.
#[derive(Debug, Clone)]
pub struct GridIndex {
    origin: [f32; 3],
    cell: f32,
    inv_cell: f32,
    dims: [i32; 3],
    bdims: [i32; 3],
    brick_table: Vec<u32>,
    brick_mask: Vec<u64>,
    brick_first: Vec<u32>,
    cell_start: Vec<u32>,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    cap: f32,
    /// Search bound: the smallest f32 above `cap * cap`, so that every point whose distance
    /// rounds below the cap is found.
    cap2: f32,
    /// Margin (metres) against rounding in cell bounds.
    eps: f32,
}

impl GridIndex {
    /// Builds the index over the finite points of `points`; distances are capped at `cap`
    /// (metres, > 0). `cell` fixes the cell edge; `None` picks one from the point density
    /// (about [`TARGET_PER_CELL`] points per occupied cell on surface-like data).
    pub fn build(points: &[[f32; 3]], cap: f32, cell: Option<f32>) -> Self {
        let pts: std::borrow::Cow<'_, [[f32; 3]]> =
            if points.par_iter().all(|p| p.iter().all(|v| v.is_finite())) {
                std::borrow::Cow::Borrowed(points)
            } else {
                std::borrow::Cow::Owned(
                    points
                        .par_iter()
                        .copied()
                        .filter(|p| p.iter().all(|v| v.is_finite()))
                        .collect(),
                )
            };
        let cap = if cap.is_finite() && cap > 0.0 {
            cap
        } else {
            f32::MAX.sqrt() * 0.5
        };
        let (min, max) = bbox(&pts);
        let ext = [max[0] - min[0], max[1] - min[1], max[2] - min[2]];
        let mut c = match cell {
            Some(c) if c.is_finite() && c > 0.0 => c,
            _ => auto_cell(&pts, min, ext),
        };
        let max_ext = ext[0].max(ext[1]).max(ext[2]);
        c = c.max(max_ext * 1e-6).max(1e-6);
        loop {
            let b: Vec<f32> = ext
                .iter()
                .map(|e| ((e / c).floor() + 1.0) / 4.0)
                .map(f32::ceil)
                .collect();
            let total = b.iter().map(|v| *v as f64).product::<f64>();
            if total <= MAX_BRICKS as f64 && b.iter().all(|v| *v <= MAX_BRICK_AXIS) {
                break;
            }
            c *= 1.25;
        }
        let inv_cell = 1.0 / c;
        let dims = [0, 1, 2].map(|a| {
            if pts.is_empty() {
                1
            } else {
                ((ext[a] * inv_cell).floor() as i32) + 1
            }
        });
        let bdims = dims.map(|d| (d + 3) / 4);
        let mag = min
            .iter()
            .chain(max.iter())
            .fold(0.0f32, |m, v| m.max(v.abs()))
            .max(max_ext);
        let eps = mag * (1.0 / 524_288.0) + 1e-6;

        // `p - min` is never negative, so truncation is the floor (and needs no libm call).
        let cell_of = |p: &[f32; 3]| -> [i32; 3] {
            let c = |a: usize| (((p[a] - min[a]) * inv_cell) as i32).clamp(0, dims[a] - 1);
            [c(0), c(1), c(2)]
        };
        // Each point's brick (its entry in the dense brick table) and its cell in the brick.
        let codes: Vec<u32> = pts
            .par_iter()
            .map(|p| {
                let c = cell_of(p);
                let lin = (c[0] >> 2) as u32
                    + bdims[0] as u32 * ((c[1] >> 2) as u32 + bdims[1] as u32 * (c[2] >> 2) as u32);
                let bit = (c[0] & 3) | ((c[1] & 3) << 2) | ((c[2] & 3) << 4);
                (lin << 6) | bit as u32
            })
            .collect();
        let layout = Layout::new(&codes, bdims);
        let n = pts.len();
        let (mut xs, mut ys, mut zs) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
        xs.par_chunks_mut(CHUNK)
            .zip(ys.par_chunks_mut(CHUNK))
            .zip(zs.par_chunks_mut(CHUNK))
            .zip(layout.order.par_chunks(CHUNK))
            .for_each(|(((x, y), z), o)| {
                for (k, &i) in o.iter().enumerate() {
                    let p = pts[i as usize];
                    (x[k], y[k], z[k]) = (p[0], p[1], p[2]);
                }
            });
        let Layout {
            brick_table,
            brick_mask,
            brick_first,
            cell_start,
            ..
        } = layout;
        tracing::debug!(
            points = n,
            cell_m = c,
            bricks = brick_mask.len(),
            cells = cell_start.len() - 1,
            "built nearest-neighbour grid"
        );
        Self {
            origin: min,
            cell: c,
            inv_cell,
            dims,
            bdims,
            brick_table,
            brick_mask,
            brick_first,
            cell_start,
            xs,
            ys,
            zs,
            cap,
            cap2: (cap * cap).next_up(),
            eps,
        }
    }

    /// Number of (finite) target points.
    pub fn len(&self) -> usize {
        self.xs.len()
    }

    /// True when the index holds no point (every query answers the cap).
    pub fn is_empty(&self) -> bool {
        self.xs.is_empty()
    }

    /// The cell edge in metres.
    pub fn cell_size(&self) -> f32 {
        self.cell
    }

    /// The distance cap in metres.
    pub fn cap(&self) -> f32 {
        self.cap
    }

    /// Number of non-empty cells.
    pub fn occupied_cells(&self) -> usize {
        self.cell_start.len().saturating_sub(1)
    }

    /// A sequential query cursor (keeps the previous answer as the next starting bound).
    pub fn cursor(&self) -> Cursor<'_> {
        Cursor {
            index: self,
            hint: NONE,
        }
    }

    /// `min(nearest distance, cap)` for one query.
    pub fn nearest(&self, q: [f32; 3]) -> f32 {
        self.cursor().nearest(q)
    }

    /// `min(nearest distance, cap)` for every query, in parallel (rayon); best when the queries
    /// are spatially sorted.
    pub fn nearest_many(&self, queries: &[[f32; 3]]) -> Vec<f32> {
        let mut out = vec![0.0f32; queries.len()];
        out.par_chunks_mut(CHUNK)
            .zip(queries.par_chunks(CHUNK))
            .for_each(|(o, q)| Blocks::new(self).nearest_into(q, o));
        out
    }

    /// A block searcher (fastest for spatially sorted queries).
    pub fn blocks(&self) -> Blocks<'_> {
        Blocks::new(self)
    }

    #[inline]
    fn point(&self, i: u32) -> [f32; 3] {
        let i = i as usize;
        [self.xs[i], self.ys[i], self.zs[i]]
    }

    /// Lower bound of the distance from `q` to axis `a`'s cell interval `i`, minus the margin.
    #[inline]
    fn gap(&self, q: f32, a: usize, lo_cell: i32, hi_cell: i32) -> f32 {
        let lo = self.origin[a] + lo_cell as f32 * self.cell;
        let hi = self.origin[a] + (hi_cell + 1) as f32 * self.cell;
        ((lo - q).max(q - hi) - self.eps).max(0.0)
    }

    /// The smallest `dist2(q, p)` below `best2` over all points, with its point; returns the
    /// inputs unchanged when no point is closer.
    fn search(&self, q: [f32; 3], mut best2: f32, mut best_i: u32) -> (f32, u32) {
        if self.xs.is_empty() {
            return (best2, best_i);
        }
        let r = best2.sqrt() + self.eps;
        let mut lo = [0i32; 3];
        let mut hi = [0i32; 3];
        for a in 0..3 {
            let l = ((q[a] - r - self.origin[a]) * self.inv_cell)
                .floor()
                .max(0.0);
            let h = ((q[a] + r - self.origin[a]) * self.inv_cell)
                .floor()
                .min((self.dims[a] - 1) as f32);
            if l.is_nan() || h.is_nan() || l > h {
                return (best2, best_i);
            }
            lo[a] = l as i32;
            hi[a] = h as i32;
        }
        let [qx, qy, qz] = q;
        for bz in (lo[2] >> 2)..=(hi[2] >> 2) {
            let gz = self.gap(qz, 2, bz * 4, bz * 4 + 3);
            let gz2 = gz * gz;
            if gz2 > best2 {
                continue;
            }
            for by in (lo[1] >> 2)..=(hi[1] >> 2) {
                let gy = self.gap(qy, 1, by * 4, by * 4 + 3);
                let gyz2 = gy * gy + gz2;
                if gyz2 > best2 {
                    continue;
                }
                let row =
                    self.bdims[0] as usize * (by as usize + self.bdims[1] as usize * bz as usize);
                for bx in (lo[0] >> 2)..=(hi[0] >> 2) {
                    let b = self.brick_table[row + bx as usize];
                    if b == EMPTY {
                        continue;
                    }
                    let gx = self.gap(qx, 0, bx * 4, bx * 4 + 3);
                    if gx * gx + gyz2 > best2 {
                        continue;
                    }
                    let base = [bx * 4, by * 4, bz * 4];
                    let range = |a: usize| -> (usize, usize) {
                        (
                            (lo[a] - base[a]).max(0) as usize,
                            (hi[a] - base[a]).min(3) as usize,
                        )
                    };
                    let (x0, x1) = range(0);
                    let (y0, y1) = range(1);
                    let (z0, z1) = range(2);
                    let full = self.brick_mask[b as usize];
                    let mut m = full & MASKS[0][x0][x1] & MASKS[1][y0][y1] & MASKS[2][z0][z1];
                    let first = self.brick_first[b as usize] as usize;
                    while m != 0 {
                        let bit = m.trailing_zeros();
                        m &= m - 1;
                        let cx = base[0] + (bit & 3) as i32;
                        let cy = base[1] + ((bit >> 2) & 3) as i32;
                        let cz = base[2] + ((bit >> 4) & 3) as i32;
                        let gx = self.gap(qx, 0, cx, cx);
                        let gy = self.gap(qy, 1, cy, cy);
                        let gz = self.gap(qz, 2, cz, cz);
                        if gx * gx + gy * gy + gz * gz > best2 {
                            continue;
                        }
                        let rank = (full & ((1u64 << bit) - 1)).count_ones() as usize;
                        let s = self.cell_start[first + rank] as usize;
                        let e = self.cell_start[first + rank + 1] as usize;
                        let (xs, ys, zs) = (&self.xs[s..e], &self.ys[s..e], &self.zs[s..e]);
                        for (k, ((x, y), z)) in xs.iter().zip(ys).zip(zs).enumerate() {
                            let dx = qx - x;
                            let dy = qy - y;
                            let dz = qz - z;
                            let d2 = dx * dx + dy * dy + dz * dz;
                            if d2 < best2 {
                                best2 = d2;
                                best_i = (s + k) as u32;
                            }
                        }
                    }
                }
            }
        }
        (best2, best_i)
    }
}

/// Answers queries one after another, starting each search from the previous answer.
///
/// Results do not depend on the order of the queries (the search is exact); the order only
/// decides the speed.
#[derive(Debug, Clone)]
pub struct Cursor<'a> {
    index: &'a GridIndex,
    hint: u32,
}

impl Cursor<'_> {
    /// `min(nearest distance, cap)` for `q`; the cap for a non-finite query.
    pub fn nearest(&mut self, q: [f32; 3]) -> f32 {
        let ix = self.index;
        let (mut b2, mut bi) = (ix.cap2, NONE);
        if self.hint != NONE {
            let d2 = dist2(q, ix.point(self.hint));
            if d2 < b2 {
                b2 = d2;
                bi = self.hint;
            }
        } else {
            // No previous answer: try a small radius first (exact when it finds anything).
            let small = (4.0 * ix.cell * ix.cell).min(b2);
            let (s2, si) = ix.search(q, small, NONE);
            if si != NONE {
                b2 = s2;
                bi = si;
            }
        }
        let (b2, bi) = if bi == NONE || bi == self.hint {
            ix.search(q, b2, bi)
        } else {
            (b2, bi)
        };
        if bi != NONE {
            self.hint = bi;
        }
        b2.sqrt().min(ix.cap)
    }
}

/// Queries per block of [`Blocks`].
const BLOCK: usize = 16;

/// Answers spatially sorted queries in blocks: the target points around a block of
/// consecutive queries are gathered once into contiguous arrays and every query of the block
/// is scanned against them (a branch-free loop the compiler vectorises). A query's result is
/// exact when its best distance is within the gathered region's margin around it; the few
/// others (far from every target: the dynamic points) fall back to the cursor search, seeded
/// with the block's best.
#[derive(Debug, Clone)]
pub struct Blocks<'a> {
    index: &'a GridIndex,
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Margin gathered around a block's box (metres).
    reach: f32,
    /// Queries per block.
    block: usize,
}

impl<'a> Blocks<'a> {
    /// A block searcher over `index`.
    pub fn new(index: &'a GridIndex) -> Self {
        Self {
            index,
            xs: Vec::new(),
            ys: Vec::new(),
            zs: Vec::new(),
            reach: (0.6 * index.cell).min(index.cap),
            block: BLOCK,
        }
    }

    /// Changes the block size (queries) and the margin gathered around a block (metres).
    pub fn with_shape(mut self, block: usize, reach: f32) -> Self {
        self.block = block.max(1);
        if reach.is_finite() && reach > 0.0 {
            self.reach = reach.min(self.index.cap);
        }
        self
    }

    /// Writes `min(nearest distance, cap)` of every query to `out` (same length).
    pub fn nearest_into(&mut self, queries: &[[f32; 3]], out: &mut [f32]) {
        let b = self.block;
        for (q, o) in queries.chunks(b).zip(out.chunks_mut(b)) {
            self.block(q, o);
        }
    }

    fn block(&mut self, qs: &[[f32; 3]], out: &mut [f32]) {
        let ix = self.index;
        if ix.xs.is_empty() {
            out.fill(ix.cap);
            return;
        }
        let bounds = Aabb32::of(qs.iter().copied());
        let (lo, hi) = (bounds.min, bounds.max);
        let span = bounds.longest_side();
        // NaN or a block spread over a large region: halve it (Morton order keeps halves
        // compact) down to single queries, which use the cursor search.
        if span.is_nan() || span > 4.0 * self.reach {
            if qs.len() == 1 {
                let mut c = ix.cursor();
                out[0] = c.nearest(qs[0]);
            } else {
                let h = qs.len() / 2;
                let (qa, qb) = qs.split_at(h);
                let (oa, ob) = out.split_at_mut(h);
                self.block(qa, oa);
                self.block(qb, ob);
            }
            return;
        }
        let r = self.reach + ix.eps;
        let mut cl = [0i32; 3];
        let mut ch = [0i32; 3];
        for a in 0..3 {
            let l = ((lo[a] - r - ix.origin[a]) * ix.inv_cell).floor();
            let h = ((hi[a] + r - ix.origin[a]) * ix.inv_cell).floor();
            cl[a] = l.clamp(-1.0, ix.dims[a] as f32) as i32;
            ch[a] = h.clamp(-1.0, ix.dims[a] as f32) as i32;
        }
        // The gathered region's box; points outside it are at least the margin away.
        // Only points inside the block's box grown by the reach are kept; every point within
        // that box is kept, so a query whose best distance is at most its distance to the
        // box's boundary is exact.
        let bl = [0, 1, 2].map(|a| lo[a] - r);
        let bh = [0, 1, 2].map(|a| hi[a] + r);
        self.gather(cl, ch, bl, bh);
        let bl = bl.map(|v| v + ix.eps);
        let bh = bh.map(|v| v - ix.eps);
        let n = self.xs.len();
        let cap2 = ix.cap2;
        for (q, o) in qs.iter().zip(out.iter_mut()) {
            let mut best2 = crate::scan::nearest2(*q, [&self.xs, &self.ys, &self.zs]);
            let mut g = f32::INFINITY;
            for a in 0..3 {
                g = g.min(q[a] - bl[a]).min(bh[a] - q[a]);
            }
            let g2 = if g > 0.0 { g * g } else { 0.0 };
            if best2 > g2 && g2 < cap2 {
                let start = if n > 0 && best2 < cap2 { best2 } else { cap2 };
                best2 = ix.search(*q, start, NONE).0;
            }
            *o = best2.sqrt().min(ix.cap);
        }
    }

    /// Appends the index's stored points `range` that lie in the box `bl..=bh` to the scan
    /// arrays ([`crate::scan::keep_inside`]).
    fn keep_inside(&mut self, range: std::ops::Range<usize>, bl: [f32; 3], bh: [f32; 3]) {
        let ix = self.index;
        let src = [&ix.xs[range.clone()], &ix.ys[range.clone()], &ix.zs[range]];
        crate::scan::keep_inside(src, bl, bh, [&mut self.xs, &mut self.ys, &mut self.zs]);
    }

    /// Copies the points of cells `cl..=ch` (clamped to the grid) into the scan arrays,
    /// padded to a multiple of [`crate::scan::CHUNK`] with far points.
    fn gather(&mut self, cl: [i32; 3], ch: [i32; 3], bl: [f32; 3], bh: [f32; 3]) {
        let ix = self.index;
        self.xs.clear();
        self.ys.clear();
        self.zs.clear();
        let lo = [0, 1, 2].map(|a| cl[a].max(0));
        let hi = [0, 1, 2].map(|a| ch[a].min(ix.dims[a] - 1));
        if (0..3).all(|a| lo[a] <= hi[a]) {
            for bz in (lo[2] >> 2)..=(hi[2] >> 2) {
                for by in (lo[1] >> 2)..=(hi[1] >> 2) {
                    let row =
                        ix.bdims[0] as usize * (by as usize + ix.bdims[1] as usize * bz as usize);
                    for bx in (lo[0] >> 2)..=(hi[0] >> 2) {
                        let b = ix.brick_table[row + bx as usize];
                        if b == EMPTY {
                            continue;
                        }
                        let base = [bx * 4, by * 4, bz * 4];
                        let range = |a: usize| -> (usize, usize) {
                            (
                                (lo[a] - base[a]).max(0) as usize,
                                (hi[a] - base[a]).min(3) as usize,
                            )
                        };
                        let (x0, x1) = range(0);
                        let (y0, y1) = range(1);
                        let (z0, z1) = range(2);
                        let full = ix.brick_mask[b as usize];
                        let mut m = full & MASKS[0][x0][x1] & MASKS[1][y0][y1] & MASKS[2][z0][z1];
                        let first = ix.brick_first[b as usize] as usize;
                        // Runs of consecutive cells are contiguous in memory: copy them at once.
                        while m != 0 {
                            let bit = m.trailing_zeros();
                            let run = (m >> bit).trailing_ones();
                            m &= !(((1u128 << (bit + run)) - 1) as u64);
                            let rank = (full & ((1u64 << bit) - 1)).count_ones() as usize;
                            let s = ix.cell_start[first + rank] as usize;
                            let e = ix.cell_start[first + rank + run as usize] as usize;
                            self.keep_inside(s..e, bl, bh);
                        }
                    }
                }
            }
        }
        let pad = self.xs.len().next_multiple_of(crate::scan::CHUNK) - self.xs.len();
        const FAR: f32 = 1.0e15;
        for _ in 0..pad {
            self.xs.push(FAR);
            self.ys.push(FAR);
            self.zs.push(FAR);
        }
    }
}

/// The bounding box of `pts` (computed in parallel); zeros when there is no point.
fn bbox(pts: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    if pts.is_empty() {
        return ([0.0; 3], [0.0; 3]);
    }
    let b = pts
        .par_iter()
        .fold(Aabb32::empty, |mut b, p| {
            b.grow(*p);
            b
        })
        .reduce(Aabb32::empty, Aabb32::union);
    (b.min, b.max)
}

/// Sample points per occupied cell of edge `t`, on a grid starting at `origin` (at or below
/// every sample point).
fn per_cell(sample: &[[f32; 3]], origin: [f32; 3], t: f32) -> f32 {
    let inv = 1.0 / t;
    // `p - origin` is never negative, so truncation is the floor. [`auto_cell`]'s edges keep
    // the grid under 2^17 cells a side; the clamp only guards the 21-bit packing.
    let mut cells: Vec<u64> = sample
        .par_iter()
        .map(|p| {
            let c = |a: usize| (((p[a] - origin[a]) * inv) as u64).min((1 << 21) - 1);
            c(0) | (c(1) << 21) | (c(2) << 42)
        })
        .collect();
    cells.par_sort_unstable();
    cells.dedup();
    sample.len() as f32 / cells.len().max(1) as f32
}

/// A cell edge giving about [`TARGET_PER_CELL`] points per occupied cell, assuming points on
/// surfaces (count per cell ~ edge squared), estimated on a strided sample.
fn auto_cell(pts: &[[f32; 3]], origin: [f32; 3], ext: [f32; 3]) -> f32 {
    let max_ext = ext[0].max(ext[1]).max(ext[2]);
    if pts.len() < 2 || max_ext <= 0.0 {
        return 1.0;
    }
    let stride = (pts.len() / 65_536).max(1);
    let sample: Vec<[f32; 3]> = pts.iter().step_by(stride).copied().collect();
    // Aim the sample at ~8 points per cell so that its occupancy matches the full set's.
    let aim = 8.0f32.min(sample.len() as f32 / 4.0).max(1.0);
    let mut t = max_ext / (sample.len() as f32).sqrt();
    let mut m = per_cell(&sample, origin, t);
    for _ in 0..4 {
        let f = (aim / m).sqrt().clamp(0.25, 4.0);
        if (f - 1.0).abs() < 0.1 {
            break;
        }
        t *= f;
        m = per_cell(&sample, origin, t);
    }
    let full = m * stride as f32;
    t * (TARGET_PER_CELL / full).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{Rng, surface_cloud};

    fn check(targets: &[[f32; 3]], queries: &[[f32; 3]], cap: f32, cell: Option<f32>) {
        let ix = GridIndex::build(targets, cap, cell);
        let got = ix.nearest_many(queries);
        let mut cur = ix.cursor();
        for (q, g) in queries.iter().zip(&got) {
            let want = brute_force_nearest(*q, targets, cap);
            assert_eq!(g.to_bits(), want.to_bits(), "q={q:?} got {g} want {want}");
            assert_eq!(cur.nearest(*q).to_bits(), want.to_bits());
            assert_eq!(ix.nearest(*q).to_bits(), want.to_bits());
        }
    }

    #[test]
    fn random_cloud_matches_brute_force() {
        let mut r = Rng::new(1);
        let t: Vec<[f32; 3]> = (0..3000).map(|_| r.point(10.0)).collect();
        let q: Vec<[f32; 3]> = (0..2000).map(|_| r.point(14.0)).collect();
        check(&t, &q, 2.0, None);
        check(&t, &q, 0.3, None);
        check(&t, &q, 5.0, Some(0.05));
        check(&t, &q, 1.0, Some(7.0));
    }

    #[test]
    fn surface_cloud_matches_brute_force_in_morton_order() {
        let mut t = surface_cloud(4000, 2, 0.0);
        let mut q = surface_cloud(3000, 3, 0.02);
        crate::bench::morton_sort(&mut t);
        crate::bench::morton_sort(&mut q);
        check(&t, &q, 2.0, None);
        check(&t, &q, 0.5, None);
    }

    #[test]
    fn far_queries_get_the_cap() {
        let mut r = Rng::new(3);
        let t: Vec<[f32; 3]> = (0..500).map(|_| r.point(1.0)).collect();
        let q: Vec<[f32; 3]> = (0..300)
            .map(|_| {
                let p = r.point(1.0);
                [p[0] + 50.0, p[1] - 30.0, p[2] * 100.0]
            })
            .collect();
        check(&t, &q, 2.0, None);
        let ix = GridIndex::build(&t, 2.0, None);
        assert_eq!(ix.nearest([100.0, 0.0, 0.0]), 2.0);
    }

    /// The reference layout: one comparison sort of (brick Morton key, cell bit, index), then
    /// the tables read off the sorted sequence.
    fn reference_layout(codes: &[u32], bdims: [i32; 3]) -> Layout {
        let (bx, by) = (bdims[0] as u32, bdims[1] as u32);
        let key = |c: u32| {
            let lin = c >> 6;
            let m = lts_core::spatial::morton3(lin % bx, (lin / bx) % by, lin / (bx * by));
            (m, c & 63)
        };
        let mut order: Vec<u32> = (0..codes.len() as u32).collect();
        order.sort_by_key(|&i| (key(codes[i as usize]), i));
        let nb_total = bdims.iter().map(|d| *d as usize).product::<usize>();
        let (mut table, mut mask, mut first, mut starts) =
            (vec![EMPTY; nb_total], Vec::new(), Vec::new(), Vec::new());
        let mut prev: Option<u32> = None;
        for (k, &i) in order.iter().enumerate() {
            let c = codes[i as usize];
            if prev.is_none_or(|p| p >> 6 != c >> 6) {
                table[(c >> 6) as usize] = mask.len() as u32;
                mask.push(0u64);
                first.push(starts.len() as u32);
            }
            if prev != Some(c) {
                starts.push(k as u32);
                *mask.last_mut().unwrap() |= 1 << (c & 63);
            }
            prev = Some(c);
        }
        starts.push(codes.len() as u32);
        Layout {
            brick_table: table,
            brick_mask: mask,
            brick_first: first,
            cell_start: starts,
            order,
        }
    }

    #[test]
    fn layout_equals_one_comparison_sort() {
        let mut r = Rng::new(11);
        for (n, bdims) in [
            (0usize, [1, 1, 1]),
            (1, [2, 1, 1]),
            (5000, [7, 5, 3]),
            (20_000, [3, 40, 2]),
        ] {
            let nb = bdims.iter().product::<i32>() as u32;
            // Clustered codes: a few bricks hold most points, many cells repeat.
            let codes: Vec<u32> = (0..n)
                .map(|_| {
                    let b = if r.f32() < 0.7 {
                        (r.f32() * 4.0) as u32 % nb
                    } else {
                        (r.f32() * nb as f32) as u32 % nb
                    };
                    (b << 6) | ((r.f32() * 64.0) as u32 & 63)
                })
                .collect();
            let got = Layout::new(&codes, bdims);
            let want = reference_layout(&codes, bdims);
            assert_eq!(got.order, want.order, "n={n}");
            assert_eq!(got.brick_table, want.brick_table);
            assert_eq!(got.brick_mask, want.brick_mask);
            assert_eq!(got.brick_first, want.brick_first);
            assert_eq!(got.cell_start, want.cell_start);
        }
    }

    #[test]
    fn duplicates_single_point_and_empty() {
        let dup = vec![[1.0f32, 2.0, 3.0]; 100];
        let mut r = Rng::new(4);
        let q: Vec<[f32; 3]> = (0..400).map(|_| r.point(4.0)).collect();
        check(&dup, &q, 2.0, None);
        check(&dup[..1], &q, 2.0, None);
        check(&[], &q, 2.0, None);
        let ix = GridIndex::build(&[], 1.5, None);
        assert!(ix.is_empty());
        assert_eq!(ix.nearest([0.0; 3]), 1.5);
        // exact hit
        assert_eq!(
            GridIndex::build(&dup, 2.0, None).nearest([1.0, 2.0, 3.0]),
            0.0
        );
    }

    #[test]
    fn sparse_clusters_with_empty_cells_between() {
        let mut r = Rng::new(5);
        let mut t = Vec::new();
        for c in 0..6 {
            let o = [c as f32 * 7.0, (c % 2) as f32 * 5.0, 0.0];
            for _ in 0..200 {
                let p = r.point(0.3);
                t.push([o[0] + p[0], o[1] + p[1], o[2] + p[2]]);
            }
        }
        let q: Vec<[f32; 3]> = (0..1500)
            .map(|_| {
                let p = r.point(1.0);
                [p[0] * 45.0, p[1] * 8.0, p[2] * 3.0]
            })
            .collect();
        check(&t, &q, 3.0, None);
        check(&t, &q, 3.0, Some(0.1));
    }

    #[test]
    fn non_finite_points_are_ignored() {
        let t = vec![
            [0.0f32, 0.0, 0.0],
            [f32::NAN, 0.0, 0.0],
            [1.0, 1.0, f32::INFINITY],
        ];
        let ix = GridIndex::build(&t, 2.0, None);
        assert_eq!(ix.len(), 1);
        assert_eq!(ix.nearest([1.0, 0.0, 0.0]), 1.0);
        assert_eq!(ix.nearest([f32::NAN, 0.0, 0.0]), 2.0);
    }

    #[test]
    fn far_from_origin_coordinates() {
        let mut r = Rng::new(6);
        let t: Vec<[f32; 3]> = (0..2000)
            .map(|_| {
                let p = r.point(5.0);
                [p[0] + 4000.0, p[1] - 3000.0, p[2] + 200.0]
            })
            .collect();
        let q: Vec<[f32; 3]> = (0..1000)
            .map(|_| {
                let p = r.point(7.0);
                [p[0] + 4000.0, p[1] - 3000.0, p[2] + 200.0]
            })
            .collect();
        check(&t, &q, 2.0, None);
    }
}
