//! Accumulating a session map in bounded memory, in spatial order.
//!
//! Points arrive scan by scan in the local frame. They are binned into square tiles of
//! [`TILE_M`]; when more than `budget` points are buffered, every tile's buffer is appended to a
//! spill file of its own. At the end the tiles are visited in Morton order, each is loaded whole
//! (spill plus buffer), optionally voxel-downsampled, sorted in Morton order of small cells, and
//! handed out in chunks. Peak memory is the budget plus the largest tile, whatever the size of
//! the recording.

use std::collections::HashMap;
use std::fs::OpenOptions;
use std::hash::BuildHasherDefault;
use std::io::Write;
use std::path::{Path, PathBuf};

use lts_core::SessionMap;
use lts_core::spatial::{floor, morton2};
use lts_core::voxel::{KeyHasher, VoxelAccumulator, VoxelGrid, VoxelRounding};
use rayon::prelude::*;

/// Side of a spill tile, metres.
pub const TILE_M: f64 = 16.0;
/// Side of the cells whose Morton order sorts points inside a tile, metres.
pub const CELL_M: f64 = 0.25;
/// Points handed out per chunk (one Parquet file each).
pub const CHUNK_POINTS: usize = 1 << 18;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Rec {
    xyz: [f32; 3],
    intensity: f32,
    scan: u32,
}

const REC_BYTES: usize = 20;

impl Rec {
    fn to_bytes(self) -> [u8; REC_BYTES] {
        let mut b = [0u8; REC_BYTES];
        b[0..4].copy_from_slice(&self.xyz[0].to_le_bytes());
        b[4..8].copy_from_slice(&self.xyz[1].to_le_bytes());
        b[8..12].copy_from_slice(&self.xyz[2].to_le_bytes());
        b[12..16].copy_from_slice(&self.intensity.to_le_bytes());
        b[16..20].copy_from_slice(&self.scan.to_le_bytes());
        b
    }

    fn from_bytes(b: &[u8]) -> Self {
        let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        Rec {
            xyz: [f(0), f(4), f(8)],
            intensity: f(12),
            scan: u32::from_le_bytes([b[16], b[17], b[18], b[19]]),
        }
    }
}

/// Spatial accumulator with spill files (see the module docs).
pub struct Binner {
    /// The voxel filter's grid (voxel indices `floor(x / edge)`), if any.
    voxel: Option<VoxelGrid>,
    budget: usize,
    buffered: usize,
    /// Each tile's buffered records, in the pieces they were grouped in (in arrival order): a
    /// scan's pieces are kept as they are, not copied onto the tile's earlier ones.
    tiles: TileMap<Vec<Vec<Rec>>>,
    spilled: TileMap<PathBuf>,
    spill_dir: PathBuf,
    has_intensity: Option<bool>,
    /// Points added.
    pub added: u64,
    /// Bytes written to spill files.
    pub spilled_bytes: u64,
}

/// A map keyed by [`tile_key`], hashed with the voxel grids' multiply-mix hasher (SipHash was a
/// tenth of the reading).
type TileMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;

/// A tile's indices packed in one key (x in the high half).
fn tile_key(t: (i32, i32)) -> u64 {
    (u64::from(t.0 as u32) << 32) | u64::from(t.1 as u32)
}

/// The tile indices of a [`tile_key`].
fn tile_of_key(k: u64) -> (i32, i32) {
    ((k >> 32) as u32 as i32, k as u32 as i32)
}

fn tile_of(x: f64, y: f64) -> (i32, i32) {
    let c = |v: f64| floor(v / TILE_M).clamp(i32::MIN as f64, i32::MAX as f64) as i32;
    (c(x), c(y))
}

/// The tile a point belongs to: with voxels, that of its voxel's centre, so that a voxel never
/// straddles two tiles.
fn tile_for(voxel: Option<VoxelGrid>, p: [f32; 3]) -> (i32, i32) {
    match voxel {
        Some(g) => tile_of(g.centre(p[0]), g.centre(p[1])),
        None => tile_of(p[0] as f64, p[1] as f64),
    }
}

/// A scan's points grouped by tile ([`Binner::group`]), waiting for [`Binner::add_groups`].
pub struct TileGroups {
    /// Per part of the scan, in order: each tile's records in arrival order.
    parts: Vec<Vec<(u64, Vec<Rec>)>>,
    points: usize,
    with_intensity: bool,
}

/// Points of a scan grouped by parts in parallel ([`Binner::group`]).
const GROUP_PART: usize = 16 * 1024;

/// The points `xyz` of scan `scan` (its `base`-th point on) as records grouped by tile: one list per
/// tile, in the order of each tile's first point, each in arrival order.
fn group_by_tile(
    voxel: Option<VoxelGrid>,
    scan: u32,
    xyz: &[[f32; 3]],
    base: usize,
    intensity: Option<&[f32]>,
) -> Vec<(u64, Vec<Rec>)> {
    let mut groups: Vec<(u64, Vec<Rec>)> = Vec::new();
    let mut index: TileMap<usize> = TileMap::default();
    let mut last = usize::MAX;
    for (k, p) in xyz.iter().enumerate() {
        let key = tile_key(tile_for(voxel, *p));
        // A scan's points come in runs within one tile: one lookup a run.
        if groups.get(last).is_none_or(|g| g.0 != key) {
            last = *index.entry(key).or_insert_with(|| {
                groups.push((key, Vec::new()));
                groups.len() - 1
            });
        }
        groups[last].1.push(Rec {
            xyz: *p,
            intensity: intensity
                .and_then(|i| i.get(base + k).copied())
                .unwrap_or(0.0),
            scan,
        });
    }
    groups
}

impl Binner {
    /// A binner spilling into `spill_dir` once more than `budget` points are buffered.
    pub fn new(spill_dir: &Path, budget: usize, voxel_m: Option<f64>) -> Self {
        Self {
            voxel: voxel_m.map(|v| VoxelGrid::new(v, VoxelRounding::Divided)),
            budget: budget.max(1),
            buffered: 0,
            tiles: TileMap::default(),
            spilled: TileMap::default(),
            spill_dir: spill_dir.to_path_buf(),
            has_intensity: None,
            added: 0,
            spilled_bytes: 0,
        }
    }

    /// Adds the points of one scan (local frame): [`Binner::group`], then
    /// [`Binner::add_groups`].
    pub fn add_scan(
        &mut self,
        scan: u32,
        xyz: &[[f32; 3]],
        intensity: Option<&[f32]>,
    ) -> std::io::Result<()> {
        let groups = self.group(scan, xyz, intensity);
        self.add_groups(groups)
    }

    /// The points of scan `scan` (local frame) grouped by tile, in parts, in parallel, for
    /// [`Binner::add_groups`]. It only reads the binner, so several scans can be grouped at
    /// once.
    pub fn group(&self, scan: u32, xyz: &[[f32; 3]], intensity: Option<&[f32]>) -> TileGroups {
        let voxel = self.voxel;
        let parts: Vec<Vec<(u64, Vec<Rec>)>> = xyz
            .par_chunks(GROUP_PART)
            .enumerate()
            .map(|(k, part)| group_by_tile(voxel, scan, part, k * GROUP_PART, intensity))
            .collect();
        TileGroups {
            parts,
            points: xyz.len(),
            with_intensity: intensity.is_some(),
        }
    }

    /// Appends a scan's groups ([`Binner::group`]) to their tiles, part by part: each tile gets
    /// its points in arrival order, as adding them one at a time gives. Scans must come in the
    /// order they are numbered.
    pub fn add_groups(&mut self, groups: TileGroups) -> std::io::Result<()> {
        let with_i = groups.with_intensity;
        self.has_intensity = Some(self.has_intensity.unwrap_or(with_i) && with_i);
        for (key, recs) in groups.parts.into_iter().flatten() {
            self.tiles.entry(key).or_default().push(recs);
        }
        self.buffered += groups.points;
        self.added += groups.points as u64;
        if self.buffered > self.budget {
            self.spill()?;
        }
        Ok(())
    }

    /// Appends every tile's buffer to its spill file, tiles in key order. The records become
    /// bytes in parallel, a few tiles at a time (so that the bytes waiting to be written stay
    /// a small part of the buffers).
    fn spill(&mut self) -> std::io::Result<()> {
        let mut keys: Vec<_> = self.tiles.keys().copied().collect();
        keys.sort_unstable();
        let at_once = 2 * rayon::current_num_threads().max(1);
        for batch in keys.chunks(at_once) {
            let pieces: Vec<(u64, Vec<Vec<Rec>>)> = batch
                .iter()
                .filter_map(|&key| Some((key, self.tiles.remove(&key)?)))
                .collect();
            let bytes: Vec<(u64, Vec<u8>)> = pieces
                .into_par_iter()
                .map(|(key, pieces)| {
                    let n: usize = pieces.iter().map(Vec::len).sum();
                    let mut bytes = Vec::with_capacity(n * REC_BYTES);
                    for r in pieces.iter().flatten() {
                        bytes.extend_from_slice(&r.to_bytes());
                    }
                    (key, bytes)
                })
                .collect();
            for (key, bytes) in bytes {
                let path = self.spilled.entry(key).or_insert_with(|| {
                    let (x, y) = tile_of_key(key);
                    self.spill_dir.join(format!("tile_{x}_{y}.bin"))
                });
                OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&*path)?
                    .write_all(&bytes)?;
                self.spilled_bytes += bytes.len() as u64;
            }
        }
        self.buffered = 0;
        Ok(())
    }

    /// Whether every scan had intensity.
    pub fn has_intensity(&self) -> bool {
        self.has_intensity.unwrap_or(false)
    }

    /// Visits the tiles in Morton order and hands out sorted chunks of about [`CHUNK_POINTS`].
    pub fn drain<E>(mut self, mut emit: impl FnMut(SessionMap) -> Result<(), E>) -> Result<u64, E>
    where
        E: From<std::io::Error>,
    {
        let mut keys: Vec<(i32, i32)> = self
            .tiles
            .keys()
            .chain(self.spilled.keys())
            .map(|k| tile_of_key(*k))
            .collect();
        keys.sort_unstable();
        keys.dedup();
        let bias = |v: i32| (v as i64 - i32::MIN as i64) as u32;
        keys.sort_by_key(|k| morton2(bias(k.0), bias(k.1)));
        let with_i = self.has_intensity();
        let empty_chunk = || SessionMap {
            xyz: Vec::with_capacity(CHUNK_POINTS),
            scan: Vec::with_capacity(CHUNK_POINTS),
            intensity: with_i.then(|| Vec::with_capacity(CHUNK_POINTS)),
        };
        let mut chunk = empty_chunk();
        let mut total = 0u64;
        for key in keys {
            let mut recs = match self.spilled.get(&tile_key(key)) {
                Some(p) => read_spill(p)?,
                None => Vec::new(),
            };
            if let Some(pieces) = self.tiles.remove(&tile_key(key)) {
                recs.reserve(pieces.iter().map(Vec::len).sum());
                for piece in pieces {
                    recs.extend_from_slice(&piece);
                }
            }
            if let Some(g) = self.voxel {
                recs = voxelize(recs, g);
            }
            sort_tile(&mut recs, key);
            for r in recs {
                chunk.xyz.push(r.xyz);
                chunk.scan.push(r.scan);
                if let Some(i) = chunk.intensity.as_mut() {
                    i.push(r.intensity);
                }
            }
            if chunk.len() >= CHUNK_POINTS {
                total += chunk.len() as u64;
                emit(std::mem::replace(&mut chunk, empty_chunk()))?;
            }
        }
        if !chunk.is_empty() {
            total += chunk.len() as u64;
            emit(chunk)?;
        }
        Ok(total)
    }
}

fn read_spill(path: &Path) -> std::io::Result<Vec<Rec>> {
    let bytes = std::fs::read(path)?;
    Ok(bytes.chunks_exact(REC_BYTES).map(Rec::from_bytes).collect())
}

/// One point per occupied voxel: the centroid, the mean intensity, the first scan; voxels in the
/// order of their first point.
fn voxelize(recs: Vec<Rec>, grid: VoxelGrid) -> Vec<Rec> {
    let mut cells = VoxelAccumulator::with_capacity(grid, 0);
    // Per voxel, beside the coordinates: the sum of the intensities and the smallest scan.
    let mut extra: Vec<(f64, u32)> = Vec::new();
    for r in &recs {
        let cell = cells.add(r.xyz);
        if cell == extra.len() {
            extra.push((0.0, r.scan));
        }
        let (i, scan) = &mut extra[cell];
        *i += r.intensity as f64;
        *scan = (*scan).min(r.scan);
    }
    cells
        .into_cells()
        .iter()
        .zip(extra)
        .map(|(c, (i, scan))| Rec {
            xyz: c.centroid(),
            intensity: (i / f64::from(c.count)) as f32,
            scan,
        })
        .collect()
}

/// Sorts a tile's points in Morton order of [`CELL_M`] cells; ties keep arrival order (a stable
/// sort). A tile has [`TILE_M`] / [`CELL_M`] cells a side, so the codes are few (4096), and a
/// counting sort puts each point in place in two passes.
fn sort_tile(recs: &mut Vec<Rec>, key: (i32, i32)) {
    const CELLS: u32 = (TILE_M / CELL_M) as u32;
    const CODES: usize = (CELLS * CELLS) as usize;
    let (x0, y0) = (key.0 as f64 * TILE_M, key.1 as f64 * TILE_M);
    let cell =
        |v: f32, o: f64| (floor((v as f64 - o) / CELL_M) as i64).clamp(0, CELLS as i64 - 1) as u32;
    let codes: Vec<u16> = recs
        .iter()
        .map(|r| morton2(cell(r.xyz[0], x0), cell(r.xyz[1], y0)) as u16)
        .collect();
    // Where each code's points begin, then the next free place of each code.
    let mut next = vec![0usize; CODES + 1];
    for &c in &codes {
        next[c as usize + 1] += 1;
    }
    for i in 1..=CODES {
        next[i] += next[i - 1];
    }
    let Some(&first) = recs.first() else {
        return;
    };
    let mut sorted = vec![first; recs.len()];
    for (r, &c) in recs.iter().zip(&codes) {
        sorted[next[c as usize]] = *r;
        next[c as usize] += 1;
    }
    *recs = sorted;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tile_sorts_as_a_stable_sort_by_morton_code() {
        // Points on a coarse lattice, so that many share a cell: ties must keep arrival order.
        let key = (3, -2);
        let (x0, y0) = (key.0 as f64 * TILE_M, key.1 as f64 * TILE_M);
        let mut recs: Vec<Rec> = (0..5000u32)
            .map(|i| Rec {
                xyz: [
                    (x0 + ((i * 7919) % 97) as f64 * TILE_M / 97.0) as f32,
                    (y0 + ((i * 104_729) % 89) as f64 * TILE_M / 89.0) as f32,
                    i as f32,
                ],
                intensity: 0.0,
                scan: i,
            })
            .collect();
        let cells = (TILE_M / CELL_M) as i64;
        let cell =
            |v: f32, o: f64| (((v as f64 - o) / CELL_M).floor() as i64).clamp(0, cells - 1) as u32;
        let mut want = recs.clone();
        want.sort_by_key(|r| morton2(cell(r.xyz[0], x0), cell(r.xyz[1], y0)));
        sort_tile(&mut recs, key);
        assert_eq!(recs, want);
    }

    fn collect(b: Binner) -> SessionMap {
        let mut all = SessionMap::default();
        b.drain::<std::io::Error>(|c| {
            all.extend(&c);
            Ok(())
        })
        .unwrap();
        all
    }

    fn pseudo_points(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f64 / (1u64 << 31) as f64) as f32
        };
        (0..n)
            .map(|_| [next() * 200.0 - 100.0, next() * 150.0 - 20.0, next() * 10.0])
            .collect()
    }

    #[test]
    fn spilling_does_not_change_the_result() {
        let dir = tempfile::tempdir().unwrap();
        let pts = pseudo_points(20_000, 7);
        let run = |budget: usize, sub: &str| {
            let d = dir.path().join(sub);
            std::fs::create_dir_all(&d).unwrap();
            let mut b = Binner::new(&d, budget, None);
            for (s, chunk) in pts.chunks(1000).enumerate() {
                let i: Vec<f32> = chunk.iter().map(|p| p[2]).collect();
                b.add_scan(s as u32, chunk, Some(&i)).unwrap();
            }
            let spilled = b.spilled_bytes;
            (collect(b), spilled)
        };
        let (a, sa) = run(1 << 30, "a");
        let (b, sb) = run(1500, "b");
        assert_eq!(sa, 0);
        assert!(sb > 0);
        assert_eq!(a, b);
        assert_eq!(a.len(), pts.len());
        // Same multiset of points as the input.
        let key = |p: &[f32; 3]| (p[0].to_bits(), p[1].to_bits(), p[2].to_bits());
        let mut x: Vec<_> = a.xyz.iter().map(key).collect();
        let mut y: Vec<_> = pts.iter().map(key).collect();
        x.sort_unstable();
        y.sort_unstable();
        assert_eq!(x, y);
    }

    #[test]
    fn a_scan_grouped_in_parallel_parts_is_binned_as_point_by_point() {
        // Points jumping between tiles, over several parts of a scan: each tile must get its
        // points in arrival order, as adding them one at a time gives.
        let dir = tempfile::tempdir().unwrap();
        let pts = pseudo_points(3 * GROUP_PART + 123, 5);
        let intensity: Vec<f32> = (0..pts.len()).map(|i| i as f32).collect();
        for voxel in [None, Some(0.5)] {
            let mut whole = Binner::new(dir.path(), 1 << 30, voxel);
            whole.add_scan(4, &pts, Some(&intensity)).unwrap();
            let mut one_by_one = Binner::new(dir.path(), 1 << 30, voxel);
            for (p, i) in pts.iter().zip(&intensity) {
                one_by_one
                    .add_scan(4, std::slice::from_ref(p), Some(std::slice::from_ref(i)))
                    .unwrap();
            }
            assert_eq!(collect(whole), collect(one_by_one));
        }
    }

    #[test]
    fn voxels_average_their_points() {
        let dir = tempfile::tempdir().unwrap();
        let mut b = Binner::new(dir.path(), 100, Some(1.0));
        let pts = [[0.1, 0.1, 0.1], [0.3, 0.5, 0.9], [5.5, 5.5, 5.5]];
        b.add_scan(3, &pts, Some(&[1.0, 3.0, 7.0])).unwrap();
        b.add_scan(1, &[[0.2, 0.3, 0.2]], Some(&[2.0])).unwrap();
        let m = collect(b);
        assert_eq!(m.len(), 2);
        let k = m.xyz.iter().position(|p| p[0] < 1.0).unwrap();
        assert!((m.xyz[k][0] - 0.2).abs() < 1e-6);
        assert!((m.xyz[k][1] - 0.3).abs() < 1e-6);
        assert!((m.xyz[k][2] - 0.4).abs() < 1e-6);
        assert_eq!(m.scan[k], 1);
        assert!((m.intensity.as_ref().unwrap()[k] - 2.0).abs() < 1e-6);
    }

    #[test]
    fn output_is_spatially_ordered_by_tiles() {
        let dir = tempfile::tempdir().unwrap();
        let mut b = Binner::new(dir.path(), 1 << 20, None);
        let pts = pseudo_points(5000, 3);
        b.add_scan(0, &pts, None).unwrap();
        let m = collect(b);
        assert!(m.intensity.is_none());
        // Tiles appear as contiguous runs.
        let tiles: Vec<_> = m
            .xyz
            .iter()
            .map(|p| tile_of(p[0] as f64, p[1] as f64))
            .collect();
        let mut seen = std::collections::HashSet::new();
        let mut prev = None;
        for t in tiles {
            if prev != Some(t) {
                assert!(seen.insert(t), "tile {t:?} appears twice");
                prev = Some(t);
            }
        }
    }
}
