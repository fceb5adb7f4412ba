//! Normals by PCA over the k nearest neighbours or a radius, oriented consistently.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::knn::Tree;
use crate::{PrepError, Result, check_finite};

/// Parameters of [`estimate_normals`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct NormalParams {
    /// Neighbours per point (the point itself included). With `radius_m`, the most taken.
    pub k: usize,
    /// Take the neighbours within this radius instead of the k nearest (at most `k` of them,
    /// the nearest first when there are more).
    pub radius_m: Option<f64>,
}

impl Default for NormalParams {
    fn default() -> Self {
        Self {
            k: 20,
            radius_m: None,
        }
    }
}

/// The unit normal (smallest-eigenvalue eigenvector of the covariance) of a neighbourhood and
/// its surface variation `l0 / (l0 + l1 + l2)`; `None` below 3 points or when degenerate.
pub(crate) fn pca_normal(
    points: &[[f32; 3]],
    idx: impl Iterator<Item = usize> + Clone,
) -> Option<(Vector3<f64>, f64)> {
    pca_shape(points, idx).map(|(n, variation, _)| (n, variation))
}

/// [`pca_normal`], with the covariance's eigenvalues too, smallest first (each at least 0).
pub(crate) fn pca_shape(
    points: &[[f32; 3]],
    idx: impl Iterator<Item = usize> + Clone,
) -> Option<(Vector3<f64>, f64, [f64; 3])> {
    let cov = covariance(points, idx)?;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let n = eig.eigenvectors.column(order[0]).into_owned();
    let norm = n.norm();
    if norm.is_nan() || norm <= 0.0 || !norm.is_finite() {
        return None;
    }
    let sum = eig.eigenvalues.sum();
    let variation = if sum > 0.0 {
        eig.eigenvalues[order[0]].max(0.0) / sum
    } else {
        0.0
    };
    let eigenvalues = order.map(|k| eig.eigenvalues[k].max(0.0));
    Some((n / norm, variation, eigenvalues))
}

/// Covariance of the points at `idx` (None below 3 points).
pub(crate) fn covariance(
    points: &[[f32; 3]],
    idx: impl Iterator<Item = usize> + Clone,
) -> Option<Matrix3<f64>> {
    let mut n = 0usize;
    let mut mean = Vector3::zeros();
    for i in idx.clone() {
        let p = points[i];
        mean += Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        n += 1;
    }
    if n < 3 {
        return None;
    }
    mean /= n as f64;
    let mut cov = Matrix3::zeros();
    for i in idx {
        let p = points[i];
        let d = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])) - mean;
        cov += d * d.transpose();
    }
    Some(cov / n as f64)
}

/// Where each point was measured from, to orient its normal towards.
#[derive(Debug, Clone, Copy)]
pub enum Sensors<'a> {
    /// One sensor position per point.
    PerPoint(&'a [[f32; 3]]),
    /// The position of each point's scan, `positions[scan[i]]`; a point whose scan has none is
    /// taken as seen from 10 m above it. A session's points need only their scan index (4 bytes
    /// a point, where a position is 12).
    PerScan {
        /// Each point's scan.
        scan: &'a [u32],
        /// Each scan's sensor position.
        positions: &'a [[f32; 3]],
    },
}

impl Sensors<'_> {
    /// Points it has a position for.
    pub fn len(&self) -> usize {
        match self {
            Self::PerPoint(s) => s.len(),
            Self::PerScan { scan, .. } => scan.len(),
        }
    }

    /// Whether it has no position.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The sensor position of point `i`, at `q`.
    pub fn at(&self, i: usize, q: &[f32; 3]) -> [f32; 3] {
        match self {
            Self::PerPoint(s) => s[i],
            Self::PerScan { scan, positions } => positions
                .get(scan[i] as usize)
                .copied()
                .unwrap_or([q[0], q[1], q[2] + 10.0]),
        }
    }

    /// One position per point, as a vector.
    pub fn per_point(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        match self {
            Self::PerPoint(s) => s.to_vec(),
            Self::PerScan { .. } => points
                .par_iter()
                .enumerate()
                .map(|(i, q)| self.at(i, q))
                .collect(),
        }
    }
}

/// Unit normals, one per point. Oriented toward `sensor[i]` (the sensor position when point `i`
/// was measured) when given, else with a non-negative z (upwards). A point whose neighbourhood is
/// degenerate (fewer than 3 neighbours, all collinear) gets +z.
pub fn estimate_normals(
    points: &[[f32; 3]],
    sensor: Option<&[[f32; 3]]>,
    p: &NormalParams,
) -> Result<Vec<[f32; 3]>> {
    estimate(points, sensor, p, false)
}

/// [`estimate_normals`] with every query answered alone by the k-d tree instead of on the grid
/// ([`crate::grid_knn`]): the same normals (up to the choice between neighbours at exactly the
/// same distance), the reference `lts bench prep` times the grid against.
pub fn estimate_normals_by_tree(
    points: &[[f32; 3]],
    sensor: Option<&[[f32; 3]]>,
    p: &NormalParams,
) -> Result<Vec<[f32; 3]>> {
    estimate(points, sensor, p, true)
}

fn estimate(
    points: &[[f32; 3]],
    sensor: Option<&[[f32; 3]]>,
    p: &NormalParams,
    by_tree: bool,
) -> Result<Vec<[f32; 3]>> {
    let sensor = sensor.map(Sensors::PerPoint);
    check_normal_inputs(points, sensor.as_ref(), p)?;
    let tree = Tree::new(points)?;
    Ok(normals_with(points, &tree, sensor, p, by_tree))
}

/// What [`estimate_normals`] refuses: a bad `k` or radius, fewer than 3 points, sensor positions
/// not one per point, points that are not finite.
pub(crate) fn check_normal_inputs(
    points: &[[f32; 3]],
    sensor: Option<&Sensors>,
    p: &NormalParams,
) -> Result<()> {
    if p.k < 3 {
        return Err(PrepError::InvalidParam("normals need k >= 3".into()));
    }
    if let Some(r) = p.radius_m
        && !(r > 0.0 && r.is_finite())
    {
        return Err(PrepError::InvalidParam(format!(
            "normal radius must be positive, got {r}"
        )));
    }
    if points.len() < 3 {
        return Err(PrepError::TooFewPoints {
            got: points.len(),
            need: 3,
            what: "normal estimation",
        });
    }
    if let Some(s) = sensor
        && s.len() != points.len()
    {
        return Err(PrepError::LengthMismatch {
            what: "sensor positions",
            got: s.len(),
            expected: points.len(),
        });
    }
    check_finite(points)
}

/// [`estimate_normals`] with the tree over `points` already built and the inputs checked (the
/// k nearest neighbours on a grid, [`crate::grid_knn`]).
pub(crate) fn normals_in(
    points: &[[f32; 3]],
    tree: &Tree,
    sensor: Option<Sensors>,
    p: &NormalParams,
) -> Vec<[f32; 3]> {
    normals_with(points, tree, sensor, p, false)
}

/// The normals with the k nearest neighbours on the grid, or from the tree alone (`by_tree`).
fn normals_with(
    points: &[[f32; 3]],
    tree: &Tree,
    sensor: Option<Sensors>,
    p: &NormalParams,
    by_tree: bool,
) -> Vec<[f32; 3]> {
    let normal_of = |i: usize, nn: &[(usize, f32)]| -> [f32; 3] {
        let q = &points[i];
        let Some((mut n, _)) = pca_normal(points, nn.iter().map(|&(j, _)| j)) else {
            return [0.0, 0.0, 1.0];
        };
        let flip = match sensor {
            Some(s) => {
                let s = s.at(i, q);
                let to_sensor = Vector3::new(
                    f64::from(s[0] - q[0]),
                    f64::from(s[1] - q[1]),
                    f64::from(s[2] - q[2]),
                );
                n.dot(&to_sensor) < 0.0
            }
            None => n.z < 0.0,
        };
        if flip {
            n = -n;
        }
        [n.x as f32, n.y as f32, n.z as f32]
    };
    match p.radius_m {
        None if !by_tree => crate::grid_knn::map_knn(points, tree, p.k, normal_of),
        None => points
            .par_iter()
            .enumerate()
            .map(|(i, q)| normal_of(i, &tree.knn(q, p.k)))
            .collect(),
        Some(r) => points
            .par_iter()
            .enumerate()
            .map(|(i, q)| {
                let mut v = tree.within(q, r as f32);
                if v.len() > p.k {
                    v.select_nth_unstable_by(p.k, |a, b| a.1.total_cmp(&b.1));
                    v.truncate(p.k);
                }
                normal_of(i, &v)
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lts_core::rng::SplitMix64 as Rng;

    fn angle_deg(a: [f32; 3], b: [f64; 3]) -> f64 {
        let d = f64::from(a[0]) * b[0] + f64::from(a[1]) * b[1] + f64::from(a[2]) * b[2];
        d.clamp(-1.0, 1.0).acos().to_degrees()
    }

    #[test]
    fn sensors_by_scan_orient_as_positions_per_point() {
        // Two walls seen from either side by scans 0 and 1, and points of a scan 7 with no pose
        // (seen from 10 m above them): looked up by scan or given per point, the same normals.
        let mut rng = Rng::new(4);
        let mut pts = Vec::new();
        let mut scan = Vec::new();
        for s in 0..3u32 {
            for _ in 0..1500 {
                let (a, b) = (rng.range(0.0, 4.0) as f32, rng.range(0.0, 2.0) as f32);
                pts.push(match s {
                    0 => [a, 0.01 * b, b],
                    1 => [a, 5.0 + 0.01 * b, b],
                    _ => [a, 1.0 + b, 0.01 * a],
                });
                scan.push(if s == 2 { 7 } else { s });
            }
        }
        let positions = [[2.0f32, -3.0, 1.0], [2.0, 9.0, 1.0]];
        let by_scan = Sensors::PerScan {
            scan: &scan,
            positions: &positions,
        };
        let per_point = by_scan.per_point(&pts);
        assert_eq!(per_point[0], positions[0]);
        assert_eq!(
            per_point[4000],
            [pts[4000][0], pts[4000][1], pts[4000][2] + 10.0]
        );
        let p = NormalParams::default();
        let tree = Tree::new(&pts).unwrap();
        let a = normals_in(&pts, &tree, Some(by_scan), &p);
        let b = normals_in(&pts, &tree, Some(Sensors::PerPoint(&per_point)), &p);
        let bits =
            |v: &[[f32; 3]]| -> Vec<u32> { v.iter().flatten().map(|x| x.to_bits()).collect() };
        assert!(bits(&a) == bits(&b));
        // Each wall's normals face its own sensor, the unposed floor's face up.
        assert!(a[..1500].iter().all(|n| n[1] < -0.9));
        assert!(a[1500..3000].iter().all(|n| n[1] > 0.9));
        assert!(a[3000..].iter().all(|n| n[2] > 0.9));
    }

    #[test]
    fn the_grid_gives_the_normals_of_the_tree() {
        // A rough plane and a pole, at random (a regular pattern has neighbours at exactly the
        // same distance, where the two may choose differently): the normals from the grid's
        // neighbours are bit for bit those from the k-d tree's.
        let mut rng = Rng::new(9);
        let mut pts: Vec<[f32; 3]> = (0..5000)
            .map(|_| {
                let (x, y) = (rng.range(0.0, 8.0), rng.range(0.0, 6.0));
                [x as f32, y as f32, (0.02 * rng.range(-1.0, 1.0)) as f32]
            })
            .collect();
        pts.extend((0..800).map(|_| {
            let t = rng.range(0.0, std::f64::consts::TAU);
            [
                (4.0 + 0.1 * t.cos()) as f32,
                (3.0 + 0.1 * t.sin()) as f32,
                rng.range(0.0, 3.0) as f32,
            ]
        }));
        let p = NormalParams::default();
        let grid = estimate_normals(&pts, None, &p).unwrap();
        let tree = estimate_normals_by_tree(&pts, None, &p).unwrap();
        let bits =
            |v: &[[f32; 3]]| -> Vec<u32> { v.iter().flatten().map(|x| x.to_bits()).collect() };
        assert!(bits(&grid) == bits(&tree));
    }

    #[test]
    fn tilted_plane_normals_point_up() {
        let mut rng = Rng::new(3);
        // z = 0.3 x - 0.2 y: normal (-0.3, 0.2, 1) / |.|
        let pts: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                let (x, y) = (rng.range(-5.0, 5.0), rng.range(-5.0, 5.0));
                [x as f32, y as f32, (0.3 * x - 0.2 * y) as f32]
            })
            .collect();
        let n0 = (0.09f64 + 0.04 + 1.0).sqrt();
        let want = [-0.3 / n0, 0.2 / n0, 1.0 / n0];
        for p in [
            NormalParams::default(),
            NormalParams {
                k: 30,
                radius_m: Some(0.5),
            },
        ] {
            let n = estimate_normals(&pts, None, &p).unwrap();
            for v in &n {
                assert!(angle_deg(*v, want) < 0.5, "{v:?}");
            }
        }
    }

    #[test]
    fn sphere_normals_face_the_sensor_inside() {
        let mut rng = Rng::new(4);
        let r = 3.0;
        let pts: Vec<[f32; 3]> = (0..20000)
            .map(|_| {
                let (a, b, c): (f64, f64, f64) = (rng.normal(), rng.normal(), rng.normal());
                let l = (a * a + b * b + c * c).sqrt();
                [(r * a / l) as f32, (r * b / l) as f32, (r * c / l) as f32]
            })
            .collect();
        // sensor at the centre: normals point inward
        let sensor = vec![[0.0f32; 3]; pts.len()];
        let n = estimate_normals(&pts, Some(&sensor), &NormalParams::default()).unwrap();
        for (p, v) in pts.iter().zip(&n) {
            let inward = [
                -f64::from(p[0]) / r,
                -f64::from(p[1]) / r,
                -f64::from(p[2]) / r,
            ];
            assert!(angle_deg(*v, inward) < 5.0, "{p:?} {v:?}");
            let len = v.iter().map(|c| c * c).sum::<f32>().sqrt();
            assert!((len - 1.0).abs() < 1e-4);
        }
        // a sensor far outside: outward
        let sensor = vec![[0.0f32, 0.0, 100.0]; pts.len()];
        let n = estimate_normals(&pts, Some(&sensor), &NormalParams::default()).unwrap();
        let top = pts.iter().zip(&n).filter(|(p, _)| p[2] > 2.5);
        for (p, v) in top {
            let outward = [
                f64::from(p[0]) / r,
                f64::from(p[1]) / r,
                f64::from(p[2]) / r,
            ];
            assert!(angle_deg(*v, outward) < 5.0);
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(estimate_normals(&[[0.0; 3]; 2], None, &NormalParams::default()).is_err());
        let pts = vec![
            [0.0f32, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [f32::NAN, 0.0, 0.0],
        ];
        assert!(matches!(
            estimate_normals(&pts, None, &NormalParams::default()),
            Err(PrepError::NonFinite { index: 3 })
        ));
        let s = vec![[0.0f32; 3]; 2];
        assert!(estimate_normals(&pts[..3], Some(&s), &NormalParams::default()).is_err());
    }
}
