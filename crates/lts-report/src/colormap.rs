//! The perceptual colormap of stability values, shared by the report figures and the viewer.
//!
//! [`stability_color`] maps 0 (stable) to a light green and 1 (dynamic) to a dark red, through
//! lime, ochre and orange. The path was laid out in OKLab / OKLCh: lightness falls linearly from
//! L = 0.83 to L = 0.47 (CIELAB L* from about 83 to 36), so the map stays ordered when printed in
//! grey or seen with a colour-vision deficiency, while the hue runs 150° → 100° → 55° → 28°
//! (green → yellow → orange → red, piecewise linear at t = 0, 0.35, 0.7, 1) with chroma 0.20,
//! reduced where needed to stay inside sRGB. A diverging green → yellow → red map was rejected
//! because its lightness peaks in the middle, which reads as a false "special" value.
//!
//! The 256 colours are precomputed (the test `lut_matches_the_oklch_formula` recomputes them), so
//! a lookup is a clamp, a multiply and an array index.

/// A colormap for values in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Colormap {
    /// The stability map of [`stability_color`]: light green (0, stable) to dark red (1, dynamic).
    #[default]
    Stability,
}

impl Colormap {
    /// The colour of `v` (clamped to `[0, 1]`; NaN gives [`NAN_COLOR`]).
    #[inline]
    pub fn color(self, v: f32) -> [u8; 3] {
        match self {
            Colormap::Stability => stability_color(v),
        }
    }
}

/// The colour given to NaN values: a mid grey.
pub const NAN_COLOR: [u8; 3] = [128, 128, 128];

/// The stability colour of `v`: light green at 0 (stable), lime, ochre, orange, dark red at 1
/// (dynamic), with monotonically falling lightness (see the module documentation). Values
/// outside `[0, 1]` are clamped (infinities too); NaN gives [`NAN_COLOR`]. Pure and cheap: one
/// lookup in a 256-entry table.
#[inline]
pub fn stability_color(v: f32) -> [u8; 3] {
    if v.is_nan() {
        return NAN_COLOR;
    }
    let i = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as usize;
    STABILITY_LUT[i.min(255)]
}

/// The 256 colours of [`stability_color`], for t = i / 255.
#[rustfmt::skip]
const STABILITY_LUT: [[u8; 3]; 256] = [
    [74, 234, 125], [76, 233, 123], [79, 233, 121], [81, 232, 119], [84, 231, 117], [86, 231, 115],
    [89, 230, 113], [91, 229, 111], [93, 228, 109], [95, 228, 106], [97, 227, 104], [99, 226, 102],
    [101, 225, 100], [103, 225, 98], [105, 224, 96], [107, 223, 93], [109, 222, 91], [111, 222, 89],
    [112, 221, 86], [114, 220, 84], [116, 219, 82], [118, 219, 79], [119, 218, 77], [121, 217, 74],
    [122, 216, 72], [124, 215, 69], [126, 215, 66], [127, 214, 64], [129, 213, 61], [130, 212, 58],
    [131, 211, 55], [133, 211, 52], [134, 210, 49], [136, 209, 45], [137, 208, 42], [138, 207, 38],
    [140, 207, 33], [141, 206, 28], [142, 205, 23], [144, 204, 16], [145, 203, 6], [146, 202, 0],
    [148, 201, 0], [149, 200, 0], [151, 199, 0], [152, 198, 0], [153, 197, 0], [155, 197, 0],
    [156, 196, 0], [157, 195, 0], [158, 194, 0], [159, 193, 0], [160, 192, 0], [161, 191, 0],
    [162, 190, 0], [163, 189, 0], [164, 188, 0], [165, 187, 0], [166, 186, 0], [166, 186, 0],
    [167, 185, 0], [168, 184, 0], [169, 183, 0], [169, 182, 0], [170, 181, 0], [171, 180, 0],
    [171, 179, 0], [172, 179, 0], [173, 178, 0], [173, 177, 0], [174, 176, 0], [174, 175, 0],
    [175, 174, 0], [175, 174, 0], [176, 173, 0], [176, 172, 0], [177, 171, 0], [177, 170, 0],
    [177, 170, 0], [178, 169, 0], [178, 168, 0], [179, 167, 0], [179, 166, 0], [179, 165, 0],
    [180, 165, 0], [180, 164, 0], [180, 163, 0], [181, 162, 0], [181, 162, 0], [181, 161, 0],
    [181, 160, 0], [182, 159, 0], [182, 158, 0], [182, 158, 0], [182, 157, 0], [182, 156, 0],
    [183, 155, 0], [183, 155, 0], [183, 154, 0], [183, 153, 0], [183, 153, 0], [183, 152, 0],
    [183, 151, 0], [183, 150, 0], [184, 150, 0], [184, 149, 0], [184, 148, 0], [184, 147, 0],
    [184, 147, 0], [184, 146, 0], [184, 145, 0], [184, 145, 0], [184, 144, 0], [184, 143, 0],
    [184, 142, 0], [184, 142, 0], [184, 141, 0], [185, 140, 0], [185, 139, 0], [185, 139, 0],
    [185, 138, 0], [185, 137, 0], [185, 137, 0], [185, 136, 0], [185, 135, 0], [185, 134, 0],
    [185, 134, 0], [185, 133, 0], [185, 132, 0], [185, 132, 0], [185, 131, 0], [185, 130, 0],
    [185, 129, 0], [185, 129, 0], [185, 128, 0], [185, 127, 0], [185, 126, 0], [185, 126, 0],
    [185, 125, 0], [185, 124, 0], [185, 124, 0], [185, 123, 0], [185, 122, 0], [185, 121, 0],
    [185, 121, 0], [185, 120, 0], [185, 119, 0], [185, 118, 0], [185, 118, 0], [185, 117, 0],
    [185, 116, 0], [185, 116, 0], [184, 115, 0], [184, 114, 0], [184, 113, 0], [184, 113, 0],
    [184, 112, 0], [184, 111, 0], [184, 110, 0], [184, 109, 0], [184, 109, 0], [184, 108, 0],
    [184, 107, 0], [184, 106, 0], [184, 106, 0], [184, 105, 0], [184, 104, 0], [184, 103, 0],
    [184, 103, 0], [184, 102, 0], [184, 101, 0], [184, 100, 0], [184, 99, 0], [184, 98, 0],
    [184, 98, 0], [184, 97, 0], [184, 96, 0], [184, 95, 0], [184, 94, 0], [184, 94, 0],
    [184, 93, 0], [183, 92, 0], [183, 91, 0], [183, 91, 0], [183, 90, 0], [183, 89, 0],
    [182, 89, 0], [182, 88, 0], [182, 87, 0], [182, 86, 0], [182, 86, 0], [182, 85, 0],
    [181, 84, 0], [181, 83, 0], [181, 83, 0], [181, 82, 0], [181, 81, 0], [181, 80, 0],
    [180, 80, 0], [180, 79, 0], [180, 78, 0], [180, 77, 0], [180, 77, 0], [180, 76, 0],
    [179, 75, 0], [179, 74, 0], [179, 73, 0], [179, 72, 0], [179, 72, 0], [179, 71, 0],
    [178, 70, 0], [178, 69, 0], [178, 68, 0], [178, 67, 0], [178, 66, 0], [178, 65, 0],
    [178, 65, 0], [178, 64, 0], [177, 63, 0], [177, 62, 0], [177, 61, 0], [177, 60, 0],
    [177, 59, 0], [177, 58, 0], [177, 57, 0], [177, 56, 0], [176, 54, 0], [176, 53, 0],
    [176, 52, 0], [176, 51, 0], [176, 50, 0], [176, 49, 0], [176, 47, 0], [176, 46, 0],
    [176, 45, 0], [176, 43, 0], [176, 42, 0], [176, 40, 0], [176, 39, 0], [176, 37, 0],
    [176, 35, 0], [176, 34, 0], [176, 32, 0], [176, 30, 0], [176, 27, 0], [176, 25, 0],
    [176, 22, 0], [176, 20, 0], [176, 16, 0], [176, 12, 0], [176, 8, 0], [176, 3, 0],
    [175, 0, 1], [175, 0, 4], [174, 0, 7], [173, 0, 9],
];

#[cfg(test)]
mod tests {
    use super::*;

    fn srgb_to_linear(c: u8) -> f64 {
        let c = c as f64 / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    }

    /// CIELAB L* of an sRGB colour.
    fn lstar(rgb: [u8; 3]) -> f64 {
        let [r, g, b] = rgb.map(srgb_to_linear);
        let y = 0.2126 * r + 0.7152 * g + 0.0722 * b;
        let f = if y > 216.0 / 24389.0 {
            y.cbrt()
        } else {
            (24389.0 / 27.0 * y + 16.0) / 116.0
        };
        116.0 * f - 16.0
    }

    fn oklab_to_linear_srgb(l: f64, a: f64, b: f64) -> [f64; 3] {
        let l_ = l + 0.3963377774 * a + 0.2158037573 * b;
        let m_ = l - 0.1055613458 * a - 0.0638541728 * b;
        let s_ = l - 0.0894841775 * a - 1.2914855480 * b;
        let (l3, m3, s3) = (l_ * l_ * l_, m_ * m_ * m_, s_ * s_ * s_);
        [
            4.0767416621 * l3 - 3.3077115913 * m3 + 0.2309699292 * s3,
            -1.2684380046 * l3 + 2.6097574011 * m3 - 0.3413193965 * s3,
            -0.0041960863 * l3 - 0.7034186147 * m3 + 1.7076147010 * s3,
        ]
    }

    /// The colormap's definition (see the module documentation).
    fn formula(t: f64) -> [u8; 3] {
        let knots = [(0.0, 150.0), (0.35, 100.0), (0.7, 55.0), (1.0, 28.0)];
        let mut hue = 28.0;
        for w in knots.windows(2) {
            let ((ta, ha), (tb, hb)) = (w[0], w[1]);
            if (ta..=tb).contains(&t) {
                hue = ha + (hb - ha) * (t - ta) / (tb - ta);
                break;
            }
        }
        let l = 0.83 + (0.47 - 0.83) * t;
        let h = f64::to_radians(hue);
        let in_gamut = |c: f64| {
            oklab_to_linear_srgb(l, c * h.cos(), c * h.sin())
                .iter()
                .all(|x| (-1e-6..=1.0 + 1e-6).contains(x))
        };
        let mut c = 0.20;
        if !in_gamut(c) {
            let (mut lo, mut hi) = (0.0, c);
            for _ in 0..30 {
                let mid = (lo + hi) / 2.0;
                if in_gamut(mid) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            c = lo;
        }
        oklab_to_linear_srgb(l, c * h.cos(), c * h.sin()).map(|x| {
            let x = x.clamp(0.0, 1.0);
            let e = if x <= 0.0031308 {
                12.92 * x
            } else {
                1.055 * x.powf(1.0 / 2.4) - 0.055
            };
            (255.0 * e.clamp(0.0, 1.0)).round() as u8
        })
    }

    #[test]
    fn lut_matches_the_oklch_formula() {
        for (i, lut) in STABILITY_LUT.iter().enumerate() {
            let f = formula(i as f64 / 255.0);
            for k in 0..3 {
                assert!(
                    (lut[k] as i32 - f[k] as i32).abs() <= 1,
                    "entry {i}: table {lut:?}, formula {f:?}"
                );
            }
        }
    }

    #[test]
    fn endpoints_are_green_and_red() {
        let [r0, g0, b0] = stability_color(0.0);
        assert!(
            g0 > r0 && g0 > b0,
            "0 is green-ish: {:?}",
            stability_color(0.0)
        );
        let [r1, g1, b1] = stability_color(1.0);
        assert!(
            r1 > 2 * g1.max(b1),
            "1 is red-ish: {:?}",
            stability_color(1.0)
        );
        assert_eq!(stability_color(0.0), STABILITY_LUT[0]);
        assert_eq!(stability_color(1.0), STABILITY_LUT[255]);
        assert_eq!(stability_color(-3.0), stability_color(0.0));
        assert_eq!(stability_color(7.0), stability_color(1.0));
        assert_eq!(stability_color(f32::INFINITY), stability_color(1.0));
        assert_eq!(stability_color(f32::NEG_INFINITY), stability_color(0.0));
        assert_eq!(Colormap::Stability.color(0.25), stability_color(0.25));
    }

    #[test]
    fn nan_is_grey() {
        assert_eq!(stability_color(f32::NAN), NAN_COLOR);
        let [r, g, b] = NAN_COLOR;
        assert!(r == g && g == b);
    }

    #[test]
    fn lightness_falls_monotonically() {
        let l: Vec<f64> = (0..=1000)
            .map(|i| lstar(stability_color(i as f32 / 1000.0)))
            .collect();
        // Rounding to 8 bits and gamut clipping may wobble L* by a fraction of a unit between
        // neighbouring entries; over 1/16 of the range it must fall clearly.
        for w in l.windows(2) {
            assert!(w[1] <= w[0] + 0.2, "L* rises: {} -> {}", w[0], w[1]);
        }
        for i in (0..=1000 - 62).step_by(31) {
            assert!(l[i + 62] < l[i] - 1.0, "L* flat near {}", i as f64 / 1000.0);
        }
        assert!(l[0] - l[1000] > 40.0, "L* range {} .. {}", l[0], l[1000]);
    }
}
