//! A ray-cast spinning LiDAR (Velodyne HDL-32E beam layout by default).
//!
//! A scan fires every beam at every azimuth step (azimuth-major order, as the sensor fires all
//! lasers at one azimuth then turns). Each ray draws its dropout, porosity key and range noise
//! from a [`SplitMix64`] seeded by `hash(seed, session, scan, beam, azimuth)`, so a scan is the same
//! whatever the number of threads that cast it.

use lts_core::Pose;
use lts_core::rng::SplitMix64;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::class::Class;
use crate::geometry::{Ray, Vec3};
use crate::scene::Scene;

/// The sensor's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LidarConfig {
    /// Number of beams (lasers), evenly spaced in elevation.
    pub beams: usize,
    /// Elevation of the lowest beam, degrees (negative = down).
    pub elevation_min_deg: f64,
    /// Elevation of the highest beam, degrees.
    pub elevation_max_deg: f64,
    /// Azimuth step, degrees.
    pub azimuth_resolution_deg: f64,
    /// Standard deviation of the Gaussian range noise, metres.
    pub range_noise_sigma_m: f64,
    /// Returns beyond this range are lost, metres.
    pub max_range_m: f64,
    /// Returns closer than this are discarded, metres.
    pub min_range_m: f64,
    /// Probability that a ray returns nothing.
    pub dropout_probability: f64,
    /// Height of the optical centre above the ground, metres.
    pub sensor_height_m: f64,
}

impl Default for LidarConfig {
    /// A Velodyne HDL-32E: 32 beams from -30.67 to +10.67 degrees, 0.4 degree azimuth steps.
    fn default() -> Self {
        Self {
            beams: 32,
            elevation_min_deg: -30.67,
            elevation_max_deg: 10.67,
            azimuth_resolution_deg: 0.4,
            range_noise_sigma_m: 0.01,
            max_range_m: 80.0,
            min_range_m: 1.0,
            dropout_probability: 0.01,
            sensor_height_m: 1.8,
        }
    }
}

impl LidarConfig {
    /// A 64-beam sensor with a symmetric +-22.5 degree field (like an Ouster OS1-64), 0.35
    /// degree azimuth steps, mounted at 2 m: sees far higher up façades than the HDL-32E.
    pub fn os1_64() -> Self {
        Self {
            beams: 64,
            elevation_min_deg: -22.5,
            elevation_max_deg: 22.5,
            azimuth_resolution_deg: 0.35,
            range_noise_sigma_m: 0.015,
            max_range_m: 100.0,
            min_range_m: 0.8,
            dropout_probability: 0.03,
            sensor_height_m: 2.0,
        }
    }

    /// A 16-beam sensor, +-15 degrees (like a Velodyne VLP-16), 0.2 degree azimuth steps,
    /// mounted at 1.6 m: sparse rings far apart.
    pub fn vlp16() -> Self {
        Self {
            beams: 16,
            elevation_min_deg: -15.0,
            elevation_max_deg: 15.0,
            azimuth_resolution_deg: 0.2,
            range_noise_sigma_m: 0.02,
            max_range_m: 100.0,
            min_range_m: 0.5,
            dropout_probability: 0.01,
            sensor_height_m: 1.6,
        }
    }

    /// The beam elevations, degrees, lowest first.
    pub fn elevations_deg(&self) -> Vec<f64> {
        match self.beams {
            0 => Vec::new(),
            1 => vec![(self.elevation_min_deg + self.elevation_max_deg) / 2.0],
            n => (0..n)
                .map(|i| {
                    self.elevation_min_deg
                        + (self.elevation_max_deg - self.elevation_min_deg) * i as f64
                            / (n - 1) as f64
                })
                .collect(),
        }
    }

    /// Azimuth steps per revolution.
    pub fn azimuth_steps(&self) -> usize {
        (360.0 / self.azimuth_resolution_deg).round().max(1.0) as usize
    }

    /// Rays per scan.
    pub fn rays_per_scan(&self) -> usize {
        self.beams * self.azimuth_steps()
    }

    /// The unit direction of a beam at an azimuth step, in the sensor frame (x forward, z up).
    pub fn direction(&self, elevation_deg: f64, azimuth_index: usize) -> Vec3 {
        let el = elevation_deg.to_radians();
        let az = (azimuth_index as f64 * 360.0 / self.azimuth_steps() as f64).to_radians();
        Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
    }
}

/// Identifies a scan, for the per-ray random draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanKey {
    /// The configuration seed.
    pub seed: u64,
    /// Session index.
    pub session: u64,
    /// Scan index in the session.
    pub scan: u64,
}

/// One return.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanPoint {
    /// Position in the sensor frame.
    pub sensor: [f64; 3],
    /// Position in the site frame.
    pub site: [f64; 3],
    /// Class of the surface hit.
    pub class: Class,
    /// Object hit.
    pub instance: u32,
    /// Simulated intensity, 0..255.
    pub intensity: f32,
    /// Beam index (0 = lowest).
    pub beam: u16,
}

/// Intensity of a return: class reflectivity times a Lambertian-like incidence term, 0..255.
pub fn intensity(class: Class, cos_incidence: f64) -> f32 {
    (255.0 * class.reflectivity() * (0.25 + 0.75 * cos_incidence.abs().min(1.0))) as f32
}

/// Casts one scan from `site_from_sensor` (rays in parallel); points in firing order.
pub fn cast_scan(
    scene: &Scene,
    lidar: &LidarConfig,
    site_from_sensor: &Pose,
    key: ScanKey,
) -> Vec<ScanPoint> {
    let elevations: Vec<(f64, f64)> = lidar
        .elevations_deg()
        .iter()
        .map(|e| (e.to_radians().cos(), e.to_radians().sin()))
        .collect();
    let steps = lidar.azimuth_steps();
    let origin = site_from_sensor.translation.vector;
    let rotation = site_from_sensor.rotation;
    (0..steps)
        .into_par_iter()
        .flat_map_iter(|az| {
            let elevations = &elevations;
            let a = (az as f64 * 360.0 / steps as f64).to_radians();
            let (ca, sa) = (a.cos(), a.sin());
            (0..elevations.len()).filter_map(move |beam| {
                let mut rng = SplitMix64::from_parts(&[
                    key.seed,
                    key.session,
                    key.scan,
                    beam as u64,
                    az as u64,
                ]);
                if rng.chance(lidar.dropout_probability) {
                    return None;
                }
                let ray_key = rng.next_u64();
                let (ce, se) = elevations[beam];
                let d_sensor = Vec3::new(ce * ca, ce * sa, se);
                let ray = Ray {
                    origin,
                    dir: rotation * d_sensor,
                };
                let hit = scene.cast(&ray, 0.0, lidar.max_range_m, ray_key)?;
                let noise = if lidar.range_noise_sigma_m > 0.0 {
                    rng.gauss_flipped(0.0, lidar.range_noise_sigma_m)
                } else {
                    0.0
                };
                let t = hit.hit.t + noise;
                if hit.hit.t < lidar.min_range_m || t < lidar.min_range_m || t > lidar.max_range_m {
                    return None;
                }
                let ps = d_sensor * t;
                let pw = ray.at(t);
                Some(ScanPoint {
                    sensor: [ps.x, ps.y, ps.z],
                    site: [pw.x, pw.y, pw.z],
                    class: hit.class,
                    instance: hit.instance,
                    intensity: intensity(hit.class, hit.hit.normal.dot(&ray.dir)),
                    beam: beam as u16,
                })
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{OrientedBox, Shape, VerticalCylinder};
    use crate::scene::Primitive;
    use nalgebra::{Isometry3, Vector3};

    fn exact() -> LidarConfig {
        LidarConfig {
            range_noise_sigma_m: 0.0,
            dropout_probability: 0.0,
            azimuth_resolution_deg: 2.0,
            ..LidarConfig::default()
        }
    }

    fn ground(instance: u32) -> Primitive {
        Primitive::solid(
            Shape::Ground {
                min: [-200.0, -200.0],
                max: [200.0, 200.0],
            },
            Class::Ground,
            instance,
        )
    }

    #[test]
    fn hdl32_layout() {
        let l = LidarConfig::default();
        let e = l.elevations_deg();
        assert_eq!(e.len(), 32);
        assert!((e[0] + 30.67).abs() < 1e-12 && (e[31] - 10.67).abs() < 1e-12);
        assert_eq!(l.azimuth_steps(), 900);
    }

    #[test]
    fn ground_ranges_are_height_over_sine() {
        let scene = Scene::new(vec![ground(0)], 4.0);
        let lidar = exact();
        let pose = Isometry3::new(Vector3::new(5.0, 7.0, 1.8), Vector3::z() * 0.3);
        let key = ScanKey {
            seed: 1,
            session: 0,
            scan: 0,
        };
        let pts = cast_scan(&scene, &lidar, &pose, key);
        let el = lidar.elevations_deg();
        let down = el.iter().filter(|e| **e < 0.0).count();
        assert_eq!(pts.len(), down * lidar.azimuth_steps());
        for p in &pts {
            let r = Vector3::from(p.sensor).norm();
            let expected = 1.8 / (-el[p.beam as usize].to_radians()).sin();
            assert!((r - expected).abs() < 1e-9, "{r} vs {expected}");
            assert!(p.site[2].abs() < 1e-9);
        }
    }

    #[test]
    fn a_wall_hides_what_is_behind_it() {
        // A wall across x = 6..6.3 (y -5..5, 4 m high) and a pole behind it at x = 12.
        let wall = Primitive::solid(
            Shape::Box(OrientedBox::standing(6.15, 0.0, 0.0, [0.3, 10.0, 4.0], 0.0)),
            Class::Building,
            1,
        );
        let pole = Primitive::solid(
            Shape::Cylinder(VerticalCylinder {
                center: [12.0, 0.0],
                radius: 0.3,
                z_min: 0.0,
                z_max: 3.0,
            }),
            Class::Pole,
            2,
        );
        let scene = Scene::new(vec![ground(0), wall, pole], 2.0);
        let lidar = LidarConfig {
            azimuth_resolution_deg: 0.2,
            ..LidarConfig::default()
        };
        let pose = Isometry3::translation(0.0, 0.0, 1.8);
        let pts = cast_scan(
            &scene,
            &lidar,
            &pose,
            ScanKey {
                seed: 9,
                session: 0,
                scan: 0,
            },
        );
        assert!(pts.iter().any(|p| p.class == Class::Building));
        for p in &pts {
            let [x, y, z] = p.site;
            // Where the line of sight to the point crosses the wall's front face (x = 6).
            let (yf, zf) = (y * 6.0 / x, 1.8 + (z - 1.8) * 6.0 / x);
            let through_wall = x > 6.0 && yf.abs() < 5.0 && zf > 0.0 && zf < 4.0;
            assert!(
                !through_wall || x <= 6.3 + 1e-6,
                "point behind the wall: {p:?}"
            );
        }
        assert!(!pts.iter().any(|p| p.class == Class::Pole));
        // Without the wall the pole is seen.
        let open = Scene::new(vec![ground(0), pole], 2.0);
        let pts = cast_scan(
            &open,
            &lidar,
            &pose,
            ScanKey {
                seed: 9,
                session: 0,
                scan: 0,
            },
        );
        assert!(pts.iter().any(|p| p.class == Class::Pole));
    }

    #[test]
    fn cylinder_ranges_at_known_azimuths() {
        let (d, r) = (10.0, 0.5);
        let pole = Primitive::solid(
            Shape::Cylinder(VerticalCylinder {
                center: [d, 0.0],
                radius: r,
                z_min: 0.0,
                z_max: 20.0,
            }),
            Class::Pole,
            1,
        );
        let scene = Scene::new(vec![pole], 4.0);
        let lidar = LidarConfig {
            azimuth_resolution_deg: 0.5,
            ..exact()
        };
        let pose = Isometry3::translation(0.0, 0.0, 1.8);
        let pts = cast_scan(
            &scene,
            &lidar,
            &pose,
            ScanKey {
                seed: 2,
                session: 0,
                scan: 0,
            },
        );
        assert!(!pts.is_empty());
        let el = lidar.elevations_deg();
        for p in &pts {
            let v = Vector3::from(p.sensor);
            let horiz = (v.x * v.x + v.y * v.y).sqrt();
            let a = v.y.atan2(v.x);
            let e = el[p.beam as usize].to_radians();
            let expected_h = d * a.cos() - (r * r - d * d * a.sin().powi(2)).sqrt();
            assert!((horiz - expected_h).abs() < 1e-9);
            assert!((v.norm() - expected_h / e.cos()).abs() < 1e-9);
        }
    }
}
