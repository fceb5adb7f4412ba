//! The ground flag lts uses: the Cloth Simulation Filter, then an upright-surface check.
//!
//! CSF calls ground every point within its class threshold of the cloth, which includes the
//! lowest half metre of walls, fences, wheels and legs. Those stand upright: a point stays ground
//! only if its normal is within `acos(min_normal_z)` of vertical.

use serde::{Deserialize, Serialize};

use crate::Result;
use crate::csf::{CsfParams, csf_ground};
use crate::knn::Tree;
use crate::normals::{NormalParams, Sensors, check_normal_inputs, normals_in};

/// Parameters of [`ground_filter`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GroundParams {
    /// The cloth.
    pub csf: CsfParams,
    /// Smallest |n_z| of a ground point; 0 keeps CSF's answer as it is.
    pub min_normal_z: f32,
}

impl Default for GroundParams {
    fn default() -> Self {
        Self {
            csf: CsfParams::default(),
            min_normal_z: 0.5,
        }
    }
}

/// Keeps `ground[i]` only where `normals[i]` is close enough to vertical.
pub fn refine_by_normals(ground: &mut [bool], normals: &[[f32; 3]], min_normal_z: f32) {
    if min_normal_z <= 0.0 {
        return;
    }
    for (g, n) in ground.iter_mut().zip(normals) {
        *g = *g && n[2].abs() >= min_normal_z;
    }
}

/// Ground flags and the normals computed for them (oriented towards `sensor` when given).
pub fn ground_filter(
    points: &[[f32; 3]],
    sensor: Option<&[[f32; 3]]>,
    p: &GroundParams,
    normals: &NormalParams,
) -> Result<(Vec<bool>, Vec<[f32; 3]>)> {
    if points.len() <= normals.k {
        let ground = csf_ground(points, &p.csf)?;
        return Ok((ground, vec![[0.0, 0.0, 1.0]; points.len()]));
    }
    crate::check_finite(points)?;
    let tree = Tree::new(points)?;
    ground_filter_in(points, tree, sensor.map(Sensors::PerPoint), p, normals)
}

/// [`ground_filter`] with the k-d tree over `points` already built (prep builds it once, for
/// the density and the normals); `points` must hold more than `normals.k` points. The normals
/// come first and the tree is dropped before the cloth is hung, so that the two are never in
/// memory together (the flags are the same in either order).
pub(crate) fn ground_filter_in(
    points: &[[f32; 3]],
    tree: Tree,
    sensor: Option<Sensors>,
    p: &GroundParams,
    normals: &NormalParams,
) -> Result<(Vec<bool>, Vec<[f32; 3]>)> {
    let start = std::time::Instant::now();
    debug_assert!(points.len() > normals.k);
    check_normal_inputs(points, sensor.as_ref(), normals)?;
    let n = normals_in(points, &tree, sensor, normals);
    drop(tree);
    let normals_s = start.elapsed().as_secs_f64();
    let mut ground = csf_ground(points, &p.csf)?;
    tracing::debug!(
        points = points.len(),
        normals_s,
        csf_s = start.elapsed().as_secs_f64() - normals_s,
        "ground filter"
    );
    refine_by_normals(&mut ground, &n, p.min_normal_z);
    Ok((ground, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upright_points_leave_the_ground() {
        let mut g = vec![true, true, false];
        refine_by_normals(
            &mut g,
            &[[0.0, 0.0, 1.0], [1.0, 0.0, 0.1], [0.0, 0.0, 1.0]],
            0.5,
        );
        assert_eq!(g, vec![true, false, false]);
        let mut g2 = vec![true];
        refine_by_normals(&mut g2, &[[1.0, 0.0, 0.0]], 0.0);
        assert_eq!(g2, vec![true]);
    }

    #[test]
    fn a_wall_foot_on_flat_ground_is_not_ground() {
        // Ground grid plus a wall x = 5 from z = 0 to 3.
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push([i as f32 * 0.25, j as f32 * 0.25, 0.0]);
            }
        }
        for j in 0..40 {
            for k in 1..12 {
                pts.push([5.0, j as f32 * 0.25, k as f32 * 0.25]);
            }
        }
        let (g, _) = ground_filter(
            &pts,
            None,
            &GroundParams::default(),
            &NormalParams::default(),
        )
        .unwrap();
        let wall_low: Vec<bool> = pts
            .iter()
            .zip(&g)
            .filter(|(p, _)| p[0] == 5.0 && p[2] > 0.0 && p[2] <= 0.5)
            .map(|(_, g)| *g)
            .collect();
        assert!(!wall_low.is_empty());
        let wrongly = wall_low.iter().filter(|g| **g).count();
        assert!(
            wrongly * 10 <= wall_low.len(),
            "{wrongly} of {} low wall points called ground",
            wall_low.len()
        );
        let ground_ok = pts
            .iter()
            .zip(&g)
            .filter(|(p, g)| p[2] == 0.0 && **g)
            .count();
        assert!(ground_ok as f64 >= 0.95 * 1600.0, "{ground_ok}");
    }
}
