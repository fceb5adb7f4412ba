//! Frames whose z is not up: the ground's vertical found from the points, and the rotation
//! that levels a cloud on it.
//!
//! CSF drapes a cloth from above along the frame's z, the upright-surface check compares
//! normals with z, and the global search turns sessions about z: all three assume a frame
//! whose z is the vertical, as a GNSS or IMU-aligned SLAM gives. A LiDAR-only odometry run
//! (its map in the first scan's frame) or a handheld recording without gravity gives a frame
//! tilted by the sensor's mounting or by how it was held. [`ground_up`] finds the ground's
//! normal as the densest direction of the planar patches' normals within
//! [`LevelParams::max_tilt_deg`] of z (the ground is the largest surface a LiDAR sees); prep and
//! registration then work on the cloud turned by [`Level::levelling`], and give their results
//! back in the session's own frame.

use lts_core::Pose;
use nalgebra::{Unit, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::knn::Tree;
use crate::normals::pca_shape;

/// Parameters of the levelling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LevelParams {
    /// A session whose ground is tilted more than this from its frame's z is levelled
    /// (degrees); a frame within it is taken as it is.
    pub min_tilt_deg: f64,
    /// The ground's normal is looked for within this angle of the frame's z or -z (degrees,
    /// below 90); 0 turns the levelling off. A frame tilted further is not levelled.
    pub max_tilt_deg: f64,
}

impl Default for LevelParams {
    fn default() -> Self {
        Self {
            min_tilt_deg: 5.0,
            max_tilt_deg: 45.0,
        }
    }
}

impl LevelParams {
    /// Whether a ground tilted `tilt_deg` from z is levelled: more than
    /// [`LevelParams::min_tilt_deg`].
    pub fn levels(&self, tilt_deg: f64) -> bool {
        tilt_deg > self.min_tilt_deg
    }

    /// Whether these are the defaults (which a configuration does not spell out).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// The ground's vertical in a cloud's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Level {
    /// The ground's unit normal, pointing up (towards the side most points lie on).
    pub up: [f64; 3],
    /// Its angle to the frame's z, degrees.
    pub tilt_deg: f64,
    /// The share of the sample's planar patches whose normals lie within
    /// [`CLUSTER_DEG`] of `up` (0 to 1).
    pub support: f64,
}

impl Level {
    /// The smallest rotation that turns `up` onto z ([`lts_core::pose::levelling`]).
    pub fn levelling(&self) -> Pose {
        lts_core::pose::levelling(self.up)
    }
}

/// The angle of the unit vector `up` to z, degrees.
pub fn tilt_deg_of(up: [f64; 3]) -> f64 {
    up[2].clamp(-1.0, 1.0).acos().to_degrees()
}

/// [`ground_up`] when the ground is tilted more than `p.min_tilt_deg` from z: the frames that
/// prep and registration level.
pub fn tilted(points: &[[f32; 3]], p: &LevelParams) -> Option<Level> {
    ground_up(points, p).filter(|l| p.levels(l.tilt_deg))
}

/// Points sampled from the cloud for [`ground_up`], at most.
pub const SAMPLE_POINTS: usize = 100_000;
/// Neighbours of a sample point's patch.
const PATCH_K: usize = 12;
/// A patch is planar when its surface variation is below this.
const PLANAR_VARIATION: f64 = 0.02;
/// A planar patch must be as wide as this share of its length (its middle eigenvalue against its
/// largest): the neighbours of a point of a single scan often lie along one ring, a line whose
/// smallest direction is any across it, z for a ring running level at whatever height (the
/// sensor's horizontal beam along a wall), which is no ground.
const MIN_WIDTH: f64 = 0.2;
/// The width of the direction histogram's cells, in the normals' x and y.
const CELL: f64 = 0.035;
/// Normals within this angle of the ground's are its cluster (degrees).
pub const CLUSTER_DEG: f64 = 6.0;
/// The least share of the planar patches the ground's cluster must hold to be trusted.
const MIN_SUPPORT: f64 = 0.1;

/// The ground's vertical in `points`' frame: the densest direction among the normals of the
/// planar patches of an even sample of the cloud, looked for within `p.max_tilt_deg` of z, and
/// refined as the mean of the normals near it; pointing to z's side of the ground, unless most
/// points lie on the other side and the heights reach farther that way too (a frame upside
/// down). `None` for too few points, no planar patches, or no direction that holds a
/// tenth of them (no ground to speak of), or when `p.max_tilt_deg` is 0.
pub fn ground_up(points: &[[f32; 3]], p: &LevelParams) -> Option<Level> {
    if !(p.max_tilt_deg > 0.0 && p.max_tilt_deg < 90.0) || points.len() <= PATCH_K {
        return None;
    }
    let stride = points.len().div_ceil(SAMPLE_POINTS);
    let sample: Vec<[f32; 3]> = points.iter().step_by(stride).copied().collect();
    if sample.len() <= PATCH_K {
        return None;
    }
    let tree = Tree::new(&sample).ok()?;
    let min_z = (p.max_tilt_deg + CLUSTER_DEG).min(89.0).to_radians().cos();
    // The unit normal of each sample point's patch where it is planar, turned into the upper
    // half (the search stays within max_tilt_deg of z, where that fold is continuous).
    let patch: Vec<Option<Vector3<f64>>> = sample
        .par_iter()
        .map(|q| {
            let nn = tree.knn(q, PATCH_K);
            let n = planar_normal(&sample, nn.iter().map(|&(j, _)| j))?;
            Some(if n.z < 0.0 { -n } else { n })
        })
        .collect();
    drop(tree);
    let normals: Vec<Vector3<f64>> = patch
        .iter()
        .flatten()
        .filter(|n| n.z >= min_z)
        .copied()
        .collect();
    if normals.is_empty() {
        return None;
    }
    let seed = densest_direction(&normals, p.max_tilt_deg.to_radians().sin())?;
    // Refine: the mean of the normals near the seed, twice, the second time closer.
    let mut up = seed;
    for deg in [2.0 * CLUSTER_DEG, CLUSTER_DEG] {
        let cos = f64::to_radians(deg).cos();
        let sum: Vector3<f64> = normals.iter().filter(|n| n.dot(&up) >= cos).sum();
        up = Unit::try_new(sum, 1e-12)?.into_inner();
    }
    let cos = CLUSTER_DEG.to_radians().cos();
    let near = |n: &Vector3<f64>| n.dot(&up) >= cos;
    let support = normals.iter().filter(|n| near(n)).count() as f64 / normals.len() as f64;
    if support < MIN_SUPPORT {
        return None;
    }
    // Up is the side of the ground's plane that most points lie on (the ground is under what
    // stands on it): heights along `up` (the side nearer z) against the median of the ground's
    // patches.
    let ground_h = {
        let mut h: Vec<f64> = sample
            .iter()
            .zip(&patch)
            .filter(|(_, n)| n.as_ref().is_some_and(near))
            .map(|(q, _)| height(q, &up))
            .collect();
        let mid = h.len() / 2;
        *h.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let (above, below) = sample.iter().fold((0usize, 0usize), |(a, b), q| {
        let d = height(q, &up) - ground_h;
        (a + usize::from(d > 0.5), b + usize::from(d < -0.5))
    });
    // And the heights reach farther up from their median than down (buildings and trees above
    // the ground, nothing far below it). The frame's own side of the plane (the one nearer z)
    // is kept unless both say otherwise: the patches the ground's height comes from can be
    // something else, where a single scan's ground shows as rings too thin to be patches.
    let heights_reach_down = {
        let mut h: Vec<f64> = sample.iter().map(|q| height(q, &up)).collect();
        let mut at = |share: f64| {
            let k = ((h.len() - 1) as f64 * share).round() as usize;
            *h.select_nth_unstable_by(k, f64::total_cmp).1
        };
        let (low, mid, high) = (at(0.05), at(0.5), at(0.95));
        mid - low > high - mid
    };
    if below > above && heights_reach_down {
        up = -up;
    }
    let up = [up.x, up.y, up.z];
    Some(Level {
        up,
        tilt_deg: tilt_deg_of(up),
        support,
    })
}

/// The unit normal of the patch of `points` at `idx` when it is planar (surface variation below
/// [`PLANAR_VARIATION`]) and two-dimensional (at least [`MIN_WIDTH`] as wide as long).
fn planar_normal(
    points: &[[f32; 3]],
    idx: impl Iterator<Item = usize> + Clone,
) -> Option<Vector3<f64>> {
    let (n, variation, [_, l1, l2]) = pca_shape(points, idx)?;
    (l2 > 0.0 && variation < PLANAR_VARIATION && l1 >= MIN_WIDTH * l2).then_some(n)
}

fn height(q: &[f32; 3], up: &Vector3<f64>) -> f64 {
    up.dot(&Vector3::new(
        f64::from(q[0]),
        f64::from(q[1]),
        f64::from(q[2]),
    ))
}

/// The direction of the densest cell of a histogram of the normals' x and y (cells [`CELL`]
/// wide, summed over 3 x 3 cells) within `reach` of the origin: the mean of the normals there.
fn densest_direction(normals: &[Vector3<f64>], reach: f64) -> Option<Vector3<f64>> {
    let half = (reach / CELL).ceil() as i64 + 2;
    let w = (2 * half + 1) as usize;
    let cell = |v: f64| ((v / CELL).round() as i64 + half).clamp(0, 2 * half) as usize;
    let mut counts = vec![0u32; w * w];
    for n in normals {
        counts[cell(n.y) * w + cell(n.x)] += 1;
    }
    let mut best = (0u32, 0usize, 0usize);
    for y in 1..w - 1 {
        for x in 1..w - 1 {
            let (cx, cy) = (
                (x as i64 - half) as f64 * CELL,
                (y as i64 - half) as f64 * CELL,
            );
            if cx.hypot(cy) > reach {
                continue;
            }
            let sum: u32 = (y - 1..=y + 1)
                .flat_map(|yy| (x - 1..=x + 1).map(move |xx| (yy, xx)))
                .map(|(yy, xx)| counts[yy * w + xx])
                .sum();
            if sum > best.0 {
                best = (sum, x, y);
            }
        }
    }
    if best.0 == 0 {
        return None;
    }
    let (bx, by) = (best.1, best.2);
    let sum: Vector3<f64> = normals
        .iter()
        .filter(|n| cell(n.x).abs_diff(bx) <= 1 && cell(n.y).abs_diff(by) <= 1)
        .sum();
    Unit::try_new(sum, 1e-12).map(Unit::into_inner)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lts_core::pose::transform_points;
    use nalgebra::UnitQuaternion;

    /// `points` turned by `q` about the origin.
    fn rotate(points: &[[f32; 3]], q: &UnitQuaternion<f64>) -> Vec<[f32; 3]> {
        transform_points(&Pose::from_parts(Default::default(), *q), points)
    }

    #[test]
    fn level_lines_are_no_ground() {
        // A ground plane at z = 0 under three times as many points on level lines at z = 1 (the
        // rings of a single scan along walls): the lines' smallest direction is z, but they are
        // no surface, and up stays up.
        let mut rng = lts_core::rng::SplitMix64::new_mixed(4);
        let mut pts = Vec::new();
        for i in 0..100 {
            for j in 0..100 {
                pts.push([i as f32 * 0.2, j as f32 * 0.2, rng.range_f32(-0.003, 0.003)]);
            }
        }
        for line in 0..40 {
            for i in 0..750 {
                let y = line as f32 * 0.5 + rng.range_f32(-0.001, 0.001);
                pts.push([i as f32 * 0.027, y, 1.0]);
            }
        }
        let level = ground_up(&pts, &LevelParams::default()).expect("the ground is found");
        assert!(level.up[2] > 0.999, "{level:?}");
        assert!(level.tilt_deg < 0.5, "{level:?}");
    }

    /// A street: ground 60 x 40 m, facades along both sides, boxes standing on the ground,
    /// in a z-up frame.
    fn street() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        let mut rng = lts_core::rng::SplitMix64::new_mixed(1);
        let mut jitter = || rng.range_f32(-0.005, 0.005);
        for i in 0..300 {
            for j in 0..200 {
                pts.push([i as f32 * 0.2, j as f32 * 0.2, jitter()]);
            }
        }
        for i in 0..300 {
            for h in 1..60 {
                pts.push([i as f32 * 0.2, jitter(), h as f32 * 0.2]);
                pts.push([i as f32 * 0.2, 40.0 + jitter(), h as f32 * 0.2]);
            }
        }
        for b in 0..8 {
            let (x0, y0) = (5.0 + b as f32 * 6.0, 15.0);
            for i in 0..20 {
                for j in 0..10 {
                    pts.push([x0 + i as f32 * 0.2, y0 + j as f32 * 0.2, 1.5 + jitter()]);
                }
            }
        }
        pts
    }

    fn angle_deg(a: [f64; 3], b: Vector3<f64>) -> f64 {
        Vector3::new(a[0], a[1], a[2]).angle(&b).to_degrees()
    }

    #[test]
    fn an_upright_frame_has_no_tilt() {
        let l = ground_up(&street(), &LevelParams::default()).unwrap();
        assert!(l.tilt_deg < 0.1, "{l:?}");
        assert!(l.support > 0.5, "{l:?}");
        assert!(l.levelling().rotation.angle() < 0.002);
    }

    #[test]
    fn a_tilted_frame_gives_the_ground_s_normal_and_its_levelling() {
        let pts = street();
        for (axis, deg) in [
            (Vector3::x(), 15.0),
            (Vector3::new(1.0, 1.0, 0.0), 30.0),
            (Vector3::new(-0.3, 1.0, 0.0), 40.0),
        ] {
            // The frame's points are the upright ones turned: its up is the turned z.
            let tilt =
                UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), f64::to_radians(deg));
            let tilted = rotate(&pts, &tilt);
            let l = ground_up(&tilted, &LevelParams::default()).unwrap();
            let truth = tilt * Vector3::z();
            assert!(
                angle_deg(l.up, truth) < 0.05,
                "{deg}: {l:?} against {truth:?}"
            );
            assert!((l.tilt_deg - deg).abs() < 0.05, "{deg}: {l:?}");
            // Levelled, the ground lies flat again.
            let level = transform_points(&l.levelling(), &tilted);
            let ground_z: Vec<f32> = level[..60_000].iter().map(|q| q[2]).collect();
            let (lo, hi) = ground_z
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &z| (a.min(z), b.max(z)));
            assert!(hi - lo < 0.1, "{deg}: the levelled ground spans {lo}..{hi}");
        }
    }

    #[test]
    fn the_ground_is_told_from_the_facades_and_looked_for_only_near_z() {
        // Turned 60 degrees about x, the ground's normal is 60 degrees from z and the facades'
        // 30: with the search widened to 70 degrees both are in reach, and the ground, which
        // holds more of the planar patches, is found.
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 60f64.to_radians());
        let tilted = rotate(&street(), &tilt);
        let wide = LevelParams {
            max_tilt_deg: 70.0,
            ..LevelParams::default()
        };
        let l = ground_up(&tilted, &wide).unwrap();
        assert!(angle_deg(l.up, tilt * Vector3::z()) < 0.05, "{l:?}");
        let off = LevelParams {
            max_tilt_deg: 0.0,
            ..LevelParams::default()
        };
        assert!(ground_up(&tilted, &off).is_none());
    }

    #[test]
    fn up_points_to_the_side_things_stand_on() {
        // Upside down by 170 degrees about x, then searched: the ground's normal found near
        // z is the downward one flipped; what stands on the ground says which side is up.
        let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 170f64.to_radians());
        let l = ground_up(&rotate(&street(), &flip), &LevelParams::default()).unwrap();
        assert!(angle_deg(l.up, flip * Vector3::z()) < 0.05, "{l:?}");
        assert!((l.tilt_deg - 170.0).abs() < 0.05, "{l:?}");
    }

    #[test]
    fn too_few_or_unplanar_points_give_nothing() {
        assert!(ground_up(&[[0.0; 3]; 5], &LevelParams::default()).is_none());
        // A ball: its patches are planar, but no direction holds a tenth of them.
        let ball: Vec<[f32; 3]> = (0..20_000)
            .map(|i| {
                let t = i as f32 * 2.399_963;
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / 20_000.0;
                let r = (1.0 - z * z).sqrt();
                [r * t.cos(), r * t.sin(), z]
            })
            .collect();
        assert!(ground_up(&ball, &LevelParams::default()).is_none());
    }
}
