//! The second scene generator: a city street, independent of the parking lot's layout and object
//! shapes, so that a network trained on lots can be tested on a place no lot resembles.
//!
//! Site frame: x along the street (`width_m` long), y across it (`length_m` from the back of one
//! row of buildings to the back of the other), z up, road at z = 0. Across the street, from
//! y = 0: buildings (`building_depth_m` deep, each set back a little), a raised sidewalk, a lane
//! of parallel parking (on one or both sides), the carriageway, and the same mirrored. What
//! stays: façades with balconies and awnings, street trees (round or conical crowns), lamps (tall
//! masts or short lanterns), sign posts, bollards, benches, bins, bus shelters, bike racks. What
//! changes from session to session: the parked vehicles (compacts, saloons, estates, vans,
//! delivery trucks, motorbikes, each shaped here, not by the lot's fleet), pedestrians walking in
//! twos or alone, cyclists in the carriageway, bicycles at the racks, and the trees' season.
//!
//! Nothing here is drawn the way [`crate::site`] draws it; the two share only the ray caster,
//! the sensor and the recording formats.

use std::f64::consts::PI;

use lts_core::rng::{SplitMix64, hash_seed};

use crate::SimError;
use crate::class::Class;
use crate::config::SimConfig;
use crate::geometry::{Ellipsoid, OrientedBox, Shape, Vec3, VerticalCylinder};
use crate::scene::Primitive;
use crate::sessions::{SessionPlan, SessionScene, leaf_fraction, scene_of};
use crate::site::{ObjectKind, SceneObject};
use crate::trajectory::{Trajectory, poses_along};

/// Height of the sidewalks above the road, metres.
pub const SIDEWALK_HEIGHT_M: f64 = 0.14;
/// Width of a parallel-parking lane, metres.
pub const PARKING_LANE_M: f64 = 2.2;
/// Narrowest carriageway, metres.
pub const CARRIAGEWAY_MIN_M: f64 = 6.0;

const VEHICLE_BASE: u32 = 100_000;
const PERSON_BASE: u32 = 200_000;
const BIKE_BASE: u32 = 300_000;

/// One side of the street (south: small y; north: large y).
#[derive(Debug, Clone, PartialEq)]
pub struct Side {
    /// y of the façade line (the back of the sidewalk).
    pub facade_y: f64,
    /// y of the kerb (the sidewalk's road edge).
    pub kerb_y: f64,
    /// Whether a parking lane runs along this kerb.
    pub parking: bool,
    /// x ranges along the kerb where no vehicle parks (bus stops, side streets).
    pub no_parking: Vec<[f64; 2]>,
    /// Bike racks: the x of each rack's first hoop.
    pub racks: Vec<f64>,
}

impl Side {
    /// +1 when the road lies towards larger y from this side's kerb, -1 otherwise.
    fn toward_road(&self) -> f64 {
        if self.kerb_y > self.facade_y {
            1.0
        } else {
            -1.0
        }
    }
}

/// A generated street: what stays, and where things may come and go.
#[derive(Debug, Clone, PartialEq)]
pub struct Street {
    /// Length along x, metres.
    pub length_m: f64,
    /// Extent across (y), metres.
    pub width_m: f64,
    /// Both sides, south first.
    pub sides: [Side; 2],
    /// Centre line of the carriageway (y).
    pub centre_y: f64,
    /// Width of the carriageway, metres.
    pub carriageway_m: f64,
    /// Everything present in every session (trees at full leaf).
    pub objects: Vec<SceneObject>,
}

fn slab(x: f64, y: f64, z0: f64, size: [f64; 3], yaw: f64, class: Class, inst: u32) -> Primitive {
    Primitive::solid(
        Shape::Box(OrientedBox::standing(x, y, z0, size, yaw)),
        class,
        inst,
    )
}

fn post(c: [f64; 2], radius: f64, z: [f64; 2], class: Class, inst: u32) -> Primitive {
    Primitive::solid(
        Shape::Cylinder(VerticalCylinder {
            center: c,
            radius,
            z_min: z[0],
            z_max: z[1],
        }),
        class,
        inst,
    )
}

fn blob(c: [f64; 3], r: [f64; 3], class: Class, inst: u32) -> Primitive {
    Primitive::solid(
        Shape::Ellipsoid(Ellipsoid {
            center: Vec3::new(c[0], c[1], c[2]),
            radii: Vec3::new(r[0], r[1], r[2]),
        }),
        class,
        inst,
    )
}

fn object(
    instance: u32,
    kind: ObjectKind,
    position: [f64; 2],
    parts: Vec<Primitive>,
) -> SceneObject {
    SceneObject {
        instance,
        kind,
        position,
        yaw: 0.0,
        parts,
    }
}

/// Counts instance ids up from 1.
struct Ids(u32);

impl Ids {
    fn next(&mut self) -> u32 {
        self.0 += 1;
        self.0
    }
}

/// The row of buildings of one side: frontages of random width and height set back from the
/// façade line, gaps for alleys and one side street, balconies and shop awnings on some.
fn buildings(
    rng: &mut SplitMix64,
    side: &Side,
    depth: f64,
    length: f64,
    skip: Option<[f64; 2]>,
    ids: &mut Ids,
) -> Vec<SceneObject> {
    let out_dir = side.toward_road();
    let mut out = Vec::new();
    let mut x = rng.range(0.0, 3.0);
    while x < length - 4.0 {
        let w = rng.range(7.0, 18.0).min(length - x);
        if let Some([a, b]) = skip
            && x + w > a
            && x < b
        {
            x = b + rng.range(0.5, 2.0);
            continue;
        }
        let h = rng.range(6.0, 22.0);
        let setback = if rng.chance(0.4) {
            rng.range(0.2, 1.5)
        } else {
            0.0
        };
        let front = side.facade_y - out_dir * setback;
        let d = (depth - setback).max(3.0);
        let cy = front - out_dir * d / 2.0;
        let inst = ids.next();
        let mut parts = vec![slab(
            x + w / 2.0,
            cy,
            0.0,
            [w, d, h],
            0.0,
            Class::Building,
            inst,
        )];
        if rng.chance(0.5) && h > 7.0 {
            // Balconies on every floor above the first: solid parapets that stand out.
            let n = ((w - 1.0) / 3.6).floor().max(1.0) as usize;
            let deep = rng.range(0.8, 1.3);
            let mut z = 3.2;
            while z + 1.2 < h {
                for k in 0..n {
                    let bx = x + (k as f64 + 0.5) * w / n as f64;
                    parts.push(slab(
                        bx,
                        front + out_dir * deep / 2.0,
                        z,
                        [2.4, deep, 1.0],
                        0.0,
                        Class::Building,
                        inst,
                    ));
                }
                z += rng.range(2.9, 3.3);
            }
        }
        if rng.chance(0.45) {
            // A shop awning over the sidewalk.
            let deep = rng.range(1.2, 2.0);
            parts.push(slab(
                x + w / 2.0,
                front + out_dir * deep / 2.0,
                rng.range(2.5, 3.0),
                [w * 0.85, deep, 0.12],
                0.0,
                Class::Building,
                inst,
            ));
        }
        out.push(object(inst, ObjectKind::Building, [x + w / 2.0, cy], parts));
        x += w;
        if rng.chance(0.18) {
            // An alley closed by a wall.
            let gap = rng.range(2.5, 6.0);
            let inst = ids.next();
            out.push(object(
                inst,
                ObjectKind::Fence,
                [x + gap / 2.0, front - out_dir * 2.0],
                vec![slab(
                    x + gap / 2.0,
                    side.facade_y - out_dir * 2.0,
                    0.0,
                    [gap, 0.25, 2.2],
                    0.0,
                    Class::Fence,
                    inst,
                )],
            ));
            x += gap;
        }
    }
    out
}

/// A street tree: a trunk and either one conical crown (three stacked blobs, narrowing) or a
/// round one made of a few overlapping blobs.
fn street_tree(rng: &mut SplitMix64, p: [f64; 2], conical: bool, inst: u32) -> SceneObject {
    let trunk = rng.range(1.8, 2.6);
    let mut parts = vec![post(
        p,
        rng.range(0.1, 0.2),
        [0.0, trunk + 1.0],
        Class::Trunk,
        inst,
    )];
    if conical {
        let r = rng.range(1.3, 1.9);
        for (k, f) in [1.0f64, 0.72, 0.42].into_iter().enumerate() {
            parts.push(blob(
                [p[0], p[1], trunk + 0.6 + k as f64 * 1.5 * f.sqrt()],
                [r * f, r * f, 1.2 * f.max(0.6)],
                Class::Vegetation,
                inst,
            ));
        }
    } else {
        let r = rng.range(1.6, 2.6);
        for _ in 0..4 {
            let a = rng.range(0.0, 2.0 * PI);
            let off = r * 0.4;
            parts.push(blob(
                [
                    p[0] + off * a.cos(),
                    p[1] + off * a.sin(),
                    trunk + r * rng.range(0.7, 1.0),
                ],
                [r * 0.7, r * 0.7, r * 0.6],
                Class::Vegetation,
                inst,
            ));
        }
    }
    for part in parts.iter_mut().skip(1) {
        part.porosity = 0.15;
    }
    object(inst, ObjectKind::Tree, p, parts)
}

/// A lamp: a tall mast whose arm reaches over the road, or a short lantern with a globe.
fn lamp(p: [f64; 2], toward: f64, tall: bool, inst: u32) -> SceneObject {
    let parts = if tall {
        vec![
            post(p, 0.1, [0.0, 8.0], Class::Pole, inst),
            slab(
                p[0],
                p[1] + toward * 0.9,
                7.8,
                [0.08, 1.8, 0.08],
                0.0,
                Class::Pole,
                inst,
            ),
            slab(
                p[0],
                p[1] + toward * 1.8,
                7.6,
                [0.35, 0.6, 0.2],
                0.0,
                Class::Pole,
                inst,
            ),
        ]
    } else {
        vec![
            post(p, 0.13, [0.0, 0.8], Class::Pole, inst),
            post(p, 0.07, [0.8, 4.0], Class::Pole, inst),
            blob([p[0], p[1], 4.3], [0.28, 0.28, 0.32], Class::Pole, inst),
        ]
    };
    object(inst, ObjectKind::LightPole, p, parts)
}

fn sign(p: [f64; 2], inst: u32) -> SceneObject {
    object(
        inst,
        ObjectKind::LightPole,
        p,
        vec![
            post(p, 0.035, [0.0, 2.7], Class::Pole, inst),
            slab(p[0], p[1], 2.0, [0.65, 0.04, 0.65], 0.0, Class::Pole, inst),
        ],
    )
}

fn bench(p: [f64; 2], toward: f64, inst: u32) -> SceneObject {
    let back = p[1] - toward * 0.25;
    object(
        inst,
        ObjectKind::Furniture,
        p,
        vec![
            slab(
                p[0] - 0.8,
                p[1],
                0.0,
                [0.08, 0.45, 0.42],
                0.0,
                Class::Furniture,
                inst,
            ),
            slab(
                p[0] + 0.8,
                p[1],
                0.0,
                [0.08, 0.45, 0.42],
                0.0,
                Class::Furniture,
                inst,
            ),
            slab(
                p[0],
                p[1],
                0.42,
                [1.8, 0.5, 0.06],
                0.0,
                Class::Furniture,
                inst,
            ),
            slab(
                p[0],
                back,
                0.5,
                [1.8, 0.06, 0.45],
                0.0,
                Class::Furniture,
                inst,
            ),
        ],
    )
}

fn shelter(p: [f64; 2], toward: f64, inst: u32) -> SceneObject {
    let back = p[1] - toward * 0.7;
    object(
        inst,
        ObjectKind::Furniture,
        p,
        vec![
            slab(
                p[0],
                p[1],
                2.4,
                [3.8, 1.6, 0.1],
                0.0,
                Class::Furniture,
                inst,
            ),
            slab(
                p[0],
                back,
                0.1,
                [3.6, 0.04, 2.2],
                0.0,
                Class::Furniture,
                inst,
            ),
            slab(
                p[0] - 1.8,
                p[1] - toward * 0.3,
                0.1,
                [0.04, 0.8, 2.2],
                0.0,
                Class::Furniture,
                inst,
            ),
            post(
                [p[0] + 1.85, p[1] + toward * 0.7],
                0.05,
                [0.0, 2.4],
                Class::Furniture,
                inst,
            ),
        ],
    )
}

/// Builds the street of `config`: its seed decides everything.
pub fn generate_street(config: &SimConfig) -> Result<Street, SimError> {
    config.validate()?;
    let mut rng = SplitMix64::new_mixed(hash_seed(&[config.seed, 0x57ee7]));
    let (length, width) = (config.width_m, config.length_m);
    let depth = config.building_depth_m;
    let corridor = width - 2.0 * depth;
    let walk = [rng.range(2.6, 4.5), rng.range(2.6, 4.5)];
    let parking = [true, rng.chance(0.7)];
    let lanes: f64 = parking.iter().filter(|&&p| p).count() as f64 * PARKING_LANE_M;
    let carriageway = corridor - walk[0] - walk[1] - lanes;
    if carriageway < CARRIAGEWAY_MIN_M || length < 30.0 {
        return Err(SimError::Config(format!(
            "a street needs at least 30 m of length and {:.1} m between its façades (length_m - 2 x building_depth_m); it has {length} m and {corridor:.1} m",
            walk[0] + walk[1] + 2.0 * PARKING_LANE_M + CARRIAGEWAY_MIN_M
        )));
    }
    let south = Side {
        facade_y: depth,
        kerb_y: depth + walk[0],
        parking: parking[0],
        no_parking: Vec::new(),
        racks: Vec::new(),
    };
    let north = Side {
        facade_y: width - depth,
        kerb_y: width - depth - walk[1],
        parking: parking[1],
        no_parking: Vec::new(),
        racks: Vec::new(),
    };
    let lane_s = if parking[0] { PARKING_LANE_M } else { 0.0 };
    let centre_y = south.kerb_y + lane_s + carriageway / 2.0;
    let mut sides = [south, north];
    let mut ids = Ids(0);
    let mut objects = vec![object(
        0,
        ObjectKind::Ground,
        [length / 2.0, width / 2.0],
        vec![Primitive::solid(
            Shape::Ground {
                min: [-40.0, -40.0],
                max: [length + 40.0, width + 40.0],
            },
            Class::Ground,
            0,
        )],
    )];

    // One side street opens on a random side, away from the ends.
    let side_street = (length > 60.0).then(|| {
        let w = rng.range(9.0, 13.0);
        let x = rng.range(0.3 * length, 0.7 * length - w);
        (rng.below(2), [x, x + w])
    });
    for (k, side) in sides.iter_mut().enumerate() {
        let t = side.toward_road();
        let skip = side_street.and_then(|(s, r)| (s == k).then_some(r));
        let inst = ids.next();
        let walk_w = (side.kerb_y - side.facade_y).abs();
        let cy = (side.kerb_y + side.facade_y) / 2.0 - t * 0.01;
        let mut slabs = Vec::new();
        let mut add = |x0: f64, x1: f64| {
            if x1 > x0 {
                slabs.push(slab(
                    (x0 + x1) / 2.0,
                    cy,
                    0.0,
                    [x1 - x0, walk_w + 0.02, SIDEWALK_HEIGHT_M],
                    0.0,
                    Class::Ground,
                    inst,
                ));
            }
        };
        match skip {
            Some([a, b]) => {
                add(-5.0, a);
                add(b, length + 5.0);
                side.no_parking.push([a - 2.0, b + 2.0]);
            }
            None => add(-5.0, length + 5.0),
        }
        objects.push(object(inst, ObjectKind::Ground, [length / 2.0, cy], slabs));
        objects.extend(buildings(&mut rng, side, depth, length, skip, &mut ids));
    }

    // Street furniture, side by side, each kept out of the others' way.
    let mut taken: Vec<[f64; 2]> = Vec::new();
    let free = |p: [f64; 2], r: f64, taken: &mut Vec<[f64; 2]>| {
        let ok = taken.iter().all(|q| (q[0] - p[0]).hypot(q[1] - p[1]) > r);
        if ok {
            taken.push(p);
        }
        ok
    };
    let in_gap = |side: &Side, x: f64| side.no_parking.iter().any(|r| x > r[0] && x < r[1]);
    let conical = rng.chance(0.5);
    let tall_lamps = rng.chance(0.5);
    let tree_step = rng.range(7.0, 11.0);
    let lamp_step = rng.range(18.0, 28.0);
    for (k, side) in sides.clone().into_iter().enumerate() {
        let t = side.toward_road();
        let near_kerb = side.kerb_y - t * 0.7;
        let mid_walk = (side.kerb_y + side.facade_y) / 2.0;
        // Trees in a row near the kerb, some places left empty.
        let mut x = rng.range(2.0, tree_step);
        while x < length - 2.0 && config.trees > 0 {
            let p = [x + rng.range(-0.5, 0.5), near_kerb - t * 0.2];
            if !in_gap(&side, x) && rng.chance(0.85) && free(p, 2.0, &mut taken) {
                let inst = ids.next();
                objects.push(street_tree(&mut rng, p, conical, inst));
            }
            x += tree_step;
        }
        // Lamps, staggered between the two sides.
        let mut x = rng.range(3.0, lamp_step) + k as f64 * lamp_step / 2.0;
        while x < length - 2.0 && config.light_poles > 0 {
            let p = [x, side.kerb_y - t * 0.35];
            if !in_gap(&side, x) && free(p, 1.0, &mut taken) {
                let inst = ids.next();
                objects.push(lamp(p, t, tall_lamps, inst));
            }
            x += lamp_step;
        }
        // A bus shelter on one side, a no-parking bay in front of it.
        if k == rng.below(2) {
            let x = rng.range(10.0, length - 10.0);
            let p = [x, near_kerb - t * 0.6];
            if !in_gap(&side, x) && free(p, 3.0, &mut taken) {
                let inst = ids.next();
                objects.push(shelter(p, t, inst));
                sides[k].no_parking.push([x - 8.0, x + 8.0]);
            }
        }
        for _ in 0..rng.below(4) + 2 {
            let p = [rng.range(3.0, length - 3.0), mid_walk];
            if free(p, 2.5, &mut taken) {
                let inst = ids.next();
                objects.push(bench(p, t, inst));
            }
        }
        for _ in 0..rng.below(4) + 3 {
            let p = [rng.range(2.0, length - 2.0), near_kerb];
            if free(p, 1.2, &mut taken) {
                let inst = ids.next();
                objects.push(object(
                    inst,
                    ObjectKind::Furniture,
                    p,
                    vec![post(p, 0.28, [0.0, 0.95], Class::Furniture, inst)],
                ));
            }
        }
        for _ in 0..rng.below(5) + 2 {
            let p = [rng.range(2.0, length - 2.0), side.kerb_y - t * 0.3];
            if free(p, 1.0, &mut taken) {
                let inst = ids.next();
                objects.push(sign(p, inst));
            }
        }
        if rng.chance(0.6) {
            // A row of bollards at a crossing.
            let x0 = rng.range(5.0, length - 12.0);
            let inst = ids.next();
            let parts = (0..6)
                .map(|i| {
                    post(
                        [x0 + i as f64 * 1.4, side.kerb_y - t * 0.25],
                        0.1,
                        [0.0, 0.9],
                        Class::Pole,
                        inst,
                    )
                })
                .collect();
            objects.push(object(
                inst,
                ObjectKind::LightPole,
                [x0 + 3.5, side.kerb_y],
                parts,
            ));
            sides[k].no_parking.push([x0 - 3.0, x0 + 10.0]);
        }
        if config.bicycles > 0 {
            let x0 = rng.range(4.0, length - 8.0);
            let p = [x0 + 2.0, mid_walk];
            if free(p, 3.0, &mut taken) {
                let inst = ids.next();
                let parts = (0..5)
                    .map(|i| {
                        slab(
                            x0 + i as f64 * 0.9,
                            mid_walk,
                            0.0,
                            [0.05, 0.7, 0.8],
                            0.0,
                            Class::Furniture,
                            inst,
                        )
                    })
                    .collect();
                objects.push(object(inst, ObjectKind::Furniture, p, parts));
                sides[k].racks.push(x0);
            }
        }
    }
    Ok(Street {
        length_m: length,
        width_m: width,
        sides,
        centre_y,
        carriageway_m: carriageway,
        objects,
    })
}

/// The vehicle types of the street, each with its own outline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Vehicle {
    Compact,
    Saloon,
    Estate,
    Van,
    Truck,
    Motorbike,
}

impl Vehicle {
    fn draw(rng: &mut SplitMix64) -> Vehicle {
        match rng.below(20) {
            0..=5 => Vehicle::Compact,
            6..=10 => Vehicle::Saloon,
            11..=13 => Vehicle::Estate,
            14..=16 => Vehicle::Van,
            17 => Vehicle::Truck,
            _ => Vehicle::Motorbike,
        }
    }

    /// Length and width, metres.
    fn size(self) -> (f64, f64) {
        match self {
            Vehicle::Compact => (3.7, 1.7),
            Vehicle::Saloon => (4.7, 1.82),
            Vehicle::Estate => (4.8, 1.85),
            Vehicle::Van => (5.3, 2.0),
            Vehicle::Truck => (7.0, 2.3),
            Vehicle::Motorbike => (2.0, 0.7),
        }
    }

    /// The vehicle centred at `c` facing +x (`dir` = 1) or -x (`dir` = -1), `s` a size factor.
    fn parts(self, c: [f64; 2], dir: f64, s: f64, inst: u32) -> (Class, Vec<Primitive>) {
        let (l, w) = self.size();
        let (l, w) = (l * s, w * s);
        let at = |f: f64| c[0] + dir * f * l;
        let class = if self == Vehicle::Motorbike {
            Class::Bicycle
        } else {
            Class::Car
        };
        let mut parts = Vec::new();
        if self == Vehicle::Motorbike {
            for f in [-0.35, 0.35] {
                parts.push(slab(at(f), c[1], 0.0, [0.6, 0.14, 0.6], 0.0, class, inst));
            }
            parts.push(slab(
                c[0],
                c[1],
                0.35,
                [1.3 * s, 0.4, 0.55],
                0.0,
                class,
                inst,
            ));
            parts.push(slab(at(0.33), c[1], 0.8, [0.1, 0.7, 0.3], 0.0, class, inst));
            return (class, parts);
        }
        let wheel = 0.62 * s.min(1.1);
        let axle = if self == Vehicle::Truck { 0.36 } else { 0.32 };
        for fx in [-axle, axle] {
            for fy in [-1.0, 1.0] {
                parts.push(slab(
                    at(fx),
                    c[1] + fy * (w / 2.0 - 0.13),
                    0.0,
                    [wheel, 0.24, wheel],
                    0.0,
                    class,
                    inst,
                ));
            }
        }
        match self {
            Vehicle::Compact | Vehicle::Saloon => {
                let top = if self == Vehicle::Compact { 0.92 } else { 0.86 };
                parts.push(slab(c[0], c[1], 0.3, [l, w, top - 0.3], 0.0, class, inst));
                let back = if self == Vehicle::Compact {
                    -0.08
                } else {
                    -0.05
                };
                parts.push(blob(
                    [at(back), c[1], top],
                    [l * 0.3, w * 0.44, 0.55 * s],
                    class,
                    inst,
                ));
            }
            Vehicle::Estate => {
                parts.push(slab(c[0], c[1], 0.3, [l, w, 0.62], 0.0, class, inst));
                parts.push(slab(
                    at(-0.1),
                    c[1],
                    0.92,
                    [l * 0.6, w * 0.9, 0.56],
                    0.0,
                    class,
                    inst,
                ));
                parts.push(blob(
                    [at(0.22), c[1], 0.92],
                    [l * 0.12, w * 0.44, 0.5],
                    class,
                    inst,
                ));
            }
            Vehicle::Van => {
                parts.push(slab(
                    at(-0.1),
                    c[1],
                    0.35,
                    [l * 0.8, w, 1.95 * s],
                    0.0,
                    class,
                    inst,
                ));
                parts.push(slab(
                    at(0.4),
                    c[1],
                    0.35,
                    [l * 0.2, w * 0.96, 0.8],
                    0.0,
                    class,
                    inst,
                ));
            }
            Vehicle::Truck => {
                parts.push(slab(
                    at(-0.13),
                    c[1],
                    0.75,
                    [l * 0.72, w, 2.5 * s],
                    0.0,
                    class,
                    inst,
                ));
                parts.push(slab(
                    at(0.37),
                    c[1],
                    0.45,
                    [l * 0.24, w * 0.95, 2.2 * s],
                    0.0,
                    class,
                    inst,
                ));
            }
            Vehicle::Motorbike => {}
        }
        (class, parts)
    }
}

/// A person: two legs, a torso and a head; `s` scales a child down.
fn person(p: [f64; 2], heading: f64, s: f64, inst: u32) -> Vec<Primitive> {
    let (c, sn) = (heading.cos(), heading.sin());
    let mut parts = Vec::new();
    for f in [-0.1, 0.1] {
        parts.push(post(
            [p[0] - sn * f * s, p[1] + c * f * s],
            0.075 * s,
            [0.0, 0.86 * s],
            Class::Pedestrian,
            inst,
        ));
    }
    let (rx, ry) = (
        (0.14 * c.abs() + 0.21 * sn.abs()) * s,
        (0.21 * c.abs() + 0.14 * sn.abs()) * s,
    );
    parts.push(blob(
        [p[0], p[1], 1.16 * s],
        [rx, ry, 0.34 * s],
        Class::Pedestrian,
        inst,
    ));
    parts.push(blob(
        [p[0], p[1], 1.63 * s],
        [0.1 * s, 0.1 * s, 0.12 * s],
        Class::Pedestrian,
        inst,
    ));
    parts
}

/// A bicycle along x at `p`: two wheels and a frame.
fn cycle(p: [f64; 2], class: Class, inst: u32) -> Vec<Primitive> {
    vec![
        slab(p[0] - 0.52, p[1], 0.0, [0.68, 0.04, 0.68], 0.0, class, inst),
        slab(p[0] + 0.52, p[1], 0.0, [0.68, 0.04, 0.68], 0.0, class, inst),
        slab(p[0], p[1], 0.5, [0.9, 0.05, 0.35], 0.0, class, inst),
    ]
}

/// The drive: along the street in one lane and back in the other, one scan every
/// `scan_spacing_m`, shifted sideways and started a little later in each session.
fn drive(street: &Street, config: &SimConfig, rng: &mut SplitMix64) -> Trajectory {
    let lateral = rng.range(-0.3, 0.3);
    let q = street.carriageway_m / 4.0;
    let (y0, y1) = (street.centre_y - q + lateral, street.centre_y + q + lateral);
    let (x0, x1) = (1.0, street.length_m - 1.0);
    let waypoints = vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]];
    let start = rng.range(0.0, config.scan_spacing_m);
    let poses = poses_along(
        &waypoints,
        start,
        config.scan_spacing_m,
        config.lidar.sensor_height_m,
        0.015,
        rng,
    );
    Trajectory {
        site_from_sensor: poses,
        waypoints,
    }
}

/// Builds the world of session `plan` on `street`: the season, parked vehicles, people, bicycles.
pub fn build_street_session(
    street: &Street,
    plan: &SessionPlan,
    config: &SimConfig,
) -> SessionScene {
    let mut rng = SplitMix64::new_mixed(hash_seed(&[plan.seed, 0x57ee7, 1]));
    let leaf = leaf_fraction(plan.month());
    let mut objects = Vec::with_capacity(street.objects.len() + 64);
    for o in &street.objects {
        let mut o = o.clone();
        if o.kind == ObjectKind::Tree {
            for p in &mut o.parts {
                if let Shape::Ellipsoid(e) = &mut p.shape {
                    e.radii *= 0.75 + 0.25 * leaf;
                    p.porosity = (0.15 + 0.6 * (1.0 - leaf)) as f32;
                }
            }
        }
        objects.push(o);
    }

    // Parallel parking along the kerbs: vehicles nose to tail with gaps, some stretches empty.
    let occupancy = rng.range(0.55, 0.95);
    let mut parked = 0usize;
    for side in &street.sides {
        if !side.parking {
            continue;
        }
        let t = side.toward_road();
        let lane_y = side.kerb_y + t * PARKING_LANE_M / 2.0;
        let mut x = rng.range(0.5, 4.0);
        while x < street.length_m - 2.0 && parked < config.cars {
            let v = Vehicle::draw(&mut rng);
            let s = rng.range(0.93, 1.07);
            let l = v.size().0 * s;
            let blocked = side.no_parking.iter().any(|r| x + l > r[0] && x < r[1]);
            if !blocked && x + l < street.length_m && rng.chance(occupancy) {
                let inst = VEHICLE_BASE + parked as u32;
                let dir = if rng.chance(0.85) { t } else { -t };
                let c = [
                    x + l / 2.0,
                    lane_y + rng.range(-0.15, 0.15) - t * (2.0 - v.size().1 * s).max(0.0) * 0.3,
                ];
                let (class, parts) = v.parts(c, dir, s, inst);
                let kind = if class == Class::Car {
                    ObjectKind::Car
                } else {
                    ObjectKind::Bicycle
                };
                objects.push(object(inst, kind, c, parts));
                parked += 1;
                x += l + rng.range(0.6, 2.5);
            } else {
                x += l + 0.8;
            }
        }
    }

    // Pedestrians on the sidewalks, alone or in twos.
    let mut n = 0usize;
    while n < config.pedestrians {
        let side = &street.sides[rng.below(2)];
        let (a, b) = (side.facade_y, side.kerb_y);
        let y = a + (b - a) * rng.range(0.2, 0.8);
        let x = rng.range(1.0, street.length_m - 1.0);
        let heading = if rng.chance(0.5) { 0.0 } else { PI } + rng.range(-0.4, 0.4);
        let child = rng.chance(0.15);
        let s = if child {
            rng.range(0.6, 0.75)
        } else {
            rng.range(0.92, 1.08)
        };
        let inst = PERSON_BASE + n as u32;
        let mut parts = person([x, y], heading, s, inst);
        for p in &mut parts {
            lift(p, SIDEWALK_HEIGHT_M);
        }
        objects.push(object(inst, ObjectKind::Pedestrian, [x, y], parts));
        n += 1;
        if n < config.pedestrians && rng.chance(0.35) {
            let inst = PERSON_BASE + n as u32;
            let q = [x - heading.sin() * 0.6, y + heading.cos() * 0.6];
            let mut parts = person(q, heading, rng.range(0.92, 1.08), inst);
            for p in &mut parts {
                lift(p, SIDEWALK_HEIGHT_M);
            }
            objects.push(object(inst, ObjectKind::Pedestrian, q, parts));
            n += 1;
        }
    }

    // Cyclists ride by the kerb; bicycles stand at the racks.
    for k in 0..config.bicycles {
        let inst = BIKE_BASE + k as u32;
        if k % 2 == 0 {
            let side = &street.sides[rng.below(2)];
            let t = side.toward_road();
            let lane = if side.parking { PARKING_LANE_M } else { 0.0 };
            let y = side.kerb_y + t * (lane + 0.7);
            let x = rng.range(3.0, street.length_m - 3.0);
            let mut parts = cycle([x, y], Class::Bicycle, inst);
            let rider = person([x, y], 0.0, 0.95, inst);
            // The rider sits: legs hidden in the frame, torso and head raised.
            for mut p in rider.into_iter().skip(2) {
                lift(&mut p, 0.35);
                parts.push(p);
            }
            objects.push(object(inst, ObjectKind::Bicycle, [x, y], parts));
        } else {
            let racks: Vec<(f64, f64)> = street
                .sides
                .iter()
                .flat_map(|s| s.racks.iter().map(|&x| (x, (s.facade_y + s.kerb_y) / 2.0)))
                .collect();
            if racks.is_empty() {
                continue;
            }
            let (x0, y) = racks[rng.below(racks.len())];
            let x = x0 + rng.below(5) as f64 * 0.9;
            // Parked across the rack's hoop, along y.
            let mut parts = cycle([0.0, 0.0], Class::Bicycle, inst);
            for p in &mut parts {
                if let Shape::Box(b) = &mut p.shape {
                    *b = OrientedBox::new(
                        Vec3::new(
                            x - b.center.y + 0.12,
                            y + b.center.x,
                            b.center.z + SIDEWALK_HEIGHT_M,
                        ),
                        b.half,
                        PI / 2.0,
                    );
                }
            }
            objects.push(object(inst, ObjectKind::Bicycle, [x, y], parts));
        }
    }

    let scene = scene_of(&objects, config.grid_cell_m);
    let trajectory = drive(street, config, &mut rng);
    SessionScene {
        plan: plan.clone(),
        objects,
        cars: Vec::new(),
        permanent_cars: 0,
        scene,
        trajectory,
    }
}

/// Raises a primitive by `dz` (people on a sidewalk).
fn lift(p: &mut Primitive, dz: f64) {
    match &mut p.shape {
        Shape::Box(b) => *b = OrientedBox::new(b.center + Vec3::new(0.0, 0.0, dz), b.half, b.yaw),
        Shape::Cylinder(c) => {
            c.z_min += dz;
            c.z_max += dz;
        }
        Shape::Ellipsoid(e) => e.center.z += dz,
        Shape::Ground { .. } => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sessions::plan_sessions;

    #[test]
    fn streets_differ_by_seed_and_keep_their_furniture_out_of_the_road() {
        let config = SimConfig::street();
        let a = generate_street(&config).unwrap();
        let b = generate_street(&SimConfig {
            seed: 2,
            ..config.clone()
        })
        .unwrap();
        assert_ne!(a.objects.len(), 0);
        assert_ne!(a, b);
        // Nothing that stays stands in the carriageway.
        let half = a.carriageway_m / 2.0;
        for o in &a.objects {
            if o.kind == ObjectKind::Ground {
                continue;
            }
            assert!(
                (o.position[1] - a.centre_y).abs() > half,
                "{:?} at {:?} is in the road (centre {}, half width {half})",
                o.kind,
                o.position,
                a.centre_y
            );
        }
    }

    #[test]
    fn sessions_move_the_vehicles_and_keep_the_buildings() {
        let config = SimConfig::street();
        let street = generate_street(&config).unwrap();
        let plans = plan_sessions(&config).unwrap();
        let s0 = build_street_session(&street, &plans[0], &config);
        let s1 = build_street_session(&street, &plans[1], &config);
        let cars = |s: &SessionScene| -> Vec<[f64; 2]> {
            s.objects
                .iter()
                .filter(|o| o.kind == ObjectKind::Car)
                .map(|o| o.position)
                .collect()
        };
        assert!(cars(&s0).len() >= 10, "{} cars", cars(&s0).len());
        assert_ne!(cars(&s0), cars(&s1));
        let buildings = |s: &SessionScene| s.count(ObjectKind::Building);
        assert_eq!(buildings(&s0), buildings(&s1));
        assert_eq!(s0.count(ObjectKind::Pedestrian), config.pedestrians);
        assert!(!s0.trajectory.is_empty());
    }
}
