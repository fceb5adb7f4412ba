//! Small deterministic synthetic scenes for tests and benchmarks (no `rand` dependency).
//!
//! A scene is a terrain (flat or sloped and rolling) with boxes (buildings, cars), cylinders
//! (poles, trunks) and a few walls standing on it, sampled uniformly by area with Gaussian noise.
//! Every point knows whether it was sampled from the terrain.

use lts_core::rng::SplitMix64;

/// A sampled scene.
#[derive(Debug, Clone, Default)]
pub struct Scene {
    /// The points.
    pub points: Vec<[f32; 3]>,
    /// True where the point was sampled from the terrain.
    pub ground: Vec<bool>,
}

/// How to build a scene.
#[derive(Debug, Clone)]
pub struct SceneParams {
    /// Side of the square site, metres (centred on the origin).
    pub size_m: f64,
    /// Number of points (approximately).
    pub points: usize,
    /// Standard deviation of the noise, metres.
    pub noise_m: f64,
    /// A sloped, rolling terrain instead of a flat one.
    pub sloped: bool,
    /// Seed of the object layout (the same layout for every sampling seed).
    pub layout_seed: u64,
}

impl Default for SceneParams {
    fn default() -> Self {
        Self {
            size_m: 60.0,
            points: 200_000,
            noise_m: 0.005,
            sloped: false,
            layout_seed: 7,
        }
    }
}

/// Terrain height of a scene at (x, y).
pub fn terrain_height(sloped: bool, x: f64, y: f64) -> f64 {
    if sloped {
        0.12 * x + 0.05 * y + 0.8 * (x / 9.0).sin() * (y / 13.0).cos()
    } else {
        0.0
    }
}

#[derive(Debug, Clone, Copy)]
enum Shape {
    /// centre x, y, half sizes hx, hy, height, yaw
    Box([f64; 6]),
    /// centre x, y, radius, height
    Cylinder([f64; 4]),
}

fn layout(p: &SceneParams) -> Vec<Shape> {
    let mut rng = SplitMix64::new(p.layout_seed);
    let half = p.size_m / 2.0;
    let mut shapes = Vec::new();
    let n_box = ((p.size_m / 60.0).powi(2) * 9.0).ceil() as usize;
    for i in 0..n_box {
        let big = i % 3 == 0;
        let (hx, hy, h) = if big {
            (
                rng.range(3.0, 7.0),
                rng.range(2.0, 5.0),
                rng.range(3.0, 8.0),
            )
        } else {
            (
                rng.range(0.8, 2.4),
                rng.range(0.8, 1.2),
                rng.range(1.2, 2.0),
            )
        };
        shapes.push(Shape::Box([
            rng.range(-half + 8.0, half - 8.0),
            rng.range(-half + 8.0, half - 8.0),
            hx,
            hy,
            h,
            rng.range(0.0, std::f64::consts::PI),
        ]));
    }
    let n_cyl = ((p.size_m / 60.0).powi(2) * 8.0).ceil() as usize;
    for _ in 0..n_cyl {
        shapes.push(Shape::Cylinder([
            rng.range(-half + 3.0, half - 3.0),
            rng.range(-half + 3.0, half - 3.0),
            rng.range(0.1, 0.4),
            rng.range(3.0, 8.0),
        ]));
    }
    shapes
}

/// Samples a scene with `seed` (different seeds, same layout: two "sessions" of one site).
pub fn scene(p: &SceneParams, seed: u64) -> Scene {
    let shapes = layout(p);
    let mut rng = SplitMix64::new(seed.wrapping_mul(31).wrapping_add(1));
    let half = p.size_m / 2.0;
    // areas: terrain, then every shape's visible surfaces
    let mut areas = vec![p.size_m * p.size_m];
    for s in &shapes {
        areas.push(match *s {
            Shape::Box([_, _, hx, hy, h, _]) => 4.0 * (hx + hy) * h + 4.0 * hx * hy,
            Shape::Cylinder([_, _, r, h]) => std::f64::consts::TAU * r * h,
        });
    }
    let total: f64 = areas.iter().sum();
    let mut out = Scene::default();
    let sloped = p.sloped;
    let push = |out: &mut Scene, rng: &mut SplitMix64, x: f64, y: f64, z: f64, g: bool| {
        let n = p.noise_m;
        out.points.push([
            (x + n * rng.normal()) as f32,
            (y + n * rng.normal()) as f32,
            (z + n * rng.normal()) as f32,
        ]);
        out.ground.push(g);
    };
    for (i, a) in areas.iter().enumerate() {
        let n = ((a / total) * p.points as f64).round() as usize;
        if i == 0 {
            for _ in 0..n {
                let x = rng.range(-half, half);
                let y = rng.range(-half, half);
                if inside_any(&shapes, x, y) {
                    continue;
                }
                push(&mut out, &mut rng, x, y, terrain_height(sloped, x, y), true);
            }
            continue;
        }
        match shapes[i - 1] {
            Shape::Box([cx, cy, hx, hy, h, yaw]) => {
                let base = terrain_height(sloped, cx, cy) - 0.3;
                let top = base + 0.3 + h;
                let (s, c) = yaw.sin_cos();
                let side_area = 4.0 * (hx + hy) * h;
                for _ in 0..n {
                    let (u, v, z) = if rng.uniform() * (side_area + 4.0 * hx * hy) < side_area {
                        let t = rng.uniform() * 4.0 * (hx + hy);
                        let z = rng.range(base, top);
                        let (u, v) = if t < 2.0 * hx {
                            (t - hx, hy)
                        } else if t < 4.0 * hx {
                            (t - 3.0 * hx, -hy)
                        } else if t < 4.0 * hx + 2.0 * hy {
                            (hx, t - 4.0 * hx - hy)
                        } else {
                            (-hx, t - 4.0 * hx - 3.0 * hy)
                        };
                        (u, v, z)
                    } else {
                        (rng.range(-hx, hx), rng.range(-hy, hy), top)
                    };
                    let x = cx + c * u - s * v;
                    let y = cy + s * u + c * v;
                    if z < terrain_height(sloped, x, y) {
                        continue;
                    }
                    push(&mut out, &mut rng, x, y, z, false);
                }
            }
            Shape::Cylinder([cx, cy, r, h]) => {
                let base = terrain_height(sloped, cx, cy) - 0.3;
                for _ in 0..n {
                    let a = rng.range(0.0, std::f64::consts::TAU);
                    let x = cx + r * a.cos();
                    let y = cy + r * a.sin();
                    let z = rng.range(base, base + 0.3 + h);
                    if z < terrain_height(sloped, x, y) {
                        continue;
                    }
                    push(&mut out, &mut rng, x, y, z, false);
                }
            }
        }
    }
    out
}

fn inside_any(shapes: &[Shape], x: f64, y: f64) -> bool {
    shapes.iter().any(|s| match *s {
        Shape::Box([cx, cy, hx, hy, _, yaw]) => {
            let (s, c) = yaw.sin_cos();
            let (dx, dy) = (x - cx, y - cy);
            let u = c * dx + s * dy;
            let v = -s * dx + c * dy;
            u.abs() < hx && v.abs() < hy
        }
        Shape::Cylinder([cx, cy, r, _]) => (x - cx).powi(2) + (y - cy).powi(2) < r * r,
    })
}
