//! Submaps: a map cut into squares with overlap, the points of each sampled to a fixed count,
//! turned into network inputs (xyz relative to the submap's centre and ground, normals),
//! augmented for training, and assembled into planned batches.

use rayon::prelude::*;

use crate::config::{ModelConfig, SubmapConfig};
use crate::geometry::BatchPlan;
use crate::network::INPUT_CHANNELS;
use crate::params::Rng;

/// One map the network reads: the scored (off-ground, non-outlier) points with their normals,
/// the ground points (for the height above ground), and, for training, the labels.
#[derive(Debug, Clone, Default)]
pub struct MapInput {
    /// A name for messages (site/session or a file).
    pub name: String,
    /// Points to score, metres in any frame with z up.
    pub xyz: Vec<[f32; 3]>,
    /// Unit normals of those points.
    pub normal: Vec<[f32; 3]>,
    /// Ground points of the same map (may be decimated).
    pub ground: Vec<[f32; 3]>,
    /// Stability labels of the points, when known.
    pub target: Option<Vec<f32>>,
}

/// One square of a map and the indices of the map's points inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct Tile {
    /// Centre of the square, x and y.
    pub centre: [f32; 2],
    /// Ground height under the square (median of its ground points).
    pub ground_z: f32,
    /// Indices of the map's points inside the square.
    pub members: Vec<u32>,
}

fn median(v: &mut [f32]) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, f32::total_cmp);
    Some(v[mid])
}

/// Cuts `map` into squares of `cfg.size_m` with `cfg.overlap`, on a grid anchored at multiples
/// of the stride (so the tiles of different sessions of a site line up). Every point lies in at
/// least one tile; empty tiles are dropped.
pub fn tiles(map: &MapInput, cfg: &SubmapConfig) -> Vec<Tile> {
    if map.xyz.is_empty() {
        return Vec::new();
    }
    let size = cfg.size_m;
    let stride = size * (1.0 - cfg.overlap);
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in &map.xyz {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    // Tile i covers [x0 + i*stride, x0 + i*stride + size).
    let x0 = [
        (lo[0] / stride).floor() * stride - (size - stride),
        (lo[1] / stride).floor() * stride - (size - stride),
    ];
    let count = |a: usize| (((hi[a] - x0[a]) / stride).floor() as usize) + 1;
    let (nx, ny) = (count(0), count(1));
    let range = |v: f32, a: usize, n: usize| -> (usize, usize) {
        let rel = v - x0[a];
        let last = ((rel / stride).floor() as i64).clamp(0, n as i64 - 1);
        let first = (((rel - size) / stride).floor() as i64 + 1).clamp(0, n as i64 - 1);
        (first as usize, last as usize)
    };
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
    for (i, p) in map.xyz.iter().enumerate() {
        let (ax, bx) = range(p[0], 0, nx);
        let (ay, by) = range(p[1], 1, ny);
        for ix in ax..=bx {
            for iy in ay..=by {
                members[iy * nx + ix].push(i as u32);
            }
        }
    }
    let mut ground: Vec<Vec<f32>> = vec![Vec::new(); nx * ny];
    for g in &map.ground {
        let (ax, bx) = range(g[0], 0, nx);
        let (ay, by) = range(g[1], 1, ny);
        for ix in ax..=bx {
            for iy in ay..=by {
                ground[iy * nx + ix].push(g[2]);
            }
        }
    }
    let mut out = Vec::new();
    for iy in 0..ny {
        for ix in 0..nx {
            let k = iy * nx + ix;
            if members[k].is_empty() {
                continue;
            }
            let ground_z = median(&mut ground[k]).unwrap_or_else(|| {
                // No ground seen here: the lowest of the tile's points stands in for it.
                let mut z: Vec<f32> = members[k].iter().map(|&i| map.xyz[i as usize][2]).collect();
                z.sort_by(f32::total_cmp);
                z[z.len() / 50]
            });
            out.push(Tile {
                centre: [
                    x0[0] + ix as f32 * stride + size / 2.0,
                    x0[1] + iy as f32 * stride + size / 2.0,
                ],
                ground_z,
                members: std::mem::take(&mut members[k]),
            });
        }
    }
    out
}

/// A submap ready for the network: which map points it holds (repeats allowed) and its inputs.
#[derive(Debug, Clone)]
pub struct Submap {
    /// Map point of each slot.
    pub points: Vec<u32>,
    /// Coordinates the sampling and grouping see (relative, augmented).
    pub xyz: Vec<[f32; 3]>,
    /// Network input per slot.
    pub features: Vec<[f32; INPUT_CHANNELS]>,
}

/// How a submap's inputs are perturbed.
#[derive(Debug, Clone, Copy)]
pub struct Augment {
    /// Rotation about z, radians.
    pub yaw: f32,
    /// Jitter standard deviation and clip, metres (0 for none).
    pub jitter: (f32, f32),
    /// Scale of the coordinates about the submap's centre and ground (1 for none).
    pub scale: f32,
    /// Tilt: rotations about x and then y, radians, applied after the yaw (0 for none): a
    /// sensor mounted a little askew, or a map whose up is not quite z.
    pub tilt: [f32; 2],
}

impl Augment {
    /// No augmentation (inference).
    pub const NONE: Augment = Augment {
        yaw: 0.0,
        jitter: (0.0, 0.0),
        scale: 1.0,
        tilt: [0.0, 0.0],
    };

    /// The rotation of this augmentation (tilt after yaw), row-major.
    fn rotation(&self) -> [[f32; 3]; 3] {
        let (sz, cz) = self.yaw.sin_cos();
        let (sx, cx) = self.tilt[0].sin_cos();
        let (sy, cy) = self.tilt[1].sin_cos();
        let rz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
        let rx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
        let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
        mat_mul(&ry, &mat_mul(&rx, &rz))
    }
}

fn mat_mul(a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

fn apply(m: &[[f32; 3]; 3], v: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

/// A random subset of `members` keeping each with probability `keep` (at least one): a
/// sparser sensor or a coarser voxel grid, for training.
pub fn thin_members(members: &[u32], keep: f32, rng: &mut Rng) -> Vec<u32> {
    if keep >= 1.0 {
        return members.to_vec();
    }
    let mut out: Vec<u32> = members
        .iter()
        .copied()
        .filter(|_| rng.uniform() < keep as f64)
        .collect();
    if out.is_empty() && !members.is_empty() {
        out.push(members[rng.below(members.len())]);
    }
    out
}

/// Picks `n` of the tile's members: a random subset when it has more, all of them plus random
/// repeats when it has fewer; in random order.
pub fn sample_members(members: &[u32], n: usize, rng: &mut Rng) -> Vec<u32> {
    let mut pool = members.to_vec();
    let mut out = Vec::with_capacity(n);
    if pool.len() >= n {
        for i in 0..n {
            let j = i + rng.below(pool.len() - i);
            pool.swap(i, j);
        }
        out.extend_from_slice(&pool[..n]);
    } else {
        out.extend_from_slice(&pool);
        while out.len() < n && !pool.is_empty() {
            out.push(pool[rng.below(pool.len())]);
        }
        rng.shuffle(&mut out);
    }
    out
}

/// Builds a submap of `points` (map indices) of `tile`.
pub fn make_submap(
    map: &MapInput,
    tile: &Tile,
    points: Vec<u32>,
    aug: Augment,
    rng: &mut Rng,
) -> Submap {
    let rot = aug.rotation();
    let mut xyz = Vec::with_capacity(points.len());
    let mut features = Vec::with_capacity(points.len());
    for &i in &points {
        let p = map.xyz[i as usize];
        let nrm = map.normal[i as usize];
        let (dx, dy, dz) = (
            p[0] - tile.centre[0],
            p[1] - tile.centre[1],
            p[2] - tile.ground_z,
        );
        let mut r = apply(&rot, [dx * aug.scale, dy * aug.scale, dz * aug.scale]);
        if aug.jitter.0 > 0.0 {
            for v in &mut r {
                *v += ((rng.normal() as f32) * aug.jitter.0).clamp(-aug.jitter.1, aug.jitter.1);
            }
        }
        let n = apply(&rot, nrm);
        xyz.push(r);
        features.push([r[0], r[1], r[2], n[0], n[1], n[2]]);
    }
    Submap {
        points,
        xyz,
        features,
    }
}

/// For inference: the tile's points split into submaps of `n` so that every member appears in
/// exactly one of them as its own (each filled up with other members of the tile when short).
pub fn cover_tile(members: &[u32], n: usize, rng: &mut Rng) -> Vec<Vec<u32>> {
    let mut pool = members.to_vec();
    rng.shuffle(&mut pool);
    let parts = pool.len().div_ceil(n.max(1));
    let mut out = Vec::with_capacity(parts);
    for p in 0..parts {
        let own = &pool[p * pool.len() / parts..(p + 1) * pool.len() / parts];
        let mut v = own.to_vec();
        while v.len() < n {
            v.push(pool[rng.below(pool.len())]);
        }
        rng.shuffle(&mut v);
        out.push(v);
    }
    out
}

/// A batch of submaps with its sampling/grouping plan.
pub struct Batch {
    /// Which map each submap came from.
    pub maps: Vec<usize>,
    /// The submaps.
    pub submaps: Vec<Submap>,
    /// Sampling and grouping of every level.
    pub plan: BatchPlan,
    /// All inputs, submap after submap.
    pub features: Vec<[f32; INPUT_CHANNELS]>,
}

impl Batch {
    /// Plans a batch (in parallel over submaps).
    pub fn new(cfg: &ModelConfig, maps: Vec<usize>, submaps: Vec<Submap>) -> Batch {
        let xyz: Vec<Vec<[f32; 3]>> = submaps.iter().map(|s| s.xyz.clone()).collect();
        let plan = BatchPlan::new(&xyz, &cfg.sa);
        let features = submaps
            .iter()
            .flat_map(|s| s.features.iter().copied())
            .collect();
        Batch {
            maps,
            submaps,
            plan,
            features,
        }
    }

    /// Gathers a per-point quantity of the maps for every slot of the batch.
    pub fn gather<T: Copy>(&self, per_map: &[&[T]]) -> Vec<T> {
        self.maps
            .iter()
            .zip(&self.submaps)
            .flat_map(|(&m, s)| s.points.iter().map(move |&i| per_map[m][i as usize]))
            .collect()
    }
}

/// Every (map, tile) pair worth training on: tiles with at least `min_points` points.
pub fn training_tiles(maps: &[MapInput], cfg: &SubmapConfig) -> Vec<Vec<Tile>> {
    maps.par_iter()
        .map(|m| {
            tiles(m, cfg)
                .into_iter()
                .filter(|t| t.members.len() >= cfg.min_points)
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_map(nx: usize, ny: usize, step: f32) -> MapInput {
        let mut m = MapInput {
            name: "grid".into(),
            ..Default::default()
        };
        for i in 0..nx {
            for j in 0..ny {
                m.xyz
                    .push([i as f32 * step + 3.3, j as f32 * step - 7.1, 1.0]);
                m.normal.push([0.0, 0.0, 1.0]);
                m.ground
                    .push([i as f32 * step + 3.3, j as f32 * step - 7.1, 0.25]);
            }
        }
        m
    }

    #[test]
    fn tiles_cover_every_point_and_respect_their_squares() {
        let m = grid_map(60, 40, 0.5);
        let cfg = crate::config::ModelConfig::paper().submap;
        let t = tiles(&m, &cfg);
        let mut seen = vec![0u32; m.xyz.len()];
        for tile in &t {
            assert!((tile.ground_z - 0.25).abs() < 1e-6);
            for &i in &tile.members {
                let p = m.xyz[i as usize];
                assert!((p[0] - tile.centre[0]).abs() <= cfg.size_m / 2.0 + 1e-4);
                assert!((p[1] - tile.centre[1]).abs() <= cfg.size_m / 2.0 + 1e-4);
                seen[i as usize] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c >= 1));
        // 50 % overlap: points away from the border are in 4 tiles.
        let mid = m
            .xyz
            .iter()
            .position(|p| p[0] > 15.0 && p[1] > 2.0)
            .expect("interior");
        assert_eq!(seen[mid], 4);
        // Brute force: a point is a member exactly when it lies in the square.
        for tile in &t {
            let want: Vec<u32> = (0..m.xyz.len() as u32)
                .filter(|&i| {
                    let p = m.xyz[i as usize];
                    let lo = [tile.centre[0] - 5.0, tile.centre[1] - 5.0];
                    p[0] >= lo[0] - 1e-4
                        && p[0] < lo[0] + 10.0 - 1e-4
                        && p[1] >= lo[1] - 1e-4
                        && p[1] < lo[1] + 10.0 - 1e-4
                })
                .collect();
            assert_eq!(tile.members, want);
        }
    }

    #[test]
    fn sampling_repeats_only_when_short_and_cover_tile_covers() {
        let mut rng = Rng::new(3);
        let members: Vec<u32> = (100..150).collect();
        let s = sample_members(&members, 30, &mut rng);
        let mut u = s.clone();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), 30);
        let s = sample_members(&members, 80, &mut rng);
        let mut u = s.clone();
        u.sort();
        u.dedup();
        assert_eq!(u, members);
        let parts = cover_tile(&members, 16, &mut rng);
        assert_eq!(parts.len(), 4);
        let mut all: Vec<u32> = parts.concat();
        all.sort();
        all.dedup();
        assert_eq!(all, members);
        assert!(parts.iter().all(|p| p.len() == 16));
    }

    #[test]
    fn augmentation_rotates_coordinates_and_normals_together() {
        let mut m = grid_map(2, 1, 1.0);
        m.normal[1] = [1.0, 0.0, 0.0];
        let tile = Tile {
            centre: [3.3, -7.1],
            ground_z: 0.0,
            members: vec![0, 1],
        };
        let mut rng = Rng::new(1);
        let aug = Augment {
            yaw: std::f32::consts::FRAC_PI_2,
            ..Augment::NONE
        };
        let s = make_submap(&m, &tile, vec![1], aug, &mut rng);
        let f = s.features[0];
        assert!(
            (f[0] - 0.0).abs() < 1e-6 && (f[1] - 1.0).abs() < 1e-6 && (f[2] - 1.0).abs() < 1e-6
        );
        assert!((f[3] - 0.0).abs() < 1e-6 && (f[4] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn scale_and_tilt_keep_the_geometry_between_points_and_normals() {
        let mut m = grid_map(3, 3, 1.0);
        m.normal = vec![[0.6, 0.0, 0.8]; 9];
        let tile = Tile {
            centre: [4.3, -6.1],
            ground_z: 0.25,
            members: (0..9).collect(),
        };
        let mut rng = Rng::new(1);
        let plain = make_submap(&m, &tile, (0..9).collect(), Augment::NONE, &mut rng);
        let aug = Augment {
            yaw: 0.7,
            scale: 1.5,
            tilt: [0.05, -0.08],
            ..Augment::NONE
        };
        let moved = make_submap(&m, &tile, (0..9).collect(), aug, &mut rng);
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        for (p, q) in plain.features.iter().zip(&moved.features) {
            // Lengths scale by 1.5, normals stay unit, the angle between the two is kept.
            let (lp, lq) = (dot(&p[..3], &p[..3]).sqrt(), dot(&q[..3], &q[..3]).sqrt());
            assert!((lq - 1.5 * lp).abs() < 1e-4, "{lp} {lq}");
            assert!((dot(&q[3..], &q[3..]) - 1.0).abs() < 1e-5);
            let (cp, cq) = (dot(&p[..3], &p[3..]) / lp, dot(&q[..3], &q[3..]) / lq);
            assert!((cp - cq).abs() < 1e-5, "{cp} {cq}");
        }
        // The tilt moves the up axis: the flat grid is no longer level.
        let z: Vec<f32> = moved.features.iter().map(|f| f[2]).collect();
        assert!(z.iter().any(|&v| (v - z[0]).abs() > 0.05));
    }

    #[test]
    fn thinning_keeps_about_the_fraction_asked_and_never_nothing() {
        let mut rng = Rng::new(5);
        let members: Vec<u32> = (0..10_000).collect();
        let kept = thin_members(&members, 0.3, &mut rng);
        assert!((kept.len() as f64 - 3000.0).abs() < 200.0, "{}", kept.len());
        assert!(kept.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(thin_members(&members[..1], 0.001, &mut rng).len(), 1);
        assert_eq!(thin_members(&members, 1.0, &mut rng), members);
    }
}
