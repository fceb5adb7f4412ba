//! The drive: a serpentine through the aisles, one scan every `scan_spacing_m`.

use lts_core::Pose;
use lts_core::rng::SplitMix64;
use nalgebra::{Isometry3, Vector3};

use crate::config::SimConfig;
use crate::site::Site;

/// The sensor poses of a session, in the site frame (`site_from_sensor`), one per scan.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    /// One pose per scan, in driving order.
    pub site_from_sensor: Vec<Pose>,
    /// The polyline driven (x, y), in the site frame.
    pub waypoints: Vec<[f64; 2]>,
}

impl Trajectory {
    /// Number of scans.
    pub fn len(&self) -> usize {
        self.site_from_sensor.len()
    }

    /// True when there is no scan.
    pub fn is_empty(&self) -> bool {
        self.site_from_sensor.is_empty()
    }
}

/// The aisles the drive follows: every `stride`-th one, and always the last.
pub fn driven_aisles(n_aisles: usize, stride: usize) -> Vec<usize> {
    let stride = stride.max(1);
    let mut v: Vec<usize> = (0..n_aisles).step_by(stride).collect();
    if n_aisles > 0 && v.last() != Some(&(n_aisles - 1)) {
        v.push(n_aisles - 1);
    }
    v
}

/// Plans the drive of one session: the serpentine through the driven aisles, shifted sideways by
/// up to 0.4 m and started up to one spacing later (drawn from `rng`), with a little heading noise.
pub fn plan_trajectory(site: &Site, config: &SimConfig, rng: &mut SplitMix64) -> Trajectory {
    let lay = &site.layout;
    let [xw, xe] = lay.cross_aisles_x;
    let lateral = rng.range(-0.4, 0.4);
    let start = rng.range(0.0, config.scan_spacing_m);
    let mut waypoints = Vec::new();
    for (k, a) in driven_aisles(lay.aisles_y.len(), config.aisle_stride)
        .into_iter()
        .enumerate()
    {
        let y = lay.aisles_y[a] + lateral;
        let (x0, x1) = if k % 2 == 0 { (xw, xe) } else { (xe, xw) };
        waypoints.push([x0 + lateral, y]);
        waypoints.push([x1 + lateral, y]);
    }
    let poses = poses_along(
        &waypoints,
        start,
        config.scan_spacing_m,
        config.lidar.sensor_height_m,
        0.01,
        rng,
    );
    Trajectory {
        site_from_sensor: poses,
        waypoints,
    }
}

/// Sensor poses along the polyline `waypoints` at `height`: the first `start` metres along it,
/// then one every `spacing` metres, each heading along its segment plus Gaussian noise of
/// `heading_sigma` radians (drawn from `rng`, one draw per pose).
pub fn poses_along(
    waypoints: &[[f64; 2]],
    start: f64,
    spacing: f64,
    height: f64,
    heading_sigma: f64,
    rng: &mut SplitMix64,
) -> Vec<Pose> {
    let mut poses = Vec::new();
    let mut s_next = start;
    let mut s_at = 0.0;
    for seg in waypoints.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if len <= 0.0 {
            continue;
        }
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        while s_next <= s_at + len {
            let u = (s_next - s_at) / len;
            let p = Vector3::new(a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u, height);
            let yaw = heading + rng.gauss_flipped(0.0, heading_sigma);
            poses.push(Isometry3::new(p, Vector3::z() * yaw));
            s_next += spacing;
        }
        s_at += len;
    }
    poses
}
