//! A synthetic labelled lot for tests and benchmarks: a wall and poles (stable, label 0) and
//! car-sized boxes (label 1), points on their surfaces with normals, and ground points.

use crate::data::MapInput;
use crate::params::Rng;

/// A lot of `w` x `l` metres from `seed`; about 60 wall points per metre, 80 per pole, 500 per car.
pub fn lot(seed: u64, w: f32, l: f32) -> MapInput {
    dense_lot(seed, w, l, 1.0)
}

/// [`lot`] with `density` times as many points on every surface (1: the same points as `lot`);
/// at 10 about 100 scored points per square metre, the density of a LiDAR map voxelised at
/// 5 cm with its ground removed.
pub fn dense_lot(seed: u64, w: f32, l: f32, density: f32) -> MapInput {
    let mut rng = Rng::new(seed);
    let per = |n: f32| (n * density) as usize;
    let mut m = MapInput {
        name: format!("synthetic-{seed}"),
        target: Some(Vec::new()),
        ..Default::default()
    };
    let push = |m: &mut MapInput, p: [f32; 3], n: [f32; 3], y: f32| {
        m.xyz.push(p);
        m.normal.push(n);
        if let Some(t) = m.target.as_mut() {
            t.push(y);
        }
    };
    for _ in 0..per(w * 60.0) {
        let x = rng.uniform() as f32 * w;
        let z = rng.uniform() as f32 * 3.0;
        push(&mut m, [x, 0.0, z], [0.0, 1.0, 0.0], 0.0);
    }
    for k in 0..(w / 4.0) as usize {
        for _ in 0..per(80.0) {
            let a = rng.uniform() as f32 * std::f32::consts::TAU;
            let z = rng.uniform() as f32 * 4.0;
            let c = [2.0 + 4.0 * k as f32, 2.0];
            push(
                &mut m,
                [c[0] + 0.1 * a.cos(), c[1] + 0.1 * a.sin(), z],
                [a.cos(), a.sin(), 0.0],
                0.0,
            );
        }
    }
    let mut row = 5.0;
    while row + 1.8 < l {
        let mut x = 1.0;
        while x + 4.5 < w {
            for _ in 0..per(500.0) {
                let u = rng.uniform() as f32;
                let v = rng.uniform() as f32;
                match rng.below(3) {
                    0 => push(
                        &mut m,
                        [x + u * 4.5, row + v * 1.8, 1.5],
                        [0.0, 0.0, 1.0],
                        1.0,
                    ),
                    1 => push(
                        &mut m,
                        [x + u * 4.5, row, 0.2 + v * 1.3],
                        [0.0, -1.0, 0.0],
                        1.0,
                    ),
                    _ => push(
                        &mut m,
                        [x, row + u * 1.8, 0.2 + v * 1.3],
                        [-1.0, 0.0, 0.0],
                        1.0,
                    ),
                }
            }
            x += 6.0;
        }
        row += 8.0;
    }
    for _ in 0..(w * l * 4.0) as usize {
        m.ground.push([
            rng.uniform() as f32 * w,
            rng.uniform() as f32 * l - 2.0,
            0.0,
        ]);
    }
    m
}
