//! Ray-primitive intersection: a bounded ground plane, oriented boxes, vertical cylinders and
//! axis-aligned ellipsoids.
//!
//! Every `intersect` returns the first *front-facing* hit with `t_min < t < t_max` (the ray
//! enters the surface there), its distance along the unit direction and the outward normal. A ray
//! that starts inside a solid leaves it without a hit, which is what a LiDAR inside a bush sees.

use lts_core::Aabb;
use nalgebra::Vector3;

/// A 3-D vector in double precision.
pub type Vec3 = Vector3<f64>;

/// A ray: an origin and a unit direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Where the ray starts.
    pub origin: Vec3,
    /// Unit direction.
    pub dir: Vec3,
}

impl Ray {
    /// A ray from `origin` along `dir` (normalised here).
    pub fn new(origin: Vec3, dir: Vec3) -> Self {
        Self {
            origin,
            dir: dir.normalize(),
        }
    }

    /// The point at distance `t`.
    pub fn at(&self, t: f64) -> Vec3 {
        self.origin + self.dir * t
    }
}

/// Where a ray meets a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance from the ray origin (the direction is a unit vector).
    pub t: f64,
    /// Outward unit normal of the surface at the hit.
    pub normal: Vec3,
}

/// A box of half-extents `half` centred on `center`, turned by `yaw` about the vertical axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientedBox {
    /// Centre of the box.
    pub center: Vec3,
    /// Half-extents along the box's own x, y, z axes.
    pub half: Vec3,
    /// Rotation about z, radians (the box's x axis is at angle `yaw` from the frame's x axis).
    pub yaw: f64,
    cos: f64,
    sin: f64,
}

impl OrientedBox {
    /// A box with centre, half-extents and yaw.
    pub fn new(center: Vec3, half: Vec3, yaw: f64) -> Self {
        Self {
            center,
            half,
            yaw,
            cos: yaw.cos(),
            sin: yaw.sin(),
        }
    }

    /// A box standing on `z0` with footprint centre `(x, y)`, size `(sx, sy)` and height `h`.
    pub fn standing(x: f64, y: f64, z0: f64, size: [f64; 3], yaw: f64) -> Self {
        Self::new(
            Vec3::new(x, y, z0 + size[2] / 2.0),
            Vec3::new(size[0] / 2.0, size[1] / 2.0, size[2] / 2.0),
            yaw,
        )
    }

    fn local_of(&self, v: Vec3) -> Vec3 {
        Vec3::new(
            self.cos * v.x + self.sin * v.y,
            -self.sin * v.x + self.cos * v.y,
            v.z,
        )
    }

    fn frame_of(&self, v: Vec3) -> Vec3 {
        Vec3::new(
            self.cos * v.x - self.sin * v.y,
            self.sin * v.x + self.cos * v.y,
            v.z,
        )
    }

    fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let o = self.local_of(ray.origin - self.center);
        let d = self.local_of(ray.dir);
        let mut t_enter = f64::NEG_INFINITY;
        let mut t_exit = f64::INFINITY;
        let mut axis = 0usize;
        let mut sign = 0.0;
        for k in 0..3 {
            let (ok, dk, hk) = (o[k], d[k], self.half[k]);
            if dk.abs() < 1e-15 {
                if ok.abs() > hk {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / dk;
            let mut t0 = (-hk - ok) * inv;
            let mut t1 = (hk - ok) * inv;
            if t0 > t1 {
                std::mem::swap(&mut t0, &mut t1);
            }
            if t0 > t_enter {
                // Entering through the face whose outward normal opposes the direction.
                t_enter = t0;
                axis = k;
                sign = -dk.signum();
            }
            t_exit = t_exit.min(t1);
            if t_enter > t_exit {
                return None;
            }
        }
        if !(t_enter > t_min && t_enter < t_max) {
            return None;
        }
        let mut n = Vec3::zeros();
        n[axis] = sign;
        Some(Hit {
            t: t_enter,
            normal: self.frame_of(n),
        })
    }

    fn distance(&self, p: Vec3) -> f64 {
        let q = self.local_of(p - self.center);
        let d = q.abs() - self.half;
        let outside = d.map(|v| v.max(0.0)).norm();
        let inside = d.x.max(d.y).max(d.z).min(0.0);
        (outside + inside).abs()
    }

    fn bounds(&self) -> Aabb {
        let ex = self.cos.abs() * self.half.x + self.sin.abs() * self.half.y;
        let ey = self.sin.abs() * self.half.x + self.cos.abs() * self.half.y;
        let c = self.center;
        Aabb {
            min: [c.x - ex, c.y - ey, c.z - self.half.z],
            max: [c.x + ex, c.y + ey, c.z + self.half.z],
        }
    }
}

/// A vertical cylinder with flat caps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerticalCylinder {
    /// Axis position (x, y).
    pub center: [f64; 2],
    /// Radius.
    pub radius: f64,
    /// Bottom cap height.
    pub z_min: f64,
    /// Top cap height.
    pub z_max: f64,
}

impl VerticalCylinder {
    fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let ox = ray.origin.x - self.center[0];
        let oy = ray.origin.y - self.center[1];
        let (dx, dy, dz) = (ray.dir.x, ray.dir.y, ray.dir.z);
        let r2 = self.radius * self.radius;
        let mut best: Option<Hit> = None;
        let mut consider = |t: f64, n: Vec3| {
            if t > t_min && t < t_max && n.dot(&ray.dir) < 0.0 && best.is_none_or(|b| t < b.t) {
                best = Some(Hit { t, normal: n });
            }
        };
        let a = dx * dx + dy * dy;
        if a > 1e-18 {
            let b = 2.0 * (ox * dx + oy * dy);
            let c = ox * ox + oy * oy - r2;
            let disc = b * b - 4.0 * a * c;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                let q = -0.5 * (b + if b >= 0.0 { sq } else { -sq });
                let (t0, t1) = if q != 0.0 { (q / a, c / q) } else { (0.0, 0.0) };
                for t in [t0, t1] {
                    let z = ray.origin.z + t * dz;
                    if z >= self.z_min && z <= self.z_max {
                        let n = Vec3::new(ox + t * dx, oy + t * dy, 0.0) / self.radius;
                        consider(t, n);
                    }
                }
            }
        }
        if dz.abs() > 1e-15 {
            for (zc, nz) in [(self.z_max, 1.0), (self.z_min, -1.0)] {
                let t = (zc - ray.origin.z) / dz;
                let (px, py) = (ox + t * dx, oy + t * dy);
                if px * px + py * py <= r2 {
                    consider(t, Vec3::new(0.0, 0.0, nz));
                }
            }
        }
        best
    }

    fn distance(&self, p: Vec3) -> f64 {
        let lat =
            ((p.x - self.center[0]).powi(2) + (p.y - self.center[1]).powi(2)).sqrt() - self.radius;
        let vert = (self.z_min - p.z).max(p.z - self.z_max);
        let outside = (lat.max(0.0).powi(2) + vert.max(0.0).powi(2)).sqrt();
        let inside = lat.max(vert).min(0.0);
        (outside + inside).abs()
    }

    fn bounds(&self) -> Aabb {
        Aabb {
            min: [
                self.center[0] - self.radius,
                self.center[1] - self.radius,
                self.z_min,
            ],
            max: [
                self.center[0] + self.radius,
                self.center[1] + self.radius,
                self.z_max,
            ],
        }
    }
}

/// An axis-aligned ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipsoid {
    /// Centre.
    pub center: Vec3,
    /// Semi-axes along x, y, z.
    pub radii: Vec3,
}

impl Ellipsoid {
    fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let o = (ray.origin - self.center).component_div(&self.radii);
        let d = ray.dir.component_div(&self.radii);
        let a = d.dot(&d);
        let b = 2.0 * o.dot(&d);
        let c = o.dot(&o) - 1.0;
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 || c < 0.0 {
            // Missed, or the origin is inside (no entering hit).
            return None;
        }
        let sq = disc.sqrt();
        let q = -0.5 * (b + if b >= 0.0 { sq } else { -sq });
        if q == 0.0 {
            return None;
        }
        let t = (q / a).min(c / q);
        if !(t > t_min && t < t_max) {
            return None;
        }
        let p = ray.at(t) - self.center;
        let n = p
            .component_div(&self.radii.component_mul(&self.radii))
            .normalize();
        Some(Hit { t, normal: n })
    }

    fn distance(&self, p: Vec3) -> f64 {
        let k = (p - self.center).component_div(&self.radii).norm();
        ((k - 1.0) * self.radii.min()).abs()
    }

    fn bounds(&self) -> Aabb {
        let (c, r) = (self.center, self.radii);
        Aabb {
            min: [c.x - r.x, c.y - r.y, c.z - r.z],
            max: [c.x + r.x, c.y + r.y, c.z + r.z],
        }
    }
}

/// One geometric primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// The plane z = 0 within `[min, max]` in x and y, seen from above.
    Ground {
        /// Smallest x, y.
        min: [f64; 2],
        /// Largest x, y.
        max: [f64; 2],
    },
    /// An oriented box.
    Box(OrientedBox),
    /// A vertical cylinder.
    Cylinder(VerticalCylinder),
    /// An axis-aligned ellipsoid.
    Ellipsoid(Ellipsoid),
}

impl Shape {
    /// The first entering hit with `t_min < t < t_max`, if any.
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        match self {
            Shape::Ground { min, max } => {
                let dz = ray.dir.z;
                if dz >= 0.0 || ray.origin.z <= 0.0 {
                    return None;
                }
                let t = -ray.origin.z / dz;
                if !(t > t_min && t < t_max) {
                    return None;
                }
                let p = ray.at(t);
                (p.x >= min[0] && p.x <= max[0] && p.y >= min[1] && p.y <= max[1]).then_some(Hit {
                    t,
                    normal: Vec3::z(),
                })
            }
            Shape::Box(b) => b.intersect(ray, t_min, t_max),
            Shape::Cylinder(c) => c.intersect(ray, t_min, t_max),
            Shape::Ellipsoid(e) => e.intersect(ray, t_min, t_max),
        }
    }

    /// Distance from `p` to the surface (exact for the plane, boxes and cylinders; for
    /// ellipsoids a scaled-radius approximation, exact on the surface).
    pub fn distance_to_surface(&self, p: Vec3) -> f64 {
        match self {
            Shape::Ground { min, max } => {
                let dx = (min[0] - p.x).max(p.x - max[0]).max(0.0);
                let dy = (min[1] - p.y).max(p.y - max[1]).max(0.0);
                (dx * dx + dy * dy + p.z * p.z).sqrt()
            }
            Shape::Box(b) => b.distance(p),
            Shape::Cylinder(c) => c.distance(p),
            Shape::Ellipsoid(e) => e.distance(p),
        }
    }

    /// The axis-aligned bounds.
    pub fn bounds(&self) -> Aabb {
        match self {
            Shape::Ground { min, max } => Aabb {
                min: [min[0], min[1], 0.0],
                max: [max[0], max[1], 0.0],
            },
            Shape::Box(b) => b.bounds(),
            Shape::Cylinder(c) => c.bounds(),
            Shape::Ellipsoid(e) => e.bounds(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(az_deg: f64, el_deg: f64) -> Vec3 {
        let (az, el) = (az_deg.to_radians(), el_deg.to_radians());
        Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
    }

    #[test]
    fn plane_range_is_height_over_sine_of_depression() {
        let ground = Shape::Ground {
            min: [-1000.0, -1000.0],
            max: [1000.0, 1000.0],
        };
        let h = 1.8;
        for el in [-30.67, -20.0, -10.0, -5.0, -1.33] {
            for az in [0.0, 37.0, 123.4, 270.0] {
                let ray = Ray::new(Vec3::new(3.0, -2.0, h), dir(az, el));
                let hit = ground.intersect(&ray, 0.0, 1e9).unwrap();
                let expected = h / (-el.to_radians()).sin();
                assert!((hit.t - expected).abs() < 1e-9, "{el} {az}");
                assert!(ray.at(hit.t).z.abs() < 1e-12);
            }
        }
        // Looking up never hits the ground.
        let up = Ray::new(Vec3::new(0.0, 0.0, h), dir(0.0, 5.0));
        assert!(ground.intersect(&up, 0.0, 1e9).is_none());
    }

    #[test]
    fn cylinder_range_matches_chord_geometry() {
        let (d, r) = (10.0, 0.5);
        let cyl = Shape::Cylinder(VerticalCylinder {
            center: [d, 0.0],
            radius: r,
            z_min: 0.0,
            z_max: 8.0,
        });
        for az_deg in [0.0f64, 1.0, 2.0, -2.5] {
            let a: f64 = az_deg.to_radians();
            let ray = Ray::new(Vec3::new(0.0, 0.0, 1.8), dir(az_deg, 0.0));
            let hit = cyl.intersect(&ray, 0.0, 100.0).unwrap();
            let expected = d * a.cos() - (r * r - d * d * a.sin().powi(2)).sqrt();
            assert!(
                (hit.t - expected).abs() < 1e-9,
                "{az_deg}: {} vs {expected}",
                hit.t
            );
            assert!(hit.normal.dot(&ray.dir) < 0.0);
        }
        // Tilted ray: the horizontal range scales by cos(elevation).
        let el: f64 = 10.0f64.to_radians();
        let ray = Ray::new(Vec3::new(0.0, 0.0, 1.8), dir(0.0, 10.0));
        let hit = cyl.intersect(&ray, 0.0, 100.0).unwrap();
        assert!((hit.t - (d - r) / el.cos()).abs() < 1e-9);
        // Beside the cylinder: miss.
        let miss = Ray::new(Vec3::new(0.0, 0.0, 1.8), dir(5.0, 0.0));
        assert!(cyl.intersect(&miss, 0.0, 100.0).is_none());
        // Over the top: hits the cap when descending onto it.
        let down = Ray::new(Vec3::new(d, 0.0, 20.0), -Vec3::z());
        let hit = cyl.intersect(&down, 0.0, 100.0).unwrap();
        assert!((hit.t - 12.0).abs() < 1e-12);
        assert_eq!(hit.normal, Vec3::z());
    }

    #[test]
    fn box_with_yaw_and_ellipsoid() {
        // A wall 1 m thick whose near face is the plane x = 5, turned by 90 degrees around its
        // centre (its local x axis along the frame's y).
        let b = Shape::Box(OrientedBox::new(
            Vec3::new(5.5, 0.0, 2.0),
            Vec3::new(10.0, 0.5, 2.0),
            std::f64::consts::FRAC_PI_2,
        ));
        for az in [0.0f64, 20.0, -40.0] {
            let ray = Ray::new(Vec3::new(0.0, 0.0, 1.0), dir(az, 0.0));
            let hit = b.intersect(&ray, 0.0, 100.0).unwrap();
            assert!((hit.t - 5.0 / az.to_radians().cos()).abs() < 1e-9);
            assert!((hit.normal - Vec3::new(-1.0, 0.0, 0.0)).norm() < 1e-12);
        }
        assert!(b.distance_to_surface(Vec3::new(3.0, 0.0, 1.0)) - 2.0 < 1e-12);
        let e = Shape::Ellipsoid(Ellipsoid {
            center: Vec3::new(10.0, 0.0, 5.0),
            radii: Vec3::new(2.0, 3.0, 1.5),
        });
        let ray = Ray::new(Vec3::new(0.0, 0.0, 5.0), Vec3::x());
        assert!((e.intersect(&ray, 0.0, 100.0).unwrap().t - 8.0).abs() < 1e-12);
        let inside = Ray::new(Vec3::new(10.0, 0.0, 5.0), Vec3::x());
        assert!(e.intersect(&inside, 0.0, 100.0).is_none());
    }
}
