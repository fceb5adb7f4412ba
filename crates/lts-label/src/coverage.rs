//! Where a session looked: a 2-D occupancy grid of observed cells, optionally limited to the
//! sensor's range around its trajectory.
//!
//! A point of session k is compared with session j only where j [`Coverage::covers`] it, so
//! that what j never observed cannot make k's points look dynamic.

use rayon::prelude::*;

/// Largest grid (cells) before the cell edge is enlarged.
const MAX_CELLS: u64 = 1 << 30;
/// Points per parallel task when marking observed cells.
const CHUNK: usize = 1 << 16;
/// Largest grid (64-cell words) marked in parallel: each task keeps its own copy.
const MAX_PAR_WORDS: usize = 1 << 17;

/// A session's observed area on the ground plane (x, y), as a bitset over its bounding box.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Coverage {
    origin: [f32; 2],
    cell: f32,
    inv: f32,
    nx: usize,
    ny: usize,
    bits: Vec<u64>,
}

impl Coverage {
    /// Cells (edge `cell` metres) that hold at least one finite point of `points`, dilated by
    /// `dilate` cells in x and y. When `sensors` is given as (positions, range), a cell is kept
    /// only if its centre lies within `range` metres (in x, y) of some sensor position.
    pub fn from_points(
        points: &[[f32; 3]],
        cell: f32,
        dilate: u32,
        sensors: Option<(&[[f32; 3]], f32)>,
    ) -> Self {
        let mut b = CoverageBuilder::new(finite_box(points), cell, dilate);
        b.mark(points);
        b.finish(sensors)
    }

    /// Keeps only cells whose centre is within `range` (x, y) of one of `positions`.
    fn restrict_to_range(&mut self, positions: &[[f32; 3]], range: f32) {
        let mut near = vec![0u64; self.bits.len()];
        let rc = (range / self.cell).ceil() as isize + 1;
        let r2 = range * range;
        let mut done = std::collections::HashSet::new();
        for p in positions
            .iter()
            .filter(|p| p[0].is_finite() && p[1].is_finite())
        {
            // One disc per sensor cell: positions closer than a cell are merged (conservative
            // by half a cell diagonal, which the occupancy test bounds anyway).
            let c = (
                ((p[0] - self.origin[0]) * self.inv).floor() as isize,
                ((p[1] - self.origin[1]) * self.inv).floor() as isize,
            );
            if !done.insert(c) {
                continue;
            }
            for y in (c.1 - rc).max(0)..=(c.1 + rc).min(self.ny as isize - 1) {
                for x in (c.0 - rc).max(0)..=(c.0 + rc).min(self.nx as isize - 1) {
                    let cx = self.origin[0] + (x as f32 + 0.5) * self.cell;
                    let cy = self.origin[1] + (y as f32 + 0.5) * self.cell;
                    let (dx, dy) = (cx - p[0], cy - p[1]);
                    if dx * dx + dy * dy <= r2 {
                        let j = y as usize * self.nx + x as usize;
                        near[j / 64] |= 1 << (j % 64);
                    }
                }
            }
        }
        for (b, n) in self.bits.iter_mut().zip(near) {
            *b &= n;
        }
    }

    #[inline]
    fn index(&self, x: f32, y: f32) -> Option<usize> {
        let fx = (x - self.origin[0]) * self.inv;
        let fy = (y - self.origin[1]) * self.inv;
        // NaN fails every comparison. For v >= 0, floor(v) < n exactly when v < n, and the
        // truncation below is the floor (without a libm call per query).
        if fx >= 0.0 && fy >= 0.0 && fx < self.nx as f32 && fy < self.ny as f32 {
            let (ix, iy) = (fx as usize, fy as usize);
            (ix < self.nx && iy < self.ny).then_some(iy * self.nx + ix)
        } else {
            None
        }
    }

    /// True when the session observed the ground cell under `p`.
    #[inline]
    pub fn covers(&self, p: [f32; 3]) -> bool {
        self.index(p[0], p[1])
            .is_some_and(|i| self.bits[i / 64] & (1 << (i % 64)) != 0)
    }

    /// Number of covered cells.
    pub fn covered_cells(&self) -> usize {
        self.bits.iter().map(|w| w.count_ones() as usize).sum()
    }

    /// The cell edge in metres (the requested one unless the area forced a coarser grid).
    pub fn cell_size(&self) -> f32 {
        self.cell
    }
}

/// The x, y bounds of the finite points of `points` (`None` when there is none): what a
/// [`CoverageBuilder`] is sized by.
pub fn finite_box(points: &[[f32; 3]]) -> Option<Box2> {
    points
        .par_iter()
        .filter(|p| finite(p))
        .map(|p| ([p[0], p[1]], [p[0], p[1]]))
        .reduce_with(union)
}

/// An x, y bounding box: least and greatest corner.
pub type Box2 = ([f32; 2], [f32; 2]);

/// The smallest box holding both.
pub fn union((l1, h1): Box2, (l2, h2): Box2) -> Box2 {
    (
        [l1[0].min(l2[0]), l1[1].min(l2[1])],
        [h1[0].max(h2[0]), h1[1].max(h2[1])],
    )
}

fn finite(p: &[f32; 3]) -> bool {
    p[0].is_finite() && p[1].is_finite()
}

/// A [`Coverage`] built from points given in parts: sized by the finite points' box (from
/// [`finite_box`] and [`union`] over the parts), then every part marked, then finished. The
/// result is [`Coverage::from_points`] of all the parts, whatever the parts.
pub struct CoverageBuilder {
    cov: Coverage,
    dilate: u32,
    seen: Vec<u64>,
}

impl CoverageBuilder {
    /// An empty grid over `bounds` (none: a coverage of nothing), cells of `cell` metres (1 m
    /// when not positive; doubled until the grid has at most 2^30 cells), to be dilated by
    /// `dilate` cells.
    pub fn new(bounds: Option<Box2>, cell: f32, dilate: u32) -> Self {
        let mut cell = if cell.is_finite() && cell > 0.0 {
            cell
        } else {
            1.0
        };
        let Some((lo, hi)) = bounds else {
            let cov = Coverage {
                origin: [0.0; 2],
                cell,
                inv: 1.0 / cell,
                nx: 0,
                ny: 0,
                bits: Vec::new(),
            };
            return Self {
                cov,
                dilate,
                seen: Vec::new(),
            };
        };
        let d = dilate as f32;
        let (nx, ny, origin) = loop {
            let origin = [lo[0] - d * cell, lo[1] - d * cell];
            let nx = ((hi[0] - origin[0]) / cell).floor() as u64 + 1 + dilate as u64;
            let ny = ((hi[1] - origin[1]) / cell).floor() as u64 + 1 + dilate as u64;
            if nx * ny <= MAX_CELLS {
                break (nx as usize, ny as usize, origin);
            }
            cell *= 2.0;
        };
        let words = (nx * ny).div_ceil(64);
        Self {
            cov: Coverage {
                origin,
                cell,
                inv: 1.0 / cell,
                nx,
                ny,
                bits: vec![0u64; words],
            },
            dilate,
            seen: vec![0u64; words],
        }
    }

    /// Marks the cells of the finite points of `points` as observed (on grids of up to
    /// `MAX_PAR_WORDS` words, per chunk of points in parallel, then merged).
    pub fn mark(&mut self, points: &[[f32; 3]]) {
        let cov = &self.cov;
        let words = cov.bits.len();
        if words == 0 {
            return;
        }
        let mark = |mut seen: Vec<u64>, chunk: &[[f32; 3]]| {
            for p in chunk.iter().filter(|p| finite(p)) {
                if let Some(i) = cov.index(p[0], p[1]) {
                    seen[i / 64] |= 1 << (i % 64);
                }
            }
            seen
        };
        if words <= MAX_PAR_WORDS {
            let part = points
                .par_chunks(CHUNK)
                .fold(|| vec![0u64; words], mark)
                .reduce(
                    || vec![0u64; words],
                    |mut a, b| {
                        for (a, b) in a.iter_mut().zip(b) {
                            *a |= b;
                        }
                        a
                    },
                );
            for (a, b) in self.seen.iter_mut().zip(part) {
                *a |= b;
            }
        } else {
            let seen = std::mem::take(&mut self.seen);
            self.seen = mark(seen, points);
        }
    }

    /// The coverage: every observed cell dilated, then, when `sensors` is given as (positions,
    /// range), only the cells whose centre lies within `range` (x, y) of a position.
    pub fn finish(self, sensors: Option<(&[[f32; 3]], f32)>) -> Coverage {
        let CoverageBuilder {
            mut cov,
            dilate,
            seen,
        } = self;
        let (nx, ny) = (cov.nx, cov.ny);
        // Dilate: mark the (2d+1)^2 neighbourhood of every observed cell.
        let r = dilate as isize;
        for (w, word) in seen.iter().enumerate() {
            let mut m = *word;
            while m != 0 {
                let b = m.trailing_zeros() as usize;
                m &= m - 1;
                let i = w * 64 + b;
                let (cx, cy) = ((i % nx) as isize, (i / nx) as isize);
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (x, y) = (cx + dx, cy + dy);
                        if x >= 0 && y >= 0 && (x as usize) < nx && (y as usize) < ny {
                            let j = y as usize * nx + x as usize;
                            cov.bits[j / 64] |= 1 << (j % 64);
                        }
                    }
                }
            }
        }
        if let Some((pos, range)) = sensors {
            cov.restrict_to_range(pos, range);
        }
        cov
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observed_cells_and_dilation() {
        let pts = [[0.5f32, 0.5, 0.0], [10.5, 0.5, 3.0]];
        let c = Coverage::from_points(&pts, 1.0, 1, None);
        assert!(c.covers([0.2, 0.9, 100.0]));
        assert!(c.covers([1.7, 1.7, 0.0])); // dilated neighbour
        assert!(!c.covers([2.5, 0.5, 0.0]));
        assert!(!c.covers([5.5, 0.5, 0.0]));
        assert!(c.covers([9.6, -0.4, 0.0]));
        assert!(!c.covers([f32::NAN, 0.0, 0.0]));
        assert!(!c.covers([-5.0, 0.0, 0.0]));
        assert_eq!(c.covered_cells(), 18);
        let c0 = Coverage::from_points(&pts, 1.0, 0, None);
        assert_eq!(c0.covered_cells(), 2);
        assert!(!Coverage::from_points(&[], 1.0, 1, None).covers([0.0; 3]));
    }

    #[test]
    fn sensor_range_limits_coverage() {
        let pts: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 + 0.5, 0.5, 0.0]).collect();
        let c = Coverage::from_points(&pts, 1.0, 0, Some((&[[10.0, 0.0, 1.5]], 20.0)));
        assert!(c.covers([25.0, 0.5, 0.0]));
        assert!(!c.covers([40.5, 0.5, 0.0]));
    }
}
