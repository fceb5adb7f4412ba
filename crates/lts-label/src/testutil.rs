//! Test clouds.

pub use crate::bench::Rng;

/// Points on a few planes and a pole (a 10 m site), with `noise` metres of jitter.
pub fn surface_cloud(n: usize, seed: u64, noise: f32) -> Vec<[f32; 3]> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|i| {
            let (a, b) = (r.range(0.0, 10.0), r.range(0.0, 6.0));
            let p = match i % 4 {
                0 => [a, 0.0, b],           // facade
                1 => [0.0, a, b],           // facade
                2 => [a, b, 3.0 + 0.1 * a], // sloped roof
                _ => {
                    let t = a * 0.6283;
                    [5.0 + 0.15 * t.cos(), 5.0 + 0.15 * t.sin(), b] // pole
                }
            };
            [
                p[0] + r.noise(noise),
                p[1] + r.noise(noise),
                p[2] + r.noise(noise),
            ]
        })
        .collect()
}
