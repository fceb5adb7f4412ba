//! Voxel-grid downsampling (one centroid per occupied voxel).

use std::collections::HashMap;

/// One point per occupied voxel of edge `voxel_m` (the centroid of its points), in the
/// lexicographic order of the voxel indices (deterministic, spatially coherent).
pub(crate) fn downsample(points: &[[f32; 3]], voxel_m: f64) -> Vec<[f32; 3]> {
    if voxel_m.is_nan() || voxel_m <= 0.0 {
        return points.to_vec();
    }
    let inv = 1.0 / voxel_m;
    let mut cells: HashMap<[i32; 3], ([f64; 3], u32)> = HashMap::with_capacity(points.len() / 4);
    for p in points {
        let key = [
            (f64::from(p[0]) * inv).floor() as i32,
            (f64::from(p[1]) * inv).floor() as i32,
            (f64::from(p[2]) * inv).floor() as i32,
        ];
        let e = cells.entry(key).or_insert(([0.0; 3], 0));
        e.0[0] += f64::from(p[0]);
        e.0[1] += f64::from(p[1]);
        e.0[2] += f64::from(p[2]);
        e.1 += 1;
    }
    let mut v: Vec<([i32; 3], [f32; 3])> = cells
        .into_iter()
        .map(|(k, (s, n))| {
            let n = f64::from(n);
            (k, [(s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32])
        })
        .collect();
    v.sort_unstable_by_key(|(k, _)| *k);
    v.into_iter().map(|(_, p)| p).collect()
}
