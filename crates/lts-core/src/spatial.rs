//! Bounding boxes, squared distances, Morton order, and the local frame that keeps f32
//! coordinates precise.

/// An axis-aligned bounding box in f64.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Aabb {
    /// Smallest x, y, z.
    pub min: [f64; 3],
    /// Largest x, y, z.
    pub max: [f64; 3],
}

impl Aabb {
    /// The empty box (min = +inf, max = -inf); growing it by a point gives that point's box.
    pub fn empty() -> Self {
        Self {
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
        }
    }

    /// True when no point was added.
    pub fn is_empty(&self) -> bool {
        self.min[0] > self.max[0]
    }

    /// Grows the box to hold `p`.
    pub fn grow(&mut self, p: [f64; 3]) {
        for ((lo, hi), v) in self.min.iter_mut().zip(self.max.iter_mut()).zip(p) {
            *lo = lo.min(v);
            *hi = hi.max(v);
        }
    }

    /// Grows the box to hold `other`.
    pub fn union(&mut self, other: &Aabb) {
        if !other.is_empty() {
            self.grow(other.min);
            self.grow(other.max);
        }
    }

    /// The box of a set of points.
    pub fn of(points: impl IntoIterator<Item = [f64; 3]>) -> Self {
        let mut b = Self::empty();
        points.into_iter().for_each(|p| b.grow(p));
        b
    }
}

/// An axis-aligned bounding box in f32 (local-frame points), grown axis by axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb32 {
    /// Smallest x, y, z.
    pub min: [f32; 3],
    /// Largest x, y, z.
    pub max: [f32; 3],
}

impl Aabb32 {
    /// The empty box (min = +inf, max = -inf); growing it by a point gives that point's box.
    pub fn empty() -> Self {
        Self {
            min: [f32::INFINITY; 3],
            max: [f32::NEG_INFINITY; 3],
        }
    }

    /// Grows the box to hold `p`, axis by axis (`f32::min` / `f32::max`: NaN is ignored).
    #[inline]
    pub fn grow(&mut self, p: [f32; 3]) {
        for ((lo, hi), v) in self.min.iter_mut().zip(self.max.iter_mut()).zip(p) {
            *lo = lo.min(v);
            *hi = hi.max(v);
        }
    }

    /// The box holding both, axis by axis (with no special case for an empty axis).
    #[inline]
    pub fn union(self, other: Aabb32) -> Self {
        Self {
            min: [0, 1, 2].map(|a| self.min[a].min(other.min[a])),
            max: [0, 1, 2].map(|a| self.max[a].max(other.max[a])),
        }
    }

    /// The box of a set of points.
    pub fn of(points: impl IntoIterator<Item = [f32; 3]>) -> Self {
        let mut b = Self::empty();
        points.into_iter().for_each(|p| b.grow(p));
        b
    }

    /// The longest side (`max - min` over the axes, starting from 0: 0 for an empty box).
    pub fn longest_side(&self) -> f32 {
        (0..3)
            .map(|a| self.max[a] - self.min[a])
            .fold(0.0f32, f32::max)
    }
}

/// Squared distance in f32, evaluated as `(dx*dx + dy*dy) + dz*dz` (no fused multiply-add).
#[inline]
pub fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}

/// A local frame: world coordinates minus an origin, so that f32 keeps millimetres.
///
/// f32 has 24 bits of mantissa: at 5 km from the origin its step is 0.5 mm, at 500 km (UTM
/// northings) 3 cm. Points are stored as `world - origin` in f32, with the origin (f64) kept
/// in the catalog; the origin is a multiple of [`LocalFrame::GRID_M`] so that every session of a
/// site can share it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    /// World coordinates of the local origin.
    pub origin: [f64; 3],
}

impl LocalFrame {
    /// Origins are rounded to this many metres.
    pub const GRID_M: f64 = 1000.0;

    /// A local frame whose origin is `p` rounded to the grid (z is kept at 0).
    pub fn around(p: [f64; 3]) -> Self {
        let r = |v: f64| (v / Self::GRID_M).round() * Self::GRID_M;
        Self {
            origin: [r(p[0]), r(p[1]), 0.0],
        }
    }

    /// The identity frame (origin at zero).
    pub fn identity() -> Self {
        Self { origin: [0.0; 3] }
    }

    /// World to local, in f32.
    pub fn to_local(&self, p: [f64; 3]) -> [f32; 3] {
        [
            (p[0] - self.origin[0]) as f32,
            (p[1] - self.origin[1]) as f32,
            (p[2] - self.origin[2]) as f32,
        ]
    }

    /// Local (f32) back to world (f64).
    pub fn to_world(&self, p: [f32; 3]) -> [f64; 3] {
        [
            p[0] as f64 + self.origin[0],
            p[1] as f64 + self.origin[1],
            p[2] as f64 + self.origin[2],
        ]
    }
}

/// Spreads the low 21 bits of `v` so that two zero bits separate each (for 3-D Morton codes).
fn spread3(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | (x << 32)) & 0x1f00000000ffff;
    x = (x | (x << 16)) & 0x1f0000ff0000ff;
    x = (x | (x << 8)) & 0x100f00f00f00f00f;
    x = (x | (x << 4)) & 0x10c30c30c30c30c3;
    x = (x | (x << 2)) & 0x1249249249249249;
    x
}

/// The 2-D Morton (Z-order) code of a cell; 32 bits of each coordinate.
pub fn morton2(ix: u32, iy: u32) -> u64 {
    let spread = |v: u32| {
        let mut x = v as u64;
        x = (x | (x << 16)) & 0x0000_ffff_0000_ffff;
        x = (x | (x << 8)) & 0x00ff_00ff_00ff_00ff;
        x = (x | (x << 4)) & 0x0f0f_0f0f_0f0f_0f0f;
        x = (x | (x << 2)) & 0x3333_3333_3333_3333;
        x = (x | (x << 1)) & 0x5555_5555_5555_5555;
        x
    };
    spread(ix) | (spread(iy) << 1)
}

/// The 3-D Morton code of a cell; the low 21 bits of each coordinate.
pub fn morton3(ix: u32, iy: u32, iz: u32) -> u64 {
    spread3(ix as u64) | (spread3(iy as u64) << 1) | (spread3(iz as u64) << 2)
}

/// `v.floor()`, bit for bit (signed zeros, infinities and NaN included), without the library
/// call that `f64::floor` is on x86-64 CPUs without SSE4.1 (the baseline Rust builds for): a
/// truncation, and one less where it went up. Ingest and the voxel grids floor every
/// coordinate, and the call was a twentieth of ingest's time.
#[inline]
pub fn floor(v: f64) -> f64 {
    // From 2^52 on (and for infinities and NaN) a float is already whole.
    if v.abs() >= 4_503_599_627_370_496.0 || v.is_nan() {
        return v;
    }
    let t = v as i64 as f64;
    if t > v { t - 1.0 } else { t.copysign(v) }
}

/// The cell index of a coordinate on a grid of `cell` metres that starts at `min` (clamped to 0).
pub fn cell_index(v: f64, min: f64, cell: f64) -> u32 {
    let i = floor((v - min) / cell);
    if i <= 0.0 {
        0
    } else if i >= u32::MAX as f64 {
        u32::MAX
    } else {
        i as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves_bits() {
        assert_eq!(morton2(0b11, 0b00), 0b0101);
        assert_eq!(morton2(0b00, 0b11), 0b1010);
        assert_eq!(morton3(1, 0, 0), 1);
        assert_eq!(morton3(0, 1, 0), 2);
        assert_eq!(morton3(0, 0, 1), 4);
        assert_eq!(morton3(3, 0, 0), 0b1001);
    }

    #[test]
    fn floor_is_the_library_floor_bit_for_bit() {
        let same = |v: f64| {
            let (a, b) = (floor(v), v.floor());
            assert!(
                a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                "floor({v:e}) = {a:e}, the library says {b:e}"
            );
        };
        let edges = [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
            f64::EPSILON,
            1.0 - f64::EPSILON / 2.0,
            -(1.0 - f64::EPSILON / 2.0),
            4_503_599_627_370_495.5,
            -4_503_599_627_370_495.5,
            4_503_599_627_370_496.0,
            -4_503_599_627_370_497.0,
            9.3e18,
            -9.3e18,
            f64::MAX,
            f64::MIN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        for v in edges {
            same(v);
            same(f64::from_bits(v.to_bits().wrapping_add(1)));
            same(f64::from_bits(v.to_bits().wrapping_sub(1)));
        }
        // Whole numbers and their neighbours, and random bit patterns of every exponent.
        for i in -3000i64..3000 {
            let v = i as f64 / 8.0;
            same(v);
            same(f64::from_bits(v.to_bits() + 1));
            same(f64::from_bits(v.to_bits().saturating_sub(1)));
        }
        let mut rng = crate::rng::SplitMix64::new(11);
        for _ in 0..200_000 {
            same(f64::from_bits(rng.next_u64()));
            same((rng.next_u64() >> 11) as f64 / (1u64 << 40) as f64 - 4096.0);
        }
    }

    #[test]
    fn local_frame_keeps_millimetres_far_away() {
        let p = [589_123.456_7, 4_478_901.234_5, 271.125];
        let f = LocalFrame::around(p);
        let back = f.to_world(f.to_local(p));
        for k in 0..3 {
            assert!((back[k] - p[k]).abs() < 1e-4, "{back:?} vs {p:?}");
        }
    }

    #[test]
    fn aabb_grows() {
        let b = Aabb::of([[1.0, 2.0, 3.0], [-1.0, 5.0, 0.0]]);
        assert_eq!(b.min, [-1.0, 2.0, 0.0]);
        assert_eq!(b.max, [1.0, 5.0, 3.0]);
        assert!(Aabb::empty().is_empty());
    }

    #[test]
    fn aabb32_grows_axis_by_axis() {
        let b = Aabb32::of([[1.0, 2.0, 3.0], [-1.0, 5.0, f32::NAN]]);
        assert_eq!(b.min, [-1.0, 2.0, 3.0]);
        assert_eq!(b.max, [1.0, 5.0, 3.0]);
        assert_eq!(b.longest_side(), 3.0);
        assert_eq!(Aabb32::empty().longest_side(), 0.0);
        let u = Aabb32::of([[0.0, 0.0, 9.0]]).union(b);
        assert_eq!((u.min, u.max), ([-1.0, 0.0, 3.0], [1.0, 5.0, 9.0]));
        assert_eq!(Aabb32::empty().union(b), b);
    }

    #[test]
    fn dist2_adds_in_order() {
        assert_eq!(dist2([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]), 9.0);
        let (a, b) = ([0.1f32, 0.2, 0.3], [0.7f32, -0.4, 1.9]);
        let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
        assert_eq!(
            dist2(a, b).to_bits(),
            ((dx * dx + dy * dy) + dz * dz).to_bits()
        );
    }
}
