//! Cloth Simulation Filter (Zhang et al. 2016, "An Easy-to-Use Airborne LiDAR Data Filtering
//! Method Based on Cloth Simulation").
//!
//! The cloud is turned upside down and a cloth of particles, one per `cloth_resolution_m`, falls
//! onto it under gravity. Each particle only moves vertically; internal springs pull it toward its
//! neighbours (in-place sweeps, `rigidness` of them a step, each moving a particle toward its 12
//! neighbours' weighted mean, fixed neighbours counted twice); a particle that reaches the
//! inverted surface under it (the lowest point of its cell, or, where the cell is empty, the
//! nearest cells' heights) sticks there. Gravity, collision and classification run in parallel. The simulation stops after `iterations` steps or once no
//! particle moves by more than `class_threshold_m / 100`. Optional slope post-processing sticks
//! the movable particles next to fixed ones to the surface where the surface is smooth. A point is
//! ground when its distance to the cloth (bilinear in plan) is below `class_threshold_m`.

use std::collections::VecDeque;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::{PrepError, Result, check_finite};

/// Parameters of [`csf_ground`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CsfParams {
    /// Distance between cloth particles, metres; unset, chosen from the points' spacing and
    /// extent ([`crate::derived::cloth_resolution_for`]).
    pub cloth_resolution_m: Option<f64>,
    /// 1 (steep terrain, soft cloth) to 3 (flat terrain, rigid cloth).
    pub rigidness: u8,
    /// Time step of the simulation.
    pub time_step: f64,
    /// Most simulation steps.
    pub iterations: usize,
    /// Points closer than this to the cloth are ground, metres.
    pub class_threshold_m: f64,
    /// Slope post-processing.
    pub slope_smooth: bool,
}

impl Default for CsfParams {
    fn default() -> Self {
        Self {
            cloth_resolution_m: None,
            rigidness: 3,
            time_step: 0.65,
            iterations: 500,
            class_threshold_m: 0.5,
            slope_smooth: true,
        }
    }
}

/// Gravity of the cloth simulation (as in the reference implementation).
const GRAVITY: f64 = 0.2;
/// Velocity damping per step.
const DAMPING: f64 = 0.01;
/// Height differences below which slope post-processing sticks a particle, metres.
const SMOOTH_THRESHOLD: f64 = 0.3;
const HEIGHT_THRESHOLD: f64 = 0.3;
/// The most pieces the cloud is rasterised in, side by side.
const RASTER_PIECES: usize = 4;

/// Spring neighbours: direct, diagonal and second neighbours.
const NEIGHBOURS: [(i64, i64); 12] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
    (2, 0),
    (-2, 0),
    (0, 2),
    (0, -2),
];

/// The simulated cloth, in the inverted frame (heights are `-z`).
#[derive(Debug, Clone)]
pub struct Cloth {
    /// Plan position of particle (0, 0).
    pub origin: [f64; 2],
    /// Particle spacing, metres.
    pub resolution_m: f64,
    /// Particles along x.
    pub nx: usize,
    /// Particles along y.
    pub ny: usize,
    /// Inverted height of every particle, row-major (`j * nx + i`).
    pub height: Vec<f64>,
    /// Simulation steps run.
    pub steps: usize,
}

impl Cloth {
    /// The ground height (original frame) under (x, y), bilinear between particles.
    pub fn ground_z(&self, x: f64, y: f64) -> f64 {
        -self.inverted_height(x, y)
    }

    fn inverted_height(&self, x: f64, y: f64) -> f64 {
        let fx = ((x - self.origin[0]) / self.resolution_m).clamp(0.0, (self.nx - 1) as f64);
        let fy = ((y - self.origin[1]) / self.resolution_m).clamp(0.0, (self.ny - 1) as f64);
        let i0 = (fx.floor() as usize).min(self.nx.saturating_sub(2));
        let j0 = (fy.floor() as usize).min(self.ny.saturating_sub(2));
        let i1 = (i0 + 1).min(self.nx - 1);
        let j1 = (j0 + 1).min(self.ny - 1);
        let tx = (fx - i0 as f64).clamp(0.0, 1.0);
        let ty = (fy - j0 as f64).clamp(0.0, 1.0);
        let h = |i: usize, j: usize| self.height[j * self.nx + i];
        let a = h(i0, j0) * (1.0 - tx) + h(i1, j0) * tx;
        let b = h(i0, j1) * (1.0 - tx) + h(i1, j1) * tx;
        a * (1.0 - ty) + b * ty
    }
}

fn validate(p: &CsfParams) -> Result<()> {
    let bad = |m: String| Err(PrepError::InvalidParam(m));
    if let Some(r) = p.cloth_resolution_m
        && !(r > 0.0 && r.is_finite())
    {
        return bad(format!("cloth resolution {r}"));
    }
    if !(1..=3).contains(&p.rigidness) {
        return bad(format!("rigidness {} (1..=3)", p.rigidness));
    }
    if !(p.time_step > 0.0 && p.time_step.is_finite()) {
        return bad(format!("time step {}", p.time_step));
    }
    if !(p.class_threshold_m > 0.0 && p.class_threshold_m.is_finite()) {
        return bad(format!("class threshold {}", p.class_threshold_m));
    }
    if p.iterations == 0 {
        return bad("iterations must be at least 1".into());
    }
    Ok(())
}

/// Ground flags (true = ground), one per point. An empty cloud gives an empty vector.
pub fn csf_ground(points: &[[f32; 3]], p: &CsfParams) -> Result<Vec<bool>> {
    if points.is_empty() {
        validate(p)?;
        return Ok(Vec::new());
    }
    let cloth = simulate_cloth(points, p)?;
    let thr = p.class_threshold_m;
    Ok(points
        .par_iter()
        .map(|q| {
            let c = cloth.inverted_height(f64::from(q[0]), f64::from(q[1]));
            (c - (-f64::from(q[2]))).abs() < thr
        })
        .collect())
}

/// Runs the cloth simulation and returns the cloth (for inspection or a ground model).
pub fn simulate_cloth(points: &[[f32; 3]], p: &CsfParams) -> Result<Cloth> {
    validate(p)?;
    if points.is_empty() {
        return Err(PrepError::Empty { what: "CSF" });
    }
    check_finite(points)?;
    let res = p.cloth_resolution_m.unwrap_or_else(|| {
        crate::derived::cloth_resolution_for(lts_core::density::Density::of(points).as_ref())
    });
    let (mut minx, mut miny, mut maxx, mut maxy) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    let mut top = f64::MIN;
    for q in points {
        minx = minx.min(f64::from(q[0]));
        maxx = maxx.max(f64::from(q[0]));
        miny = miny.min(f64::from(q[1]));
        maxy = maxy.max(f64::from(q[1]));
        top = top.max(-f64::from(q[2]));
    }
    let buffer = 2usize;
    let nx = ((maxx - minx) / res).ceil() as usize + 1 + 2 * buffer;
    let ny = ((maxy - miny) / res).ceil() as usize + 1 + 2 * buffer;
    let cells = nx
        .checked_mul(ny)
        .filter(|&c| c <= 400_000_000)
        .ok_or_else(|| {
            PrepError::InvalidParam(format!(
                "cloth of {nx} x {ny} particles: resolution too fine for the extent"
            ))
        })?;
    let origin = [minx - buffer as f64 * res, miny - buffer as f64 * res];

    // rasterise: per particle, the highest inverted point (lowest point) of its cell. A few
    // pieces of the cloud in parallel, each into a raster of its own, then merged (maxima, in
    // any order); no more pieces than keep the rasters within 8 bytes a point.
    let cell_of = |q: &[f32; 3]| {
        let fx = (f64::from(q[0]) - origin[0]) / res;
        let fy = (f64::from(q[1]) - origin[1]) / res;
        let i = (fx.round() as usize).min(nx - 1);
        let j = (fy.round() as usize).min(ny - 1);
        j * nx + i
    };
    let pieces = rayon::current_num_threads()
        .min(RASTER_PIECES)
        .min(2 * points.len() / cells)
        .max(1);
    let rasters: Vec<Vec<f32>> = points
        .par_chunks(points.len().div_ceil(pieces))
        .map(|piece| {
            let mut r = vec![f32::NAN; cells];
            for q in piece {
                let b = &mut r[cell_of(q)];
                if b.is_nan() || -q[2] > *b {
                    *b = -q[2];
                }
            }
            r
        })
        .collect();
    let mut surface = vec![f64::NAN; cells];
    for r in rasters {
        for (b, h) in surface.iter_mut().zip(r) {
            if !h.is_nan() && (b.is_nan() || f64::from(h) > *b) {
                *b = f64::from(h);
            }
        }
    }
    fill_holes(&mut surface, nx, ny);

    // simulate
    let start = top + 0.05;
    let mut pos = vec![start; cells];
    let mut old = vec![start; cells];
    let mut movable = vec![true; cells];
    let dt2 = p.time_step * p.time_step;
    let beta = 1.0 - 0.7f64.powi(i32::from(p.rigidness));
    let stop = p.class_threshold_m / 100.0;
    let mut steps = 0usize;
    for _ in 0..p.iterations {
        steps += 1;
        let before = pos.clone();
        // gravity (Verlet)
        pos.par_iter_mut()
            .zip(old.par_iter_mut())
            .zip(movable.par_iter())
            .for_each(|((z, o), &m)| {
                if m {
                    let cur = *z;
                    *z = cur + (cur - *o) * (1.0 - DAMPING) - GRAVITY * dt2;
                    *o = cur;
                }
            });
        // springs: in-place (Gauss-Seidel) sweeps, alternating direction, so that the fixed
        // particles' pull travels across the cloth within one step as in the reference method
        for pass in 0..p.rigidness {
            let forward = pass % 2 == 0;
            for k in 0..cells {
                let c = if forward { k } else { cells - 1 - k };
                if !movable[c] {
                    continue;
                }
                let (i, j) = (c % nx, c / nx);
                let (mut sum, mut wsum) = (0.0, 0.0);
                for (di, dj) in NEIGHBOURS {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    if a < 0 || b < 0 || a >= nx as i64 || b >= ny as i64 {
                        continue;
                    }
                    let n = b as usize * nx + a as usize;
                    let w = if movable[n] { 1.0 } else { 2.0 };
                    sum += w * (pos[n] - pos[c]);
                    wsum += w;
                }
                if wsum > 0.0 {
                    pos[c] += beta * sum / wsum;
                }
            }
        }
        // collision with the inverted surface
        let max_move = pos
            .par_iter_mut()
            .zip(movable.par_iter_mut())
            .zip(surface.par_iter())
            .zip(before.par_iter())
            .map(|(((z, m), &s), &b)| {
                if !*m {
                    return 0.0;
                }
                if *z < s {
                    *z = s;
                    *m = false;
                }
                (*z - b).abs()
            })
            .reduce(|| 0.0, f64::max);
        if max_move < stop || !movable.par_iter().any(|&m| m) {
            break;
        }
    }
    if p.slope_smooth {
        slope_postprocess(&mut pos, &mut movable, &surface, nx, ny);
    }
    tracing::debug!(nx, ny, steps, "cloth simulation");
    Ok(Cloth {
        origin,
        resolution_m: res,
        nx,
        ny,
        height: pos,
        steps,
    })
}

/// Gives every NaN cell the mean of its already-filled 4-neighbours, growing outward in rings
/// from the filled cells (nearest-filled heights).
fn fill_holes(h: &mut [f64], nx: usize, ny: usize) {
    let mut frontier: Vec<usize> = Vec::new();
    let mut queued = vec![false; h.len()];
    for c in 0..h.len() {
        if h[c].is_nan() {
            continue;
        }
        for n in neighbours4(c, nx, ny) {
            if h[n].is_nan() && !queued[n] {
                queued[n] = true;
                frontier.push(n);
            }
        }
    }
    if frontier.is_empty() && h.iter().all(|v| v.is_nan()) {
        h.iter_mut().for_each(|v| *v = 0.0);
        return;
    }
    while !frontier.is_empty() {
        let vals: Vec<f64> = frontier
            .iter()
            .map(|&c| {
                let (mut s, mut k) = (0.0, 0);
                for n in neighbours4(c, nx, ny) {
                    if !h[n].is_nan() {
                        s += h[n];
                        k += 1;
                    }
                }
                if k > 0 { s / f64::from(k) } else { 0.0 }
            })
            .collect();
        for (&c, v) in frontier.iter().zip(vals) {
            h[c] = v;
        }
        let mut next = Vec::new();
        for &c in &frontier {
            for n in neighbours4(c, nx, ny) {
                if h[n].is_nan() && !queued[n] {
                    queued[n] = true;
                    next.push(n);
                }
            }
        }
        frontier = next;
    }
}

fn neighbours4(c: usize, nx: usize, ny: usize) -> impl Iterator<Item = usize> {
    let (i, j) = (c % nx, c / nx);
    [
        (i > 0).then(|| c - 1),
        (i + 1 < nx).then(|| c + 1),
        (j > 0).then(|| c - nx),
        (j + 1 < ny).then(|| c + nx),
    ]
    .into_iter()
    .flatten()
}

/// Slope post-processing: starting from the movable particles next to fixed ones, sticks a
/// movable particle to the surface when the surface is smooth between it and its fixed neighbour
/// and the cloth is close to the surface there, then continues from it (breadth first).
fn slope_postprocess(pos: &mut [f64], movable: &mut [bool], surface: &[f64], nx: usize, ny: usize) {
    let mut queue = VecDeque::new();
    for c in 0..pos.len() {
        if !movable[c] {
            continue;
        }
        let edge = neighbours4(c, nx, ny).any(|n| {
            !movable[n]
                && (surface[c] - surface[n]).abs() < SMOOTH_THRESHOLD
                && (surface[c] - pos[c]).abs() < HEIGHT_THRESHOLD
        });
        if edge {
            queue.push_back(c);
        }
    }
    for &c in &queue {
        pos[c] = surface[c];
        movable[c] = false;
    }
    while let Some(c) = queue.pop_front() {
        for n in neighbours4(c, nx, ny) {
            if movable[n]
                && (surface[c] - surface[n]).abs() < SMOOTH_THRESHOLD
                && (surface[n] - pos[n]).abs() < HEIGHT_THRESHOLD
            {
                pos[n] = surface[n];
                movable[n] = false;
                queue.push_back(n);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{SceneParams, scene, terrain_height};

    #[test]
    fn sloped_terrain_with_boxes() {
        let sp = SceneParams {
            points: 120_000,
            noise_m: 0.02,
            sloped: true,
            ..SceneParams::default()
        };
        let s = scene(&sp, 11);
        let t = std::time::Instant::now();
        let g = csf_ground(&s.points, &CsfParams::default()).unwrap();
        let agree = g.iter().zip(&s.ground).filter(|(a, b)| a == b).count();
        let ratio = agree as f64 / g.len() as f64;
        let gt_ground = s.ground.iter().filter(|&&b| b).count();
        let ground_ok = g.iter().zip(&s.ground).filter(|(a, b)| **a && **b).count();
        let off_ok = g
            .iter()
            .zip(&s.ground)
            .filter(|(a, b)| !**a && !**b)
            .count();
        println!(
            "CSF synthetic sloped: agreement {:.2} % ({} points, ground recall {:.2} %, off-ground recall {:.2} %) in {:?}",
            100.0 * ratio,
            g.len(),
            100.0 * ground_ok as f64 / gt_ground as f64,
            100.0 * off_ok as f64 / (g.len() - gt_ground) as f64,
            t.elapsed()
        );
        // off-ground points closer to the terrain than the class threshold (the feet of walls
        // and poles) are ground by CSF's definition: report them, score the rest
        let band = |i: usize| {
            let q = s.points[i];
            !s.ground[i]
                && f64::from(q[2]) - terrain_height(true, f64::from(q[0]), f64::from(q[1]))
                    < CsfParams::default().class_threshold_m
        };
        let scored: Vec<usize> = (0..g.len()).filter(|&i| !band(i)).collect();
        let agree_scored = scored.iter().filter(|&&i| g[i] == s.ground[i]).count();
        let r2 = agree_scored as f64 / scored.len() as f64;
        let missed_high = scored.iter().filter(|&&i| !s.ground[i] && g[i]).count();
        println!(
            "CSF synthetic sloped: {} off-ground points within the class threshold of the terrain left out; agreement on the rest {:.2} % ({missed_high} off-ground above the band called ground)",
            g.len() - scored.len(),
            100.0 * r2
        );
        assert!(r2 > 0.99, "agreement {r2}");
    }

    #[test]
    fn params_are_checked() {
        let bad = CsfParams {
            rigidness: 4,
            ..CsfParams::default()
        };
        assert!(csf_ground(&[[0.0; 3]], &bad).is_err());
        assert_eq!(
            csf_ground(&[], &CsfParams::default()).unwrap(),
            Vec::<bool>::new()
        );
        let one = csf_ground(&[[1.0, 2.0, 3.0]], &CsfParams::default()).unwrap();
        assert_eq!(one, vec![true]);
    }

    #[test]
    fn the_cloth_is_the_same_on_any_number_of_threads() {
        // Rasterised in one piece on one thread and in pieces on four: the same lowest point
        // under every particle, so the same cloth to the bit.
        let sp = SceneParams {
            points: 60_000,
            noise_m: 0.02,
            sloped: true,
            ..SceneParams::default()
        };
        let s = scene(&sp, 5);
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| simulate_cloth(&s.points, &CsfParams::default()).unwrap())
        };
        let (one, four) = (on(1), on(4));
        let bits = |c: &Cloth| c.height.iter().map(|h| h.to_bits()).collect::<Vec<u64>>();
        assert_eq!((one.nx, one.ny, one.steps), (four.nx, four.ny, four.steps));
        assert!(bits(&one) == bits(&four));
    }
}
