//! Rigid transforms and trajectories.
//!
//! A [`Pose`] is an `Isometry3<f64>` named by the frames it maps between, read right to left:
//! `world_from_sensor * p_sensor = p_world`. A [`PoseTrack`] is a time-ordered trajectory that
//! answers "where was the sensor at time t", interpolating between the two poses that bracket t.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform in double precision.
pub type Pose = Isometry3<f64>;

/// A pose at a time, in nanoseconds since the Unix epoch (or since the start of a recording).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    /// Time of the pose.
    pub stamp_ns: i64,
    /// The transform, from the moving frame to the fixed frame.
    pub pose: Pose,
}

/// Builds a pose from a translation and a quaternion given as (x, y, z, w).
///
/// The quaternion is normalised; `None` when it has (almost) zero norm or is not finite.
pub fn pose_from_parts(t: [f64; 3], q_xyzw: [f64; 4]) -> Option<Pose> {
    let [x, y, z, w] = q_xyzw;
    let q = nalgebra::Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !n.is_finite() || n < 1e-9 || !t.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// Builds a pose from the 12 numbers of a KITTI pose line (3x4 row-major `[R | t]`).
///
/// The rotation part is orthonormalised (KITTI files carry rounding); `None` when it is not close
/// to a rotation.
pub fn pose_from_3x4(m: &[f64; 12]) -> Option<Pose> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    // Every entry of R^T R - I and the determinant's distance from 1 within 0.05: a determinant
    // of 1 alone lets shears through, and values whose products overflow make a NaN that passes
    // a `> 0.05` test.
    let near = |v: f64| v.abs() <= 0.05;
    let gram = r.transpose() * r - Matrix3::identity();
    if !(gram.iter().all(|v| near(*v)) && near(r.determinant() - 1.0)) {
        return None;
    }
    let rot = Rotation3::from_matrix_eps(&r, 1e-12, 100, Rotation3::identity());
    Some(Isometry3::from_parts(
        Translation3::new(m[3], m[7], m[11]),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// The 12 numbers of a pose as a KITTI line (3x4 row-major).
pub fn pose_to_3x4(p: &Pose) -> [f64; 12] {
    let m: Matrix4<f64> = p.to_homogeneous();
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        m[(0, 3)],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
        m[(1, 3)],
        m[(2, 0)],
        m[(2, 1)],
        m[(2, 2)],
        m[(2, 3)],
    ]
}

/// `points` moved by `pose` (in f64, stored back as f32).
pub fn transform_points(pose: &Pose, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| {
            let q = pose * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect()
}

/// The pose that levels a frame whose ground's unit vertical is `up`: the smallest rotation
/// turning `up` onto z, about the frame's origin (for an `up` of exactly -z, half a turn about
/// x). `levelled_from_frame * p_frame = p_levelled`.
pub fn levelling(up: [f64; 3]) -> Pose {
    let up = Vector3::new(up[0], up[1], up[2]);
    let turn = UnitQuaternion::rotation_between(&up, &Vector3::z()).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    Pose::from_parts(Translation3::identity(), turn)
}

/// Interpolates between two poses: linear in translation, spherical in rotation; `s` in [0, 1].
pub fn interpolate(a: &Pose, b: &Pose, s: f64) -> Pose {
    let t: Vector3<f64> = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a
        .rotation
        .try_slerp(&b.rotation, s, 1e-12)
        .unwrap_or(if s < 0.5 { a.rotation } else { b.rotation });
    Isometry3::from_parts(Translation3::from(t), r)
}

/// How a pose was found for a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseMatch {
    /// Two poses bracket the time; the pose is interpolated between them.
    Interpolated(Pose),
    /// The time is outside the trajectory (or equal to one pose); the nearest pose within the
    /// tolerance is used.
    Nearest(Pose),
}

impl PoseMatch {
    /// The pose, however it was found.
    pub fn pose(&self) -> Pose {
        match self {
            PoseMatch::Interpolated(p) | PoseMatch::Nearest(p) => *p,
        }
    }
}

/// A trajectory: poses sorted by time.
#[derive(Debug, Clone, Default)]
pub struct PoseTrack {
    poses: Vec<StampedPose>,
}

impl PoseTrack {
    /// Sorts the poses by time; of poses with the same time, the last one given is kept.
    pub fn new(mut poses: Vec<StampedPose>) -> Self {
        poses.sort_by_key(|p| p.stamp_ns);
        let mut out: Vec<StampedPose> = Vec::with_capacity(poses.len());
        for p in poses {
            match out.last_mut() {
                Some(last) if last.stamp_ns == p.stamp_ns => *last = p,
                _ => out.push(p),
            }
        }
        Self { poses: out }
    }

    /// The poses in time order.
    pub fn poses(&self) -> &[StampedPose] {
        &self.poses
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True when the track holds no pose.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// The pose at `stamp_ns`.
    ///
    /// When two poses bracket the time and are at most `max_gap_ns` apart, the pose is
    /// interpolated; otherwise the nearest pose is used if it is at most `tolerance_ns` away.
    /// `None` when neither holds (the caller reports the cloud as having no usable pose).
    pub fn at(&self, stamp_ns: i64, tolerance_ns: i64, max_gap_ns: i64) -> Option<PoseMatch> {
        let i = self.poses.partition_point(|p| p.stamp_ns < stamp_ns);
        if let Some(p) = self.poses.get(i)
            && p.stamp_ns == stamp_ns
        {
            return Some(PoseMatch::Nearest(p.pose));
        }
        if i > 0 && i < self.poses.len() {
            let (a, b) = (&self.poses[i - 1], &self.poses[i]);
            let gap = b.stamp_ns - a.stamp_ns;
            if gap <= max_gap_ns {
                let s = (stamp_ns - a.stamp_ns) as f64 / gap as f64;
                return Some(PoseMatch::Interpolated(interpolate(&a.pose, &b.pose, s)));
            }
        }
        let before = i.checked_sub(1).and_then(|j| self.poses.get(j));
        let after = self.poses.get(i);
        let nearest = match (before, after) {
            (Some(a), Some(b)) => {
                if stamp_ns - a.stamp_ns <= b.stamp_ns - stamp_ns {
                    a
                } else {
                    b
                }
            }
            (Some(a), None) => a,
            (None, Some(b)) => b,
            (None, None) => return None,
        };
        ((nearest.stamp_ns - stamp_ns).abs() <= tolerance_ns)
            .then_some(PoseMatch::Nearest(nearest.pose))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaw(t: [f64; 3], deg: f64) -> Pose {
        Isometry3::new(Vector3::from(t), Vector3::z() * deg.to_radians())
    }

    #[test]
    fn kitti_round_trip() {
        let p = yaw([1.0, -2.0, 3.5], 33.0);
        let q = pose_from_3x4(&pose_to_3x4(&p)).unwrap();
        assert!((p.to_homogeneous() - q.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn rejects_non_rotation() {
        let mut m = pose_to_3x4(&Pose::identity());
        m[0] = 3.0;
        assert!(pose_from_3x4(&m).is_none());
        assert!(pose_from_parts([0.0; 3], [0.0; 4]).is_none());
        // A shear with determinant 1, and entries whose products overflow (determinant NaN).
        let shear = [
            1.0, 1000.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        assert!(pose_from_3x4(&shear).is_none());
        let huge = [
            1e200, 1e200, 0.0, 0.0, 1e200, 1e200, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        assert!(pose_from_3x4(&huge).is_none());
    }

    #[test]
    fn interpolates_between_bracketing_poses() {
        let track = PoseTrack::new(vec![
            StampedPose {
                stamp_ns: 100,
                pose: yaw([10.0, 0.0, 0.0], 10.0),
            },
            StampedPose {
                stamp_ns: 0,
                pose: yaw([0.0, 0.0, 0.0], 0.0),
            },
        ]);
        let m = track.at(25, 0, 1000).unwrap();
        assert!(matches!(m, PoseMatch::Interpolated(_)));
        let p = m.pose();
        assert!((p.translation.x - 2.5).abs() < 1e-12);
        assert!((p.rotation.angle() - 2.5f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn nearest_within_tolerance_outside_the_track() {
        let track = PoseTrack::new(vec![StampedPose {
            stamp_ns: 100,
            pose: yaw([1.0, 0.0, 0.0], 0.0),
        }]);
        assert!(matches!(
            track.at(150, 50, 1000),
            Some(PoseMatch::Nearest(_))
        ));
        assert!(track.at(151, 50, 1000).is_none());
        assert!(PoseTrack::default().at(0, 1000, 1000).is_none());
    }

    #[test]
    fn large_gap_is_not_interpolated() {
        let track = PoseTrack::new(vec![
            StampedPose {
                stamp_ns: 0,
                pose: Pose::identity(),
            },
            StampedPose {
                stamp_ns: 10_000,
                pose: yaw([5.0, 0.0, 0.0], 0.0),
            },
        ]);
        assert!(track.at(5_000, 100, 1_000).is_none());
        assert!(matches!(
            track.at(9_950, 100, 1_000),
            Some(PoseMatch::Nearest(_))
        ));
    }
}
