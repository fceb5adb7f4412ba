//! How finely a cloud samples its surfaces and how far it reaches: what the parameters that
//! depend on the data (the cloth of the ground filter, the outlier filter's neighbourhood, the
//! label's decay) are chosen from when the user leaves them unset.
//!
//! The spacing is the median distance from a point to its nearest other point, over an even
//! sample of the cloud (every `stride`-th point, at most [`SPACING_SAMPLE`] of them): a voxelised
//! map gives about 0.85 of its voxel (a 5 cm map 4.3 cm), a raw spinning-LiDAR session the
//! spacing along its rings where most of its points are.

use crate::kdtree::KdTree;
use crate::spatial::Aabb32;

/// Most points whose nearest neighbour is measured.
pub const SPACING_SAMPLE: usize = 20_000;

/// Density and extent of a cloud.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Density {
    /// Points of the cloud.
    pub points: u64,
    /// Median distance from a point to its nearest other point, metres (0 when most points have
    /// a duplicate).
    pub spacing_m: f64,
    /// Points whose nearest neighbour was measured.
    pub sampled: u64,
    /// Width and depth of the cloud's bounding box in plan (x, y), metres.
    pub extent_m: [f64; 2],
}

impl Density {
    /// Measures `points` (builds a k-d tree over them); `None` for fewer than two points or
    /// points the tree refuses.
    pub fn of(points: &[[f32; 3]]) -> Option<Self> {
        if points.len() < 2 {
            return None;
        }
        let tree = KdTree::<f32>::new(points).ok()?;
        Self::with_tree(points, &tree)
    }

    /// Measures `points` with a tree already built over exactly them; `None` for fewer than two.
    pub fn with_tree(points: &[[f32; 3]], tree: &KdTree<f32>) -> Option<Self> {
        if points.len() < 2 || tree.len() != points.len() {
            return None;
        }
        let stride = points.len().div_ceil(SPACING_SAMPLE);
        let mut nearest: Vec<f64> = points
            .iter()
            .step_by(stride)
            .map(|q| {
                // The two nearest: the point itself (or a duplicate of it) and the next.
                let nn = tree.knn(q, 2);
                nn.get(1).map_or(0.0, |&(_, d2)| f64::from(d2).sqrt())
            })
            .collect();
        let sampled = nearest.len();
        let mid = sampled / 2;
        let (_, median, _) = nearest.select_nth_unstable_by(mid, f64::total_cmp);
        let spacing_m = *median;
        let bbox = Aabb32::of(points.iter().copied());
        Some(Self {
            points: points.len() as u64,
            spacing_m,
            sampled: sampled as u64,
            extent_m: [
                f64::from(bbox.max[0] - bbox.min[0]),
                f64::from(bbox.max[1] - bbox.min[1]),
            ],
        })
    }

    /// Area of the bounding box in plan, square metres.
    pub fn plan_area_m2(&self) -> f64 {
        self.extent_m[0] * self.extent_m[1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    /// The spacing by brute force over the same sample.
    fn brute_spacing(points: &[[f32; 3]]) -> f64 {
        let stride = points.len().div_ceil(SPACING_SAMPLE);
        let mut d: Vec<f64> = (0..points.len())
            .step_by(stride)
            .map(|i| {
                let q = points[i];
                (0..points.len())
                    .filter(|&j| j != i)
                    .map(|j| f64::from(crate::spatial::dist2(points[j], q)).sqrt())
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    }

    #[test]
    fn spacing_matches_brute_force() {
        let mut rng = SplitMix64::new(7);
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                [
                    rng.range(0.0, 10.0) as f32,
                    rng.range(0.0, 4.0) as f32,
                    rng.range(0.0, 0.2) as f32,
                ]
            })
            .collect();
        let d = Density::of(&pts).unwrap();
        assert_eq!(d.points, 3000);
        assert_eq!(d.sampled, 3000);
        assert!((d.spacing_m - brute_spacing(&pts)).abs() < 1e-6, "{d:?}");
        assert!((d.extent_m[0] - 10.0).abs() < 0.05 && (d.extent_m[1] - 4.0).abs() < 0.05);
    }

    #[test]
    fn a_grid_has_its_pitch_and_large_clouds_are_sampled() {
        // A 5 cm grid on a 12 x 12 m plane: every point's nearest neighbour is 5 cm away.
        let pts: Vec<[f32; 3]> = (0..240 * 240)
            .map(|i| [(i % 240) as f32 * 0.05, (i / 240) as f32 * 0.05, 1.0])
            .collect();
        let d = Density::of(&pts).unwrap();
        assert!((d.spacing_m - 0.05).abs() < 1e-5, "{d:?}");
        assert!(
            d.sampled as usize <= SPACING_SAMPLE && d.sampled > 10_000,
            "{d:?}"
        );
        assert!((d.plan_area_m2() - 11.95 * 11.95).abs() < 0.01);
    }

    #[test]
    fn too_few_points_have_no_density() {
        assert!(Density::of(&[]).is_none());
        assert!(Density::of(&[[0.0; 3]]).is_none());
        let two = Density::of(&[[0.0; 3], [0.0, 0.0, 2.0]]).unwrap();
        assert!((two.spacing_m - 2.0).abs() < 1e-9);
    }
}
