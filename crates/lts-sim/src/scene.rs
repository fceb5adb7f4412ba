//! A scene: tagged primitives and a uniform 2-D grid over their footprints, so that a ray tests
//! only the primitives of the cells it crosses.
//!
//! The ray walks the grid cell by cell (Amanatides-Woo traversal of its x-y projection) between
//! the heights where it can meet anything, and stops as soon as the nearest hit found lies before
//! the exit of the current cell: occlusion is exact, the first surface along the ray wins.

use lts_core::rng::hash_unit;

use crate::class::Class;
use crate::geometry::{Hit, Ray, Shape};

/// A shape tagged with its class and the instance (object) it belongs to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    /// The geometry.
    pub shape: Shape,
    /// The semantic class of its surface.
    pub class: Class,
    /// The object it is part of (unique within a session; stable across sessions for objects that
    /// persist).
    pub instance: u32,
    /// Probability in [0, 1) that a ray passes through unhindered (tree crowns); 0 for solids.
    pub porosity: f32,
}

impl Primitive {
    /// A solid primitive.
    pub fn solid(shape: Shape, class: Class, instance: u32) -> Self {
        Self {
            shape,
            class,
            instance,
            porosity: 0.0,
        }
    }
}

/// What a ray met in a scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneHit {
    /// Distance and normal.
    pub hit: Hit,
    /// Index of the primitive in [`Scene::primitives`].
    pub primitive: u32,
    /// Its class.
    pub class: Class,
    /// Its instance.
    pub instance: u32,
}

/// Primitives with a uniform grid over their x-y bounds.
#[derive(Debug, Clone)]
pub struct Scene {
    prims: Vec<Primitive>,
    /// Primitives tested by every ray (the ground plane).
    unbounded: Vec<u32>,
    origin: [f64; 2],
    cell: f64,
    nx: usize,
    ny: usize,
    /// Start of each cell's list in `items` (`nx * ny + 1` entries).
    offsets: Vec<u32>,
    items: Vec<u32>,
    top: f64,
}

impl Scene {
    /// Builds the grid; `cell_m` is the cell size (a few metres suits a parking lot).
    pub fn new(prims: Vec<Primitive>, cell_m: f64) -> Self {
        let cell = if cell_m.is_finite() && cell_m > 0.01 {
            cell_m
        } else {
            4.0
        };
        let mut unbounded = Vec::new();
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        let mut top = f64::NEG_INFINITY;
        for (i, p) in prims.iter().enumerate() {
            if matches!(p.shape, Shape::Ground { .. }) {
                unbounded.push(i as u32);
                continue;
            }
            let b = p.shape.bounds();
            for k in 0..2 {
                lo[k] = lo[k].min(b.min[k]);
                hi[k] = hi[k].max(b.max[k]);
            }
            top = top.max(b.max[2]);
        }
        if !lo[0].is_finite() {
            lo = [0.0; 2];
            hi = [cell; 2];
            top = 0.0;
        }
        let nx = (((hi[0] - lo[0]) / cell).ceil() as usize).max(1);
        let ny = (((hi[1] - lo[1]) / cell).ceil() as usize).max(1);
        let cell_range = |v0: f64, v1: f64, o: f64, n: usize| {
            let a = (((v0 - o) / cell).floor().max(0.0) as usize).min(n - 1);
            let b = (((v1 - o) / cell).floor().max(0.0) as usize).min(n - 1);
            a..=b
        };
        let mut counts = vec![0u32; nx * ny + 1];
        let mut spans = Vec::with_capacity(prims.len());
        for (i, p) in prims.iter().enumerate() {
            if unbounded.contains(&(i as u32)) {
                spans.push(None);
                continue;
            }
            let b = p.shape.bounds();
            let xs = cell_range(b.min[0], b.max[0], lo[0], nx);
            let ys = cell_range(b.min[1], b.max[1], lo[1], ny);
            for y in ys.clone() {
                for x in xs.clone() {
                    counts[y * nx + x + 1] += 1;
                }
            }
            spans.push(Some((xs, ys)));
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; counts[nx * ny] as usize];
        for (i, span) in spans.into_iter().enumerate() {
            if let Some((xs, ys)) = span {
                for y in ys {
                    for x in xs.clone() {
                        let c = y * nx + x;
                        items[fill[c] as usize] = i as u32;
                        fill[c] += 1;
                    }
                }
            }
        }
        Self {
            prims,
            unbounded,
            origin: lo,
            cell,
            nx,
            ny,
            offsets: counts,
            items,
            top: top + 1e-6,
        }
    }

    /// The primitives, in the order given to [`Scene::new`].
    pub fn primitives(&self) -> &[Primitive] {
        &self.prims
    }

    /// The nearest surface along `ray` with `t_min < t < t_max`.
    ///
    /// `ray_key` decides, for porous primitives, whether this ray passes through (a hash of the
    /// key and the primitive, so the answer is the same whichever thread asks).
    pub fn cast(&self, ray: &Ray, t_min: f64, t_max: f64, ray_key: u64) -> Option<SceneHit> {
        let mut best_t = t_max;
        let mut best: Option<(Hit, u32)> = None;
        let test = |i: u32, best_t: &mut f64, best: &mut Option<(Hit, u32)>| {
            let p = &self.prims[i as usize];
            if let Some(h) = p.shape.intersect(ray, t_min, *best_t) {
                if p.porosity > 0.0 && hash_unit(&[ray_key, i as u64]) < p.porosity as f64 {
                    return;
                }
                *best_t = h.t;
                *best = Some((h, i));
            }
        };
        for &i in &self.unbounded {
            test(i, &mut best_t, &mut best);
        }
        if let Some((t0, t1)) = self.clip(ray, t_min, best_t) {
            self.walk(ray, t0, t1, |i, t_exit| {
                for &pi in self.cell_items(i) {
                    test(pi, &mut best_t, &mut best);
                }
                best_t <= t_exit
            });
        }
        best.map(|(hit, i)| {
            let p = &self.prims[i as usize];
            SceneHit {
                hit,
                primitive: i,
                class: p.class,
                instance: p.instance,
            }
        })
    }

    fn cell_items(&self, c: usize) -> &[u32] {
        &self.items[self.offsets[c] as usize..self.offsets[c + 1] as usize]
    }

    /// The part of the ray inside the grid's box (x, y extent, heights 0..top).
    fn clip(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<(f64, f64)> {
        let (mut t0, mut t1) = (t_min.max(0.0), t_max);
        let lo = [self.origin[0], self.origin[1], f64::NEG_INFINITY];
        let hi = [
            self.origin[0] + self.nx as f64 * self.cell,
            self.origin[1] + self.ny as f64 * self.cell,
            self.top,
        ];
        for k in 0..3 {
            let (o, d) = (ray.origin[k], ray.dir[k]);
            if d.abs() < 1e-15 {
                if o < lo[k] || o > hi[k] {
                    return None;
                }
                continue;
            }
            let (mut a, mut b) = ((lo[k] - o) / d, (hi[k] - o) / d);
            if a > b {
                std::mem::swap(&mut a, &mut b);
            }
            t0 = t0.max(a);
            t1 = t1.min(b);
        }
        (t0 <= t1).then_some((t0, t1))
    }

    /// Visits the cells crossed by the ray between `t0` and `t1`, in order; `visit(cell, t_exit)`
    /// returns true to stop.
    fn walk(&self, ray: &Ray, t0: f64, t1: f64, mut visit: impl FnMut(usize, f64) -> bool) {
        let p = ray.at(t0);
        let idx =
            |v: f64, o: f64, n: usize| (((v - o) / self.cell).floor().max(0.0) as usize).min(n - 1);
        let mut ix = idx(p.x, self.origin[0], self.nx);
        let mut iy = idx(p.y, self.origin[1], self.ny);
        let axis = |d: f64, i: usize, o: f64, start: f64| -> (i64, f64, f64) {
            if d > 1e-15 {
                let edge = o + (i + 1) as f64 * self.cell;
                (1, (edge - start) / d, self.cell / d)
            } else if d < -1e-15 {
                let edge = o + i as f64 * self.cell;
                (-1, (edge - start) / d, -self.cell / d)
            } else {
                (0, f64::INFINITY, f64::INFINITY)
            }
        };
        let (sx, mut tx, dtx) = axis(ray.dir.x, ix, self.origin[0], ray.origin.x);
        let (sy, mut ty, dty) = axis(ray.dir.y, iy, self.origin[1], ray.origin.y);
        loop {
            let t_exit = tx.min(ty);
            if visit(iy * self.nx + ix, t_exit) || t_exit >= t1 {
                return;
            }
            if tx < ty {
                let n = ix as i64 + sx;
                if n < 0 || n >= self.nx as i64 {
                    return;
                }
                ix = n as usize;
                tx += dtx;
            } else {
                let n = iy as i64 + sy;
                if n < 0 || n >= self.ny as i64 {
                    return;
                }
                iy = n as usize;
                ty += dty;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{OrientedBox, Vec3, VerticalCylinder};

    fn ground() -> Primitive {
        Primitive::solid(
            Shape::Ground {
                min: [-50.0, -50.0],
                max: [50.0, 50.0],
            },
            Class::Ground,
            0,
        )
    }

    #[test]
    fn nearest_of_many_and_brute_force_agree() {
        let mut prims = vec![ground()];
        let mut rng = lts_core::rng::SplitMix64::new_mixed(3);
        for i in 0..200 {
            let (x, y) = (rng.range(-40.0, 40.0), rng.range(-40.0, 40.0));
            let shape = if i % 2 == 0 {
                Shape::Box(OrientedBox::standing(
                    x,
                    y,
                    0.0,
                    [
                        rng.range(0.5, 5.0),
                        rng.range(0.5, 3.0),
                        rng.range(0.5, 6.0),
                    ],
                    rng.range(0.0, 3.0),
                ))
            } else {
                Shape::Cylinder(VerticalCylinder {
                    center: [x, y],
                    radius: rng.range(0.1, 1.0),
                    z_min: 0.0,
                    z_max: rng.range(1.0, 9.0),
                })
            };
            prims.push(Primitive::solid(shape, Class::Building, i + 1));
        }
        let scene = Scene::new(prims.clone(), 3.0);
        for k in 0..3000u64 {
            let o = Vec3::new(rng.range(-30.0, 30.0), rng.range(-30.0, 30.0), 1.8);
            let az = rng.range(0.0, std::f64::consts::TAU);
            let el = rng.range(-0.6, 0.3);
            let ray = Ray::new(
                o,
                Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
            );
            let got = scene
                .cast(&ray, 0.0, 80.0, k)
                .map(|h| (h.primitive, h.hit.t));
            let mut want: Option<(u32, f64)> = None;
            for (i, p) in prims.iter().enumerate() {
                if let Some(h) = p.shape.intersect(&ray, 0.0, 80.0)
                    && want.is_none_or(|w| h.t < w.1)
                {
                    want = Some((i as u32, h.t));
                }
            }
            assert_eq!(got, want, "ray {k}");
        }
    }
}
