//! What changes from one session to the next: cars, people, bicycles, the season of the trees,
//! the works, and the rigid offset of each session's world frame (one SLAM run per session).

use chrono::{DateTime, Datelike, Months, Utc};
use lts_core::Pose;
use lts_core::rng::{SplitMix64, hash_seed};
use nalgebra::{Isometry3, Vector3};

use crate::SimError;
use crate::class::Class;
use crate::config::SimConfig;
use crate::geometry::{Shape, VerticalCylinder};
use crate::scene::{Primitive, Scene};
use crate::site::{
    BICYCLE_INSTANCE_BASE, ObjectKind, PEDESTRIAN_INSTANCE_BASE, ParkedCar, SceneObject, Site, park,
};
use crate::trajectory::{Trajectory, plan_trajectory};

/// When a session was recorded and how its world frame sits on the site.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionPlan {
    /// Index, from 0.
    pub index: usize,
    /// Identifier (`s00`, `s01`...).
    pub id: String,
    /// Recording date.
    pub recorded_at: DateTime<Utc>,
    /// Seed of everything drawn for this session.
    pub seed: u64,
    /// The session's world frame from the site frame: `p_world = world_from_site * p_site`.
    pub world_from_site: Pose,
    /// Yaw of `world_from_site`, degrees.
    pub yaw_deg: f64,
}

impl SessionPlan {
    /// Month of the recording, 1..=12.
    pub fn month(&self) -> u32 {
        self.recorded_at.month()
    }

    /// The recording date in nanoseconds since the Unix epoch.
    pub fn stamp_ns(&self) -> i64 {
        self.recorded_at.timestamp_nanos_opt().unwrap_or(0)
    }
}

/// Parses the RFC 3339 start date of a config.
pub fn start_date(config: &SimConfig) -> Result<DateTime<Utc>, SimError> {
    DateTime::parse_from_rfc3339(&config.start_date)
        .map(|d| d.with_timezone(&Utc))
        .map_err(|e| {
            SimError::Config(format!(
                "start_date {:?} is not RFC 3339: {e}",
                config.start_date
            ))
        })
}

/// The sessions of `config`: ids, dates one month apart, seeds and world offsets.
pub fn plan_sessions(config: &SimConfig) -> Result<Vec<SessionPlan>, SimError> {
    config.validate()?;
    let start = start_date(config)?;
    (0..config.sessions)
        .map(|index| {
            let seed = hash_seed(&[config.seed, 0x5e55, index as u64]);
            let recorded_at = start
                .checked_add_months(Months::new(index as u32))
                .ok_or_else(|| SimError::Config("session date out of range".into()))?;
            let mut rng = SplitMix64::new_mixed(hash_seed(&[seed, 0x0ff5]));
            let offset = index > 0 || config.offset_session0;
            let (yaw_deg, t) = if offset {
                let yaw = rng.range(-1.0, 1.0) * config.max_offset_yaw_deg;
                let r = config.max_offset_translation_m * rng.uniform().sqrt();
                let a = rng.range(0.0, std::f64::consts::TAU);
                let z = rng.range(-1.0, 1.0) * config.max_offset_z_m;
                (yaw, Vector3::new(r * a.cos(), r * a.sin(), z))
            } else {
                (0.0, Vector3::zeros())
            };
            Ok(SessionPlan {
                index,
                id: format!("s{index:02}"),
                recorded_at,
                seed,
                world_from_site: Isometry3::new(t, Vector3::z() * yaw_deg.to_radians()),
                yaw_deg,
            })
        })
        .collect()
}

/// Leaf state of a deciduous tree in `month` (1 = January): 1 in July, 0 in January.
pub fn leaf_fraction(month: u32) -> f64 {
    0.5 + 0.5 * ((month as f64 - 7.0) * std::f64::consts::TAU / 12.0).cos()
}

/// A session's world: every object present, its scene, and the drive.
#[derive(Debug, Clone)]
pub struct SessionScene {
    /// The session.
    pub plan: SessionPlan,
    /// Every object present (ground, structures, works, cars, people, bicycles).
    pub objects: Vec<SceneObject>,
    /// The parked cars (permanent ones first).
    pub cars: Vec<ParkedCar>,
    /// How many of `cars` (the first ones) are permanent.
    pub permanent_cars: usize,
    /// The ray-casting scene of `objects`, in the site frame.
    pub scene: Scene,
    /// The sensor poses, `site_from_sensor`, one per scan.
    pub trajectory: Trajectory,
}

impl SessionScene {
    /// Number of objects of `kind`.
    pub fn count(&self, kind: ObjectKind) -> usize {
        self.objects.iter().filter(|o| o.kind == kind).count()
    }
}

fn pedestrian(rng: &mut SplitMix64, p: [f64; 2], inst: u32) -> SceneObject {
    let s = rng.range(0.9, 1.1);
    let parts = vec![
        Primitive::solid(
            Shape::Cylinder(VerticalCylinder {
                center: p,
                radius: 0.2 * s,
                z_min: 0.0,
                z_max: 1.45 * s,
            }),
            Class::Pedestrian,
            inst,
        ),
        Primitive::solid(
            Shape::Ellipsoid(crate::geometry::Ellipsoid {
                center: crate::geometry::Vec3::new(p[0], p[1], 1.6 * s),
                radii: crate::geometry::Vec3::new(0.1, 0.1, 0.13) * s,
            }),
            Class::Pedestrian,
            inst,
        ),
    ];
    SceneObject {
        instance: inst,
        kind: ObjectKind::Pedestrian,
        position: p,
        yaw: 0.0,
        parts,
    }
}

fn bicycle(p: [f64; 2], yaw: f64, inst: u32) -> SceneObject {
    let (c, s) = (yaw.cos(), yaw.sin());
    let at = |f: f64| [p[0] + c * f, p[1] + s * f];
    let part = |q: [f64; 2], z0: f64, size: [f64; 3]| {
        Primitive::solid(
            Shape::Box(crate::geometry::OrientedBox::standing(
                q[0], q[1], z0, size, yaw,
            )),
            Class::Bicycle,
            inst,
        )
    };
    let (rear, front) = (at(-0.52), at(0.52));
    let parts = vec![
        part(rear, 0.0, [0.66, 0.05, 0.66]),
        part(front, 0.0, [0.66, 0.05, 0.66]),
        part(p, 0.45, [0.95, 0.05, 0.3]),
        part(at(0.45), 0.95, [0.06, 0.55, 0.05]),
        part(at(-0.3), 0.85, [0.25, 0.12, 0.06]),
    ];
    SceneObject {
        instance: inst,
        kind: ObjectKind::Bicycle,
        position: p,
        yaw,
        parts,
    }
}

/// The ray-casting scene of every part of `objects`, on a grid of `cell_m`.
pub fn scene_of(objects: &[SceneObject], cell_m: f64) -> Scene {
    let prims: Vec<Primitive> = objects
        .iter()
        .flat_map(|o| o.parts.iter().copied())
        .collect();
    Scene::new(prims, cell_m)
}

/// Builds the world of session `plan` on `site`.
pub fn build_session(site: &Site, plan: &SessionPlan, config: &SimConfig) -> SessionScene {
    let mut rng = SplitMix64::new_mixed(hash_seed(&[plan.seed, 0xca75]));
    let mut objects = Vec::with_capacity(site.objects.len() + config.cars + 32);

    // Stable structures; crowns follow the season.
    let leaf = leaf_fraction(plan.month());
    let radius_scale = 0.8 + 0.2 * leaf;
    let porosity = (0.1 + 0.65 * (1.0 - leaf)) as f32;
    for o in &site.objects {
        let mut o = o.clone();
        if o.kind == ObjectKind::Tree {
            for p in &mut o.parts {
                if let Shape::Ellipsoid(e) = &mut p.shape {
                    let bottom = e.center.z - e.radii.z;
                    e.radii *= radius_scale;
                    e.center.z = bottom + e.radii.z;
                    p.porosity = porosity;
                }
            }
        }
        objects.push(o);
    }
    for c in &site.construction {
        if c.present_in(plan.index) {
            objects.push(c.object.clone());
        }
    }
    if let Some((b, k)) = &site.added_building {
        let present = if config.added_building_persists {
            plan.index >= *k
        } else {
            plan.index == *k
        };
        if present {
            objects.push(b.clone());
        }
    }

    // Cars: the permanent ones, then others drawn from the rest of the fleet into free bays.
    let mut cars: Vec<ParkedCar> = site.permanent.clone();
    let used: Vec<usize> = cars.iter().map(|c| c.bay).collect();
    let mut bays: Vec<usize> = site
        .car_bays
        .iter()
        .copied()
        .filter(|b| !used.contains(b))
        .collect();
    rng.shuffle(&mut bays);
    let mut vehicles: Vec<usize> = (site.permanent.len()..site.fleet.len()).collect();
    rng.shuffle(&mut vehicles);
    let movers = config.cars.saturating_sub(cars.len());
    for (&v, &b) in vehicles.iter().zip(bays.iter()).take(movers) {
        cars.push(park(&mut rng, v, b, &site.bays));
    }
    for c in &cars {
        objects.push(site.fleet[c.vehicle].object(c.center, c.yaw));
    }

    // Pedestrians walk in the aisles, off the centre line the sensor drives along.
    let lay = &site.layout;
    let half = lay.aisle_width_m / 2.0;
    let mut placed: Vec<[f64; 2]> = Vec::new();
    for i in 0..config.pedestrians {
        let mut p = [0.0, 0.0];
        for _ in 0..20 {
            let a = lay.aisles_y[rng.below(lay.aisles_y.len())];
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let off = rng.range(2.2, (half - 0.35).max(2.3));
            p = [
                rng.range(lay.bays_x[0] + 0.5, lay.bays_x[1] - 0.5),
                a + side * off,
            ];
            if placed
                .iter()
                .all(|q| (q[0] - p[0]).hypot(q[1] - p[1]) > 0.8)
            {
                break;
            }
        }
        placed.push(p);
        objects.push(pedestrian(&mut rng, p, PEDESTRIAN_INSTANCE_BASE + i as u32));
    }

    // Bicycles lean along the south and north fences.
    let x_lo = site.layout.cross_aisles_x[0];
    let x_hi = site.width_m - 2.0;
    let mut racked: Vec<[f64; 2]> = Vec::new();
    for i in 0..config.bicycles {
        let mut p = [0.0, 0.0];
        for _ in 0..20 {
            let y = if rng.chance(0.5) {
                0.75
            } else {
                site.length_m - 0.75
            };
            p = [rng.range(x_lo, x_hi.max(x_lo + 1.0)), y];
            if racked
                .iter()
                .all(|q| (q[0] - p[0]).abs() > 1.9 || q[1] != p[1])
            {
                break;
            }
        }
        racked.push(p);
        let yaw = if rng.chance(0.5) {
            0.0
        } else {
            std::f64::consts::PI
        } + rng.gauss_flipped(0.0, 0.05);
        objects.push(bicycle(p, yaw, BICYCLE_INSTANCE_BASE + i as u32));
    }

    let scene = scene_of(&objects, config.grid_cell_m);
    let trajectory = plan_trajectory(site, config, &mut rng);
    SessionScene {
        plan: plan.clone(),
        objects,
        permanent_cars: site.permanent.len(),
        cars,
        scene,
        trajectory,
    }
}
