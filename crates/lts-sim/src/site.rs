//! The layout of a site, generated from a seed: what stays (buildings, poles, trees, fences,
//! kerbs), where cars may park, which cars never move, and the works that come and go.
//!
//! Site frame: metres, origin at a corner, x along the width, y along the length, z up, ground at
//! z = 0. From x = 0 on: the building strip, a walkway with a kerb, the west cross aisle, the
//! bays, the east cross aisle and a margin by the fence. Along y, aisles alternate with double
//! rows of bays (two rows back to back around a median with kerbs, trees and light poles).

use lts_core::rng::{SplitMix64, hash_seed};
use serde::Serialize;

use crate::SimError;
use crate::class::Class;
use crate::config::SimConfig;
use crate::geometry::{Ellipsoid, OrientedBox, Shape, Vec3, VerticalCylinder};
use crate::scene::Primitive;

/// Width of a parking bay (along x), metres.
pub const BAY_WIDTH_M: f64 = 2.5;
/// Depth of a parking bay (along y), metres.
pub const BAY_DEPTH_M: f64 = 5.0;
/// Width of the median between two rows, metres.
pub const MEDIAN_M: f64 = 2.0;
/// Narrowest aisle, metres.
pub const AISLE_MIN_M: f64 = 7.0;
/// Width of the cross aisles at both ends of the rows, metres.
pub const CROSS_AISLE_M: f64 = 6.5;
/// Strip between the fence and the parking area, metres.
pub const FENCE_MARGIN_M: f64 = 1.5;
/// Walkway between the buildings and the west cross aisle, metres.
pub const WALKWAY_M: f64 = 1.5;

/// Instance id of the ground.
pub const GROUND_INSTANCE: u32 = 0;
/// Instance id of fleet vehicle `v` is `FLEET_INSTANCE_BASE + v`.
pub const FLEET_INSTANCE_BASE: u32 = 100_000;
/// Instance id of a session's pedestrian `i` is `PEDESTRIAN_INSTANCE_BASE + i`.
pub const PEDESTRIAN_INSTANCE_BASE: u32 = 200_000;
/// Instance id of a session's bicycle `i` is `BICYCLE_INSTANCE_BASE + i`.
pub const BICYCLE_INSTANCE_BASE: u32 = 300_000;

/// What an object is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectKind {
    /// The ground plane.
    Ground,
    /// A building block.
    Building,
    /// A light pole.
    LightPole,
    /// A tree (trunk + crown).
    Tree,
    /// A fence segment.
    Fence,
    /// A kerb line.
    Kerb,
    /// A parked car.
    Car,
    /// A pedestrian.
    Pedestrian,
    /// A bicycle.
    Bicycle,
    /// A construction hut.
    ConstructionHut,
    /// Street furniture (benches, bins, shelters, racks).
    Furniture,
}

/// An object: one instance made of one or more primitives.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    /// Instance id (shared by all its primitives).
    pub instance: u32,
    /// What it is.
    pub kind: ObjectKind,
    /// Footprint centre in the site frame.
    pub position: [f64; 2],
    /// Heading, radians.
    pub yaw: f64,
    /// Its geometry.
    pub parts: Vec<Primitive>,
}

/// A parking bay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bay {
    /// Centre of the bay.
    pub center: [f64; 2],
    /// Direction from the bay to its aisle, radians (a car parked nose-out points this way).
    pub toward_aisle: f64,
    /// Index of its double row.
    pub double_row: usize,
}

/// The body shapes of cars.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CarShape {
    /// Saloon: body and a central cabin.
    Sedan,
    /// Short car with a rear cabin.
    Hatchback,
    /// Tall body and cabin.
    Suv,
    /// One tall box.
    Van,
    /// Long body, cabin in front.
    Pickup,
}

impl CarShape {
    const ALL: [CarShape; 5] = [
        CarShape::Sedan,
        CarShape::Hatchback,
        CarShape::Suv,
        CarShape::Van,
        CarShape::Pickup,
    ];

    /// (length, width, body bottom, body top) and optionally a cabin
    /// (length, width, top, offset forward of the body centre), metres.
    fn dims(self) -> ([f64; 4], Option<[f64; 4]>) {
        match self {
            CarShape::Sedan => ([4.6, 1.8, 0.25, 1.0], Some([2.4, 1.6, 1.45, -0.2])),
            CarShape::Hatchback => ([4.0, 1.75, 0.25, 0.95], Some([2.2, 1.6, 1.5, -0.4])),
            CarShape::Suv => ([4.7, 1.9, 0.3, 1.15], Some([2.8, 1.75, 1.75, -0.3])),
            CarShape::Van => ([5.0, 2.0, 0.3, 2.1], None),
            CarShape::Pickup => ([5.3, 1.95, 0.35, 1.15], Some([1.8, 1.8, 1.85, 0.8])),
        }
    }
}

/// A vehicle of the fleet that visits the lot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vehicle {
    /// Index in [`Site::fleet`].
    pub id: usize,
    /// Body shape.
    pub shape: CarShape,
    /// Size factor (about 1).
    pub scale: f64,
}

impl Vehicle {
    /// The instance id of this vehicle (the same in every session).
    pub fn instance(&self) -> u32 {
        FLEET_INSTANCE_BASE + self.id as u32
    }

    /// The car parked at `center` with heading `yaw`.
    pub fn object(&self, center: [f64; 2], yaw: f64) -> SceneObject {
        let (body, cabin) = self.shape.dims();
        let s = self.scale;
        let (c, sn) = (yaw.cos(), yaw.sin());
        let inst = self.instance();
        let mut parts = vec![Primitive::solid(
            Shape::Box(OrientedBox::standing(
                center[0],
                center[1],
                body[2],
                [body[0] * s, body[1] * s, (body[3] - body[2]) * s],
                yaw,
            )),
            Class::Car,
            inst,
        )];
        if let Some(cab) = cabin {
            let top = body[2] + (body[3] - body[2]) * s;
            let (x, y) = (center[0] + c * cab[3] * s, center[1] + sn * cab[3] * s);
            parts.push(Primitive::solid(
                Shape::Box(OrientedBox::standing(
                    x,
                    y,
                    top,
                    [cab[0] * s, cab[1] * s, (cab[2] - body[3]) * s],
                    yaw,
                )),
                Class::Car,
                inst,
            ));
        }
        SceneObject {
            instance: inst,
            kind: ObjectKind::Car,
            position: center,
            yaw,
            parts,
        }
    }
}

/// A car parked somewhere, with its exact pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParkedCar {
    /// Index of the vehicle in [`Site::fleet`].
    pub vehicle: usize,
    /// Index of the bay in [`Site::bays`].
    pub bay: usize,
    /// Centre of the car.
    pub center: [f64; 2],
    /// Heading of the car, radians.
    pub yaw: f64,
}

/// A construction hut and the sessions it stands in.
#[derive(Debug, Clone, PartialEq)]
pub struct Construction {
    /// The hut.
    pub object: SceneObject,
    /// First session it is present in.
    pub present_from: usize,
    /// First session it is gone again (`None`: stays to the end).
    pub present_until: Option<usize>,
}

impl Construction {
    /// Whether the hut stands in session `s`.
    pub fn present_in(&self, s: usize) -> bool {
        s >= self.present_from && self.present_until.is_none_or(|u| s < u)
    }
}

/// The main lines of the layout.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// x range of the bays.
    pub bays_x: [f64; 2],
    /// Centre lines (y) of the aisles, south to north.
    pub aisles_y: Vec<f64>,
    /// Width of the aisles.
    pub aisle_width_m: f64,
    /// Centre lines (x) of the west and east cross aisles.
    pub cross_aisles_x: [f64; 2],
    /// Centre lines (y) of the medians.
    pub medians_y: Vec<f64>,
}

/// A generated site: the stable structures, the bays, the fleet and the works.
#[derive(Debug, Clone, PartialEq)]
pub struct Site {
    /// The seed the layout was drawn from.
    pub seed: u64,
    /// Extent along x, metres.
    pub width_m: f64,
    /// Extent along y, metres.
    pub length_m: f64,
    /// Main lines.
    pub layout: Layout,
    /// Everything present in every session: ground, buildings, poles, trees (at full leaf),
    /// fences, kerbs.
    pub objects: Vec<SceneObject>,
    /// Construction huts, each present in some sessions.
    pub construction: Vec<Construction>,
    /// The extra building block and the session it appears in.
    pub added_building: Option<(SceneObject, usize)>,
    /// All bays.
    pub bays: Vec<Bay>,
    /// Bays cars may use (not taken by works).
    pub car_bays: Vec<usize>,
    /// Vehicles that visit the lot.
    pub fleet: Vec<Vehicle>,
    /// Cars that never move: the same in every session.
    pub permanent: Vec<ParkedCar>,
}

impl Site {
    /// Number of objects of `kind` among the always-present ones.
    pub fn count(&self, kind: ObjectKind) -> usize {
        self.objects.iter().filter(|o| o.kind == kind).count()
    }
}

fn boxed(x: f64, y: f64, z0: f64, size: [f64; 3], yaw: f64, class: Class, inst: u32) -> Primitive {
    Primitive::solid(
        Shape::Box(OrientedBox::standing(x, y, z0, size, yaw)),
        class,
        inst,
    )
}

/// Picks `n` positions along a set of line segments, at least `spacing` apart when possible.
fn spaced_points(
    rng: &mut SplitMix64,
    lines: &[([f64; 2], [f64; 2])],
    n: usize,
    spacing: f64,
    taken: &mut Vec<[f64; 2]>,
) -> Vec<[f64; 2]> {
    let mut out = Vec::with_capacity(n);
    if lines.is_empty() {
        return out;
    }
    for _ in 0..n {
        let mut best = None;
        for attempt in 0..60 {
            let (a, b) = lines[rng.below(lines.len())];
            let u = rng.uniform();
            let p = [a[0] + (b[0] - a[0]) * u, a[1] + (b[1] - a[1]) * u];
            let ok = taken
                .iter()
                .all(|q| (q[0] - p[0]).hypot(q[1] - p[1]) >= spacing);
            if ok || attempt == 59 {
                best = Some(p);
                if ok {
                    break;
                }
            }
        }
        if let Some(p) = best {
            taken.push(p);
            out.push(p);
        }
    }
    out
}

/// A light pole: mast, arm and lamp.
fn light_pole(p: [f64; 2], yaw: f64, height: f64, inst: u32) -> SceneObject {
    let (c, s) = (yaw.cos(), yaw.sin());
    let parts = vec![
        Primitive::solid(
            Shape::Cylinder(VerticalCylinder {
                center: p,
                radius: 0.09,
                z_min: 0.0,
                z_max: height,
            }),
            Class::Pole,
            inst,
        ),
        boxed(
            p[0] + c * 0.6,
            p[1] + s * 0.6,
            height - 0.12,
            [1.2, 0.1, 0.1],
            yaw,
            Class::Pole,
            inst,
        ),
        boxed(
            p[0] + c * 1.1,
            p[1] + s * 1.1,
            height - 0.3,
            [0.5, 0.3, 0.18],
            yaw,
            Class::Pole,
            inst,
        ),
    ];
    SceneObject {
        instance: inst,
        kind: ObjectKind::LightPole,
        position: p,
        yaw,
        parts,
    }
}

/// A tree at full leaf: trunk cylinder and crown ellipsoid.
fn tree(rng: &mut SplitMix64, p: [f64; 2], inst: u32) -> SceneObject {
    let trunk_h = rng.range(2.2, 3.0);
    let trunk_r = rng.range(0.14, 0.25);
    let rh = rng.range(2.0, 3.2);
    let rz = rng.range(1.8, 2.8);
    let parts = vec![
        Primitive::solid(
            Shape::Cylinder(VerticalCylinder {
                center: p,
                radius: trunk_r,
                z_min: 0.0,
                z_max: trunk_h + 0.3 * rz,
            }),
            Class::Trunk,
            inst,
        ),
        Primitive {
            shape: Shape::Ellipsoid(Ellipsoid {
                center: Vec3::new(p[0], p[1], trunk_h + 0.7 * rz),
                radii: Vec3::new(rh, rh * rng.range(0.9, 1.1), rz),
            }),
            class: Class::Vegetation,
            instance: inst,
            porosity: 0.1,
        },
    ];
    SceneObject {
        instance: inst,
        kind: ObjectKind::Tree,
        position: p,
        yaw: 0.0,
        parts,
    }
}

/// Generates the site of `config` (its seed decides everything).
pub fn generate_site(config: &SimConfig) -> Result<Site, SimError> {
    config.validate()?;
    let seed = hash_seed(&[config.seed, 0x5175]);
    let mut rng = SplitMix64::new_mixed(seed);
    let (w, l) = (config.width_m, config.length_m);
    let bd = config.building_depth_m;

    // x: buildings | walkway | west cross aisle | bays | east cross aisle | margin.
    let bays_x0 = bd + WALKWAY_M + CROSS_AISLE_M;
    let bays_room = w - FENCE_MARGIN_M - CROSS_AISLE_M - bays_x0;
    let n_bays = (bays_room / BAY_WIDTH_M).floor();
    if n_bays < 1.0 {
        return Err(SimError::Config(format!(
            "site is {w} m wide: at least {:.1} m are needed for one bay",
            bays_x0 + BAY_WIDTH_M + CROSS_AISLE_M + FENCE_MARGIN_M
        )));
    }
    let n_bays = n_bays as usize;
    let bays_x1 = bays_x0 + n_bays as f64 * BAY_WIDTH_M;
    let cross_x = [
        bd + WALKWAY_M + CROSS_AISLE_M / 2.0,
        (bays_x1 + w - FENCE_MARGIN_M) / 2.0,
    ];

    // y: margin | aisle | double row | aisle | ... | aisle | margin.
    let double = 2.0 * BAY_DEPTH_M + MEDIAN_M;
    let room_y = l - 2.0 * FENCE_MARGIN_M;
    let n_double = ((room_y - AISLE_MIN_M) / (double + AISLE_MIN_M)).floor();
    if n_double < 1.0 {
        return Err(SimError::Config(format!(
            "site is {l} m long: at least {:.1} m are needed for one double row of bays",
            2.0 * FENCE_MARGIN_M + 2.0 * AISLE_MIN_M + double
        )));
    }
    let n_double = n_double as usize;
    let aisle_w = (room_y - n_double as f64 * double) / (n_double + 1) as f64;
    let mut aisles_y = Vec::new();
    let mut medians_y = Vec::new();
    let mut bays = Vec::new();
    let mut y = FENCE_MARGIN_M;
    for d in 0..=n_double {
        aisles_y.push(y + aisle_w / 2.0);
        y += aisle_w;
        if d == n_double {
            break;
        }
        let south = y + BAY_DEPTH_M / 2.0;
        let north = y + BAY_DEPTH_M + MEDIAN_M + BAY_DEPTH_M / 2.0;
        medians_y.push(y + BAY_DEPTH_M + MEDIAN_M / 2.0);
        for (cy, toward) in [
            (south, -std::f64::consts::FRAC_PI_2),
            (north, std::f64::consts::FRAC_PI_2),
        ] {
            for i in 0..n_bays {
                bays.push(Bay {
                    center: [bays_x0 + (i as f64 + 0.5) * BAY_WIDTH_M, cy],
                    toward_aisle: toward,
                    double_row: d,
                });
            }
        }
        y += double;
    }
    let layout = Layout {
        bays_x: [bays_x0, bays_x1],
        aisles_y,
        aisle_width_m: aisle_w,
        cross_aisles_x: cross_x,
        medians_y,
    };

    let mut next_instance = 1u32;
    let mut new_instance = || {
        let i = next_instance;
        next_instance += 1;
        i
    };
    let mut objects = vec![SceneObject {
        instance: GROUND_INSTANCE,
        kind: ObjectKind::Ground,
        position: [w / 2.0, l / 2.0],
        yaw: 0.0,
        parts: vec![Primitive::solid(
            Shape::Ground {
                min: [0.0, 0.0],
                max: [w, l],
            },
            Class::Ground,
            GROUND_INSTANCE,
        )],
    }];

    // Buildings: blocks along x = 0, one slot kept free for the added block.
    let extra = config.added_building_session.is_some();
    let slots = config.buildings + usize::from(extra);
    let free_slot = extra.then(|| rng.below(slots));
    let mut added_building = None;
    if slots > 0 {
        let slot_len = l / slots as f64;
        for s in 0..slots {
            let gap = (slot_len * 0.15).min(3.0);
            let (y0, y1) = (
                s as f64 * slot_len + gap / 2.0,
                (s + 1) as f64 * slot_len - gap / 2.0,
            );
            let front = bd - rng.range(0.0, 1.0);
            let back = 0.3;
            let height = rng.range(6.0, 15.0);
            let inst = new_instance();
            let p = [(front + back) / 2.0, (y0 + y1) / 2.0];
            let obj = SceneObject {
                instance: inst,
                kind: ObjectKind::Building,
                position: p,
                yaw: 0.0,
                parts: vec![boxed(
                    p[0],
                    p[1],
                    0.0,
                    [front - back, y1 - y0, height],
                    0.0,
                    Class::Building,
                    inst,
                )],
            };
            if Some(s) == free_slot {
                added_building = config.added_building_session.map(|k| (obj, k));
            } else {
                objects.push(obj);
            }
        }
    }

    // Kerbs: along the walkway and both edges of every median.
    let kerb = |objects: &mut Vec<SceneObject>, inst: u32, x0: f64, x1: f64, y0: f64, y1: f64| {
        let p = [(x0 + x1) / 2.0, (y0 + y1) / 2.0];
        objects.push(SceneObject {
            instance: inst,
            kind: ObjectKind::Kerb,
            position: p,
            yaw: 0.0,
            parts: vec![boxed(
                p[0],
                p[1],
                0.0,
                [x1 - x0, y1 - y0, 0.15],
                0.0,
                Class::Kerb,
                inst,
            )],
        });
    };
    let wx = bd + WALKWAY_M;
    kerb(&mut objects, new_instance(), wx - 0.2, wx, 0.5, l - 0.5);
    for &my in &layout.medians_y {
        for edge in [my - MEDIAN_M / 2.0, my + MEDIAN_M / 2.0 - 0.2] {
            kerb(
                &mut objects,
                new_instance(),
                bays_x0,
                bays_x1,
                edge,
                edge + 0.2,
            );
        }
    }

    // Poles and trees on the medians, a few metres apart.
    let medians: Vec<([f64; 2], [f64; 2])> = layout
        .medians_y
        .iter()
        .map(|&my| ([bays_x0 + 1.0, my], [bays_x1 - 1.0, my]))
        .collect();
    let mut taken = Vec::new();
    for p in spaced_points(&mut rng, &medians, config.light_poles, 6.0, &mut taken) {
        let yaw = if rng.chance(0.5) {
            0.0
        } else {
            std::f64::consts::PI
        } + rng.gauss_flipped(0.0, 0.05);
        let h = rng.range(6.0, 8.0);
        objects.push(light_pole(p, yaw, h, new_instance()));
    }
    for p in spaced_points(&mut rng, &medians, config.trees, 5.0, &mut taken) {
        let inst = new_instance();
        objects.push(tree(&mut rng, p, inst));
    }

    // Fences: segments along the south, east and north edges.
    let path = [
        [bd, 0.05],
        [w - 0.05, 0.05],
        [w - 0.05, l - 0.05],
        [bd, l - 0.05],
    ];
    let legs: Vec<f64> = path
        .windows(2)
        .map(|p| (p[1][0] - p[0][0]).hypot(p[1][1] - p[0][1]))
        .collect();
    let perimeter: f64 = legs.iter().sum();
    let n_f = config.fence_segments;
    for i in 0..n_f {
        let seg = perimeter / n_f as f64;
        let gap = (seg * 0.2).min(3.0);
        let (s0, s1) = (i as f64 * seg + gap / 2.0, (i + 1) as f64 * seg - gap / 2.0);
        let inst = new_instance();
        let mut parts = Vec::new();
        let mut start = 0.0;
        for (k, &len) in legs.iter().enumerate() {
            let (a, b) = (s0.max(start), s1.min(start + len));
            if b > a {
                let (p, q) = (path[k], path[k + 1]);
                let dir = [(q[0] - p[0]) / len, (q[1] - p[1]) / len];
                let mid = (a + b) / 2.0 - start;
                let yaw = dir[1].atan2(dir[0]);
                parts.push(boxed(
                    p[0] + dir[0] * mid,
                    p[1] + dir[1] * mid,
                    0.0,
                    [b - a, 0.06, 1.8],
                    yaw,
                    Class::Fence,
                    inst,
                ));
            }
            start += len;
        }
        let position = match parts.first().map(|p| p.shape) {
            Some(Shape::Box(b)) => [b.center.x, b.center.y],
            _ => [0.0, 0.0],
        };
        objects.push(SceneObject {
            instance: inst,
            kind: ObjectKind::Fence,
            position,
            yaw: 0.0,
            parts,
        });
    }

    // Construction huts take bays for good; each appears or disappears at some session.
    let mut free: Vec<usize> = (0..bays.len()).collect();
    rng.shuffle(&mut free);
    if config.construction_huts > free.len() {
        return Err(SimError::Config(format!(
            "{} construction huts do not fit in {} bays",
            config.construction_huts,
            free.len()
        )));
    }
    let n_sessions = config.sessions;
    let mut construction = Vec::new();
    for i in 0..config.construction_huts {
        let b = bays[free.pop().unwrap_or_default()];
        let inst = new_instance();
        let yaw = b.toward_aisle;
        let obj = SceneObject {
            instance: inst,
            kind: ObjectKind::ConstructionHut,
            position: b.center,
            yaw,
            parts: vec![boxed(
                b.center[0],
                b.center[1],
                0.0,
                [4.5, 2.3, 2.6],
                yaw,
                Class::Construction,
                inst,
            )],
        };
        let change = if n_sessions > 1 {
            1 + rng.below(n_sessions - 1)
        } else {
            0
        };
        let (present_from, present_until) = if i % 2 == 0 || n_sessions == 1 {
            (change, None)
        } else {
            (0, Some(change))
        };
        construction.push(Construction {
            object: obj,
            present_from,
            present_until,
        });
    }
    free.sort_unstable();
    let car_bays = free;

    // The fleet, and the cars that never move.
    let n_perm = (config.cars as f64 * config.permanent_car_fraction).round() as usize;
    if config.cars > car_bays.len() {
        return Err(SimError::Config(format!(
            "{} cars do not fit in the {} free bays of a {w} x {l} m site",
            config.cars,
            car_bays.len()
        )));
    }
    let fleet: Vec<Vehicle> = (0..(2 * config.cars).max(config.cars + 4))
        .map(|id| Vehicle {
            id,
            shape: CarShape::ALL[rng.below(CarShape::ALL.len())],
            scale: rng.range(0.96, 1.04),
        })
        .collect();
    let mut perm_bays = car_bays.clone();
    rng.shuffle(&mut perm_bays);
    let permanent = (0..n_perm)
        .map(|v| park(&mut rng, v, perm_bays[v], &bays))
        .collect();

    Ok(Site {
        seed,
        width_m: w,
        length_m: l,
        layout,
        objects,
        construction,
        added_building,
        bays,
        car_bays,
        fleet,
        permanent,
    })
}

/// Parks vehicle `vehicle` in bay `bay`: nose in or out, a little off-centre and askew.
pub(crate) fn park(rng: &mut SplitMix64, vehicle: usize, bay: usize, bays: &[Bay]) -> ParkedCar {
    let b = bays[bay];
    let nose_out = rng.chance(0.3);
    let yaw = if nose_out {
        b.toward_aisle
    } else {
        b.toward_aisle + std::f64::consts::PI
    } + rng.gauss_flipped(0.0, 0.03);
    let dx = rng.range(-0.15, 0.15);
    let dy = rng.range(-0.2, 0.2);
    ParkedCar {
        vehicle,
        bay,
        center: [b.center[0] + dx, b.center[1] + dy],
        yaw,
    }
}
