//! Voxel grids: the cell of a point, and centroids of the points of each occupied cell.
//!
//! Two roundings exist and give different cells for some coordinates on a cell boundary
//! (`x * (1 / edge)` and `x / edge` can differ in the last bit), so each caller names the one
//! its output was built with: [`VoxelRounding`].

use std::collections::HashMap;

/// How a coordinate becomes a voxel index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VoxelRounding {
    /// `floor(x * (1 / edge))`, the reciprocal computed once (preparation's downsampling).
    TimesReciprocal,
    /// `floor(x / edge)` (ingest's voxel filter).
    Divided,
}

/// A grid of cubic voxels of one edge, with its origin at zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    edge: f64,
    inv: f64,
    rounding: VoxelRounding,
}

impl VoxelGrid {
    /// A grid of voxels of edge `edge_m` metres, rounding as `rounding` says.
    pub fn new(edge_m: f64, rounding: VoxelRounding) -> Self {
        Self {
            edge: edge_m,
            inv: 1.0 / edge_m,
            rounding,
        }
    }

    /// The voxel edge, metres.
    pub fn edge(&self) -> f64 {
        self.edge
    }

    /// The voxel index of a coordinate, as a float (`floor` of the scaled coordinate).
    #[inline]
    pub fn floor(&self, c: f32) -> f64 {
        match self.rounding {
            VoxelRounding::TimesReciprocal => crate::spatial::floor(f64::from(c) * self.inv),
            VoxelRounding::Divided => crate::spatial::floor(f64::from(c) / self.edge),
        }
    }

    /// The centre of the voxel holding a coordinate, along that axis.
    #[inline]
    pub fn centre(&self, c: f32) -> f64 {
        (self.floor(c) + 0.5) * self.edge
    }

    /// The voxel of a point (indices saturate at the range of i64; NaN gives 0).
    #[inline]
    pub fn key(&self, p: [f32; 3]) -> [i64; 3] {
        p.map(|c| self.floor(c) as i64)
    }
}

/// One occupied voxel: its key, the sum of its points (f64, in arrival order), their count,
/// and the index of its first point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelCell {
    /// The voxel ([`VoxelGrid::key`]).
    pub key: [i64; 3],
    /// The sum of the points' coordinates.
    pub sum: [f64; 3],
    /// How many points fell in the voxel.
    pub count: u32,
    /// The arrival index of the voxel's first point.
    pub first: usize,
}

impl VoxelCell {
    /// The centroid of the voxel's points (`sum / count`, per axis, rounded to f32).
    #[inline]
    pub fn centroid(&self) -> [f32; 3] {
        let n = f64::from(self.count);
        self.sum.map(|s| (s / n) as f32)
    }
}

/// A multiply-mix hasher for voxel keys (and cell indices packed into a `u64`): the standard
/// library's SipHash, built to resist chosen keys, made the hash the largest cost of
/// downsampling millions of points, and a voxel key is no one's choice. The cells and their
/// order do not depend on it.
#[derive(Debug, Clone, Copy, Default)]
pub struct KeyHasher(u64);

impl KeyHasher {
    #[inline]
    fn mix(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(23) ^ v).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

impl std::hash::Hasher for KeyHasher {
    #[inline]
    fn finish(&self) -> u64 {
        // Every bit of the state reaches the bucket index (low bits) and the control byte
        // (high bits).
        crate::rng::mix64(self.0)
    }

    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            let mut b = [0u8; 8];
            b.copy_from_slice(c);
            self.mix(u64::from_le_bytes(b));
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            let mut b = [0u8; 8];
            b[..rest.len()].copy_from_slice(rest);
            self.mix(u64::from_le_bytes(b));
        }
    }

    #[inline]
    fn write_u64(&mut self, v: u64) {
        self.mix(v);
    }

    #[inline]
    fn write_usize(&mut self, v: usize) {
        self.mix(v as u64);
    }
}

/// A hash map keyed by voxel, hashed with [`KeyHasher`].
pub type VoxelMap<V> = HashMap<[i64; 3], V, std::hash::BuildHasherDefault<KeyHasher>>;

/// Groups points by voxel; cells are numbered in order of first arrival.
#[derive(Debug, Clone)]
pub struct VoxelAccumulator {
    grid: VoxelGrid,
    slots: VoxelMap<usize>,
    cells: Vec<VoxelCell>,
    added: usize,
}

impl VoxelAccumulator {
    /// An empty accumulator on `grid`, with room for `cells` voxels.
    pub fn with_capacity(grid: VoxelGrid, cells: usize) -> Self {
        Self {
            grid,
            slots: VoxelMap::with_capacity_and_hasher(cells, Default::default()),
            cells: Vec::with_capacity(cells),
            added: 0,
        }
    }

    /// Adds a point; returns the number of its cell (0 for the first cell to appear, and so on).
    #[inline]
    pub fn add(&mut self, p: [f32; 3]) -> usize {
        let key = self.grid.key(p);
        let next = self.cells.len();
        let slot = *self.slots.entry(key).or_insert(next);
        if slot == next {
            self.cells.push(VoxelCell {
                key,
                sum: [0.0; 3],
                count: 0,
                first: self.added,
            });
        }
        let cell = &mut self.cells[slot];
        for (s, c) in cell.sum.iter_mut().zip(p) {
            *s += f64::from(c);
        }
        cell.count += 1;
        self.added += 1;
        slot
    }

    /// The occupied cells, in order of first arrival.
    pub fn into_cells(self) -> Vec<VoxelCell> {
        self.cells
    }
}

/// One point per occupied voxel (the centroid of its points), in the lexicographic order of the
/// voxel keys (deterministic, spatially coherent).
pub fn downsample_sorted(points: &[[f32; 3]], grid: VoxelGrid) -> Vec<[f32; 3]> {
    let mut acc = VoxelAccumulator::with_capacity(grid, points.len() / 4);
    for p in points {
        acc.add(*p);
    }
    let mut cells = acc.into_cells();
    cells.sort_unstable_by_key(|c| c.key);
    cells.iter().map(VoxelCell::centroid).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_roundings_differ_on_some_boundaries() {
        // 1.75 / 0.07 is just below 25, 1.75 * (1 / 0.07) just above.
        let d = VoxelGrid::new(0.07, VoxelRounding::Divided);
        let m = VoxelGrid::new(0.07, VoxelRounding::TimesReciprocal);
        assert_eq!(d.key([1.75, 3.5, 0.0]), [24, 49, 0]);
        assert_eq!(m.key([1.75, 3.5, 0.0]), [25, 50, 0]);
        let d = VoxelGrid::new(0.1, VoxelRounding::Divided);
        assert_eq!(d.key([-0.05, 0.0, 0.15]), [-1, 0, 1]);
        assert_eq!(d.centre(0.15), 1.5 * 0.1);
        assert_eq!(d.key([f32::NAN; 3]), [0; 3]);
    }

    #[test]
    fn downsampling_equals_an_ordered_map_s_sums_in_arrival_order() {
        let mut rng = crate::rng::SplitMix64::new(5);
        let points: Vec<[f32; 3]> = (0..20_000)
            .map(|_| {
                [
                    rng.range(-5.0, 5.0) as f32,
                    rng.range(-5.0, 5.0) as f32,
                    rng.range(0.0, 2.0) as f32,
                ]
            })
            .collect();
        let grid = VoxelGrid::new(0.5, VoxelRounding::TimesReciprocal);
        let mut reference: std::collections::BTreeMap<[i64; 3], ([f64; 3], u32)> =
            Default::default();
        for p in &points {
            let e = reference.entry(grid.key(*p)).or_default();
            for (s, c) in e.0.iter_mut().zip(p) {
                *s += f64::from(*c);
            }
            e.1 += 1;
        }
        let want: Vec<[f32; 3]> = reference
            .values()
            .map(|(s, n)| s.map(|v| (v / f64::from(*n)) as f32))
            .collect();
        assert_eq!(downsample_sorted(&points, grid), want);
    }

    #[test]
    fn cells_keep_first_arrival_order_and_average() {
        let g = VoxelGrid::new(1.0, VoxelRounding::Divided);
        let mut acc = VoxelAccumulator::with_capacity(g, 4);
        assert_eq!(acc.add([5.5, 0.5, 0.5]), 0);
        assert_eq!(acc.add([0.25, 0.5, 0.5]), 1);
        assert_eq!(acc.add([5.25, 0.5, 0.5]), 0);
        assert_eq!(acc.add([0.75, 0.5, 0.5]), 1);
        let cells = acc.into_cells();
        assert_eq!(cells.len(), 2);
        assert_eq!(
            (cells[0].key, cells[0].count, cells[0].first),
            ([5, 0, 0], 2, 0)
        );
        assert_eq!(
            (cells[1].key, cells[1].count, cells[1].first),
            ([0, 0, 0], 2, 1)
        );
        assert_eq!(cells[0].centroid(), [5.375, 0.5, 0.5]);
        assert_eq!(cells[1].centroid(), [0.5, 0.5, 0.5]);
    }

    #[test]
    fn downsample_sorts_by_key() {
        let g = VoxelGrid::new(1.0, VoxelRounding::TimesReciprocal);
        let pts = [
            [5.5, 0.0, 0.0],
            [-0.5, 0.0, 0.0],
            [0.5, 0.0, 0.0],
            [0.25, 0.0, 0.0],
        ];
        assert_eq!(
            downsample_sorted(&pts, g),
            vec![[-0.5, 0.0, 0.0], [0.375, 0.0, 0.0], [5.5, 0.0, 0.0]]
        );
    }
}
