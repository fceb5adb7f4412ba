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
    let cov = covariance(points, idx)?;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let n = eig.eigenvectors.column(order[0]).into_owned();
    let norm = n.norm();
    if !(norm > 0.0) || !norm.is_finite() {
        return None;
    }
    let sum = eig.eigenvalues.sum();
    let variation = if sum > 0.0 {
        eig.eigenvalues[order[0]].max(0.0) / sum
    } else {
        0.0
    };
    Some((n / norm, variation))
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

/// Unit normals, one per point. Oriented toward `sensor[i]` (the sensor position when point `i`
/// was measured) when given, else with a non-negative z (upwards). A point whose neighbourhood is
/// degenerate (fewer than 3 neighbours, all collinear) gets +z.
pub fn estimate_normals(
    points: &[[f32; 3]],
    sensor: Option<&[[f32; 3]]>,
    p: &NormalParams,
) -> Result<Vec<[f32; 3]>> {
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
    check_finite(points)?;
    let tree = Tree::new(points)?;
    Ok(points
        .par_iter()
        .enumerate()
        .map(|(i, q)| {
            let nn = match p.radius_m {
                Some(r) => {
                    let mut v = tree.within(q, r as f32);
                    if v.len() > p.k {
                        v.select_nth_unstable_by(p.k, |a, b| a.1.total_cmp(&b.1));
                        v.truncate(p.k);
                    }
                    v
                }
                None => tree.knn(q, p.k),
            };
            let Some((mut n, _)) = pca_normal(points, nn.iter().map(|&(j, _)| j)) else {
                return [0.0, 0.0, 1.0];
            };
            let flip = match sensor {
                Some(s) => {
                    let to_sensor = Vector3::new(
                        f64::from(s[i][0] - q[0]),
                        f64::from(s[i][1] - q[1]),
                        f64::from(s[i][2] - q[2]),
                    );
                    n.dot(&to_sensor) < 0.0
                }
                None => n.z < 0.0,
            };
            if flip {
                n = -n;
            }
            [n.x as f32, n.y as f32, n.z as f32]
        })
        .collect())
}
