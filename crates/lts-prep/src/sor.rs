//! Statistical outlier removal: a point is an outlier when its mean distance to its `k` nearest
//! neighbours exceeds the cloud's mean of that statistic by more than `n_sigma` standard
//! deviations.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::knn::Tree;
use crate::{PrepError, Result, check_finite};

/// Parameters of [`sor_outliers`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SorParams {
    /// Neighbours per point (the point itself not counted); unset, chosen from the points'
    /// spacing ([`crate::derived::sor_k_for`]).
    pub k: Option<usize>,
    /// Threshold in standard deviations above the mean.
    pub n_sigma: f64,
}

impl Default for SorParams {
    fn default() -> Self {
        Self {
            k: None,
            n_sigma: 2.0,
        }
    }
}

/// Mean distance from every point to its `k` nearest neighbours (itself excluded), in parallel.
pub fn mean_knn_distances(points: &[[f32; 3]], k: usize) -> Result<Vec<f64>> {
    if k == 0 {
        return Err(PrepError::InvalidParam("SOR k must be at least 1".into()));
    }
    if points.len() <= k {
        return Err(PrepError::TooFewPoints {
            got: points.len(),
            need: k + 1,
            what: "statistical outlier removal",
        });
    }
    check_finite(points)?;
    let tree = Tree::new(points)?;
    Ok(crate::grid_knn::map_knn(points, &tree, k + 1, |i, nn| {
        // drop the point itself (or one duplicate of it: same distance 0 either way)
        let mut sum = 0.0;
        let mut n = 0usize;
        let mut skipped = false;
        for &(j, d2) in nn {
            if !skipped && (j == i) {
                skipped = true;
                continue;
            }
            if n == k {
                break;
            }
            sum += f64::from(d2).sqrt();
            n += 1;
        }
        if n == 0 { 0.0 } else { sum / n as f64 }
    }))
}

/// Flags outliers (true = outlier). Needs more than `k` points.
pub fn sor_outliers(points: &[[f32; 3]], p: &SorParams) -> Result<Vec<bool>> {
    if !(p.n_sigma.is_finite()) {
        return Err(PrepError::InvalidParam("SOR n_sigma must be finite".into()));
    }
    let k = p.k.unwrap_or_else(|| {
        crate::derived::sor_k_for(lts_core::density::Density::of(points).as_ref())
    });
    let d = mean_knn_distances(points, k)?;
    let n = d.len() as f64;
    let mean = d.par_iter().sum::<f64>() / n;
    let var = d.par_iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    let limit = mean + p.n_sigma * var.sqrt();
    tracing::debug!(mean, std = var.sqrt(), limit, "statistical outlier removal");
    Ok(d.par_iter().map(|&v| v > limit).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lts_core::rng::SplitMix64 as Rng;

    #[test]
    fn isolated_points_are_flagged() {
        let mut rng = Rng::new(1);
        let mut pts: Vec<[f32; 3]> = (0..5000)
            .map(|_| {
                [
                    rng.range(0.0, 10.0) as f32,
                    rng.range(0.0, 10.0) as f32,
                    0.0,
                ]
            })
            .collect();
        let far = [[5.0, 5.0, 3.0], [20.0, 20.0, 0.0], [-8.0, 3.0, 1.0]];
        pts.extend(far);
        let out = sor_outliers(&pts, &SorParams::default()).unwrap();
        assert!(out[5000..].iter().all(|&o| o));
        let flagged = out[..5000].iter().filter(|&&o| o).count();
        assert!(flagged < 100, "{flagged} plane points flagged");
    }

    #[test]
    fn mean_knn_matches_brute_force() {
        let mut rng = Rng::new(2);
        let pts: Vec<[f32; 3]> = (0..300)
            .map(|_| {
                [
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(-1.0, 1.0) as f32,
                ]
            })
            .collect();
        let k = 7;
        let got = mean_knn_distances(&pts, k).unwrap();
        for (i, p) in pts.iter().enumerate() {
            let mut d: Vec<f64> = pts
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, q)| ((0..3).map(|a| f64::from(p[a] - q[a]).powi(2)).sum::<f64>()).sqrt())
                .collect();
            d.sort_by(f64::total_cmp);
            let want = d[..k].iter().sum::<f64>() / k as f64;
            assert!((got[i] - want).abs() < 1e-5, "{i}: {} vs {want}", got[i]);
        }
        // the threshold statistics, by hand
        let mean = got.iter().sum::<f64>() / got.len() as f64;
        let std = (got.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / got.len() as f64).sqrt();
        let flags = sor_outliers(
            &pts,
            &SorParams {
                k: Some(k),
                n_sigma: 1.0,
            },
        )
        .unwrap();
        for (f, v) in flags.iter().zip(&got) {
            assert_eq!(*f, *v > mean + std);
        }
    }

    #[test]
    fn too_few_points_is_an_error() {
        let pts = vec![[0.0f32; 3]; 5];
        assert!(matches!(
            sor_outliers(&pts, &SorParams::default()),
            Err(PrepError::TooFewPoints { .. })
        ));
        assert!(sor_outliers(&[], &SorParams::default()).is_err());
    }
}
