//! The two inner loops of the block search ([`crate::nn::Blocks`]): keeping the gathered
//! points that lie in a box, and the smallest squared distance from a query to them.
//!
//! Where the CPU has AVX-512F (detected at run time) they run 16 points to an instruction, the
//! box test as mask compares and a compressing store; otherwise as portable loops that compile
//! to the baseline's vectors. Both compute the same values: the same comparisons, and every
//! squared distance as `(dx * dx + dy * dy) + dz * dz` in f32 without fused multiply-adds, so
//! a distance is bit for bit the one [`crate::nn::dist2`] gives, and a minimum is exact in any
//! order.

/// The scan's points come in whole chunks of this many (the gatherer pads with far points).
pub(crate) const CHUNK: usize = 16;

/// Lanes of the portable scan (independent running minima).
const LANES: usize = 8;

/// Appends to `out` (x, y and z) the points of `src` (x, y and z, the same length) that lie in
/// the box `lo..=hi` (a NaN coordinate is outside), in order.
pub(crate) fn keep_inside(src: [&[f32]; 3], lo: [f32; 3], hi: [f32; 3], out: [&mut Vec<f32>; 3]) {
    let n = src[0].len();
    assert!(
        src[1].len() == n && src[2].len() == n,
        "keep_inside: columns of unequal length"
    );
    let at = out[0].len();
    assert!(
        out[1].len() == at && out[2].len() == at,
        "keep_inside: outputs of unequal length"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        avx512::keep_inside(src, lo, hi, out);
        return;
    }
    keep_inside_portable(src, lo, hi, out);
}

/// [`keep_inside`] without vector instructions beyond the baseline's, for shapes checked.
fn keep_inside_portable(src: [&[f32]; 3], lo: [f32; 3], hi: [f32; 3], out: [&mut Vec<f32>; 3]) {
    let (n, at) = (src[0].len(), out[0].len());
    let [ox, oy, oz] = out;
    for o in [&mut *ox, &mut *oy, &mut *oz] {
        o.resize(at + n, 0.0);
    }
    let [dx, dy, dz] = [&mut ox[at..], &mut oy[at..], &mut oz[at..]];
    // Every point is written and the end advances only past those inside: no branch on the
    // coordinates, which a cell's points make unpredictable.
    let mut kept = 0;
    for ((&x, &y), &z) in src[0].iter().zip(src[1]).zip(src[2]) {
        dx[kept] = x;
        dy[kept] = y;
        dz[kept] = z;
        let inside =
            (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2]);
        kept += usize::from(inside);
    }
    for o in [ox, oy, oz] {
        o.truncate(at + kept);
    }
}

/// The smallest squared distance from `q` to the points `pts` (x, y and z, the same length, a
/// multiple of [`CHUNK`]); infinity when there are none.
pub(crate) fn nearest2(q: [f32; 3], pts: [&[f32]; 3]) -> f32 {
    let n = pts[0].len();
    assert!(
        pts[1].len() == n && pts[2].len() == n && n.is_multiple_of(CHUNK),
        "nearest2: {n} points in columns of unequal length or not in whole chunks"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        return avx512::nearest2(q, pts);
    }
    nearest2_portable(q, pts)
}

/// [`nearest2`] without vector instructions beyond the baseline's, for shapes checked.
fn nearest2_portable(q: [f32; 3], pts: [&[f32]; 3]) -> f32 {
    let [qx, qy, qz] = q;
    let (xc, _) = pts[0].as_chunks::<LANES>();
    let (yc, _) = pts[1].as_chunks::<LANES>();
    let (zc, _) = pts[2].as_chunks::<LANES>();
    let mut acc = [f32::INFINITY; LANES];
    // Fixed-size chunks: with no bounds to check inside, the lanes become vector operations.
    for ((x, y), z) in xc.iter().zip(yc).zip(zc) {
        for k in 0..LANES {
            let dx = qx - x[k];
            let dy = qy - y[k];
            let dz = qz - z[k];
            let d2 = dx * dx + dy * dy + dz * dz;
            acc[k] = if d2 < acc[k] { d2 } else { acc[k] };
        }
    }
    acc.iter()
        .fold(f32::INFINITY, |m, v| if *v < m { *v } else { m })
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512 {
    use std::arch::x86_64::{
        __m512, _CMP_GE_OQ, _CMP_LE_OQ, _mm512_add_ps, _mm512_cmp_ps_mask, _mm512_loadu_ps,
        _mm512_mask_compressstoreu_ps, _mm512_maskz_loadu_ps, _mm512_min_ps, _mm512_mul_ps,
        _mm512_reduce_min_ps, _mm512_set1_ps, _mm512_sub_ps,
    };

    use super::CHUNK;

    /// [`super::keep_inside`] on a CPU with AVX-512F (the caller checked, and that the
    /// columns, and the outputs, are equally long): 16 points at a time, the last chunk's
    /// missing lanes masked off, the kept points stored compressed after the outputs' ends.
    pub(super) fn keep_inside(
        src: [&[f32]; 3],
        lo: [f32; 3],
        hi: [f32; 3],
        out: [&mut Vec<f32>; 3],
    ) {
        let n = src[0].len();
        assert!(src.iter().all(|s| s.len() == n));
        let at = out[0].len();
        assert!(out.iter().all(|o| o.len() == at));
        let [ox, oy, oz] = out;
        for o in [&mut *ox, &mut *oy, &mut *oz] {
            o.reserve(n);
        }
        let dst = [ox.as_mut_ptr(), oy.as_mut_ptr(), oz.as_mut_ptr()].map(|p| p.wrapping_add(at));
        // SAFETY: AVX-512F is present (checked by the caller); each column holds `n` values,
        // and each output has room for `n` more after its `at` values (reserved above).
        let kept = unsafe { keep(src, lo, hi, dst) };
        for o in [ox, oy, oz] {
            // SAFETY: `keep` wrote values `at..at + kept` (within the reserved room).
            unsafe { o.set_len(at + kept) };
        }
    }

    /// Writes the points of `src` inside the box, compressed, from `dst`; returns how many.
    ///
    /// # Safety
    /// AVX-512F is present, and each `dst` has room for as many values as the columns hold.
    #[target_feature(enable = "avx512f")]
    unsafe fn keep(src: [&[f32]; 3], lo: [f32; 3], hi: [f32; 3], dst: [*mut f32; 3]) -> usize {
        let n = src[0].len();
        let lo = lo.map(|v| _mm512_set1_ps(v));
        let hi = hi.map(|v| _mm512_set1_ps(v));
        let mut kept = 0usize;
        for i in (0..n).step_by(CHUNK) {
            let lanes: u16 = if n - i >= CHUNK {
                u16::MAX
            } else {
                (1u16 << (n - i)) - 1
            };
            // SAFETY: the lanes of `lanes` are values `i..min(i + 16, n)` of each column,
            // inside it; the masked-off ones are not read.
            let v: [__m512; 3] = std::array::from_fn(|a| unsafe {
                _mm512_maskz_loadu_ps(lanes, src[a].as_ptr().wrapping_add(i))
            });
            let mut inside = lanes;
            for a in 0..3 {
                // Ordered comparisons: a NaN is outside, as in the portable loop.
                inside &= _mm512_cmp_ps_mask::<_CMP_GE_OQ>(v[a], lo[a]);
                inside &= _mm512_cmp_ps_mask::<_CMP_LE_OQ>(v[a], hi[a]);
            }
            for (a, d) in dst.iter().enumerate() {
                // SAFETY: the store writes `inside.count_ones()` values from `kept`, and
                // `kept + inside.count_ones() <= min(i + 16, n)`, inside the room.
                unsafe {
                    _mm512_mask_compressstoreu_ps(d.wrapping_add(kept), inside, v[a]);
                }
            }
            kept += inside.count_ones() as usize;
        }
        kept
    }

    /// [`super::nearest2`] on a CPU with AVX-512F (the caller checked, and that the columns
    /// are equally long and in whole chunks).
    pub(super) fn nearest2(q: [f32; 3], pts: [&[f32]; 3]) -> f32 {
        let n = pts[0].len();
        assert!(pts.iter().all(|p| p.len() == n) && n.is_multiple_of(CHUNK));
        // SAFETY: AVX-512F is present; the columns hold `n` values, a multiple of 16.
        unsafe { nearest2_whole(q, pts, n) }
    }

    /// # Safety
    /// AVX-512F is present and every column of `pts` holds at least `n` values, a multiple of
    /// 16.
    #[target_feature(enable = "avx512f")]
    unsafe fn nearest2_whole(q: [f32; 3], pts: [&[f32]; 3], n: usize) -> f32 {
        let q = q.map(|v| _mm512_set1_ps(v));
        let mut acc = _mm512_set1_ps(f32::INFINITY);
        for i in (0..n).step_by(CHUNK) {
            // SAFETY: values `i..i + 16` of each column, inside it.
            let d: [__m512; 3] = std::array::from_fn(|a| {
                let p = unsafe { _mm512_loadu_ps(pts[a].as_ptr().wrapping_add(i)) };
                let d = _mm512_sub_ps(q[a], p);
                _mm512_mul_ps(d, d)
            });
            let d2 = _mm512_add_ps(_mm512_add_ps(d[0], d[1]), d[2]);
            // `d2 < acc ? d2 : acc`, as the portable loop's select.
            acc = _mm512_min_ps(d2, acc);
        }
        _mm512_reduce_min_ps(acc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::Rng;

    /// Both loops against the definitions written out, with points on the box's faces, NaNs
    /// and counts around a chunk: the same points kept in the same order, and the same
    /// smallest distance to the bit.
    #[test]
    fn the_loops_are_their_definitions() {
        let mut r = Rng::new(9);
        let (lo, hi) = ([-1.0f32, -0.5, 0.0], [1.0f32, 0.5, 2.0]);
        for n in [0usize, 1, 15, 16, 17, 40, 333] {
            let mut pts: Vec<[f32; 3]> = (0..n).map(|_| r.point(1.5)).collect();
            for (i, p) in pts.iter_mut().enumerate() {
                match i % 7 {
                    0 => p[0] = lo[0],
                    1 => p[1] = hi[1],
                    2 => p[2] = f32::NAN,
                    _ => {}
                }
            }
            let cols: [Vec<f32>; 3] = [0, 1, 2].map(|a| pts.iter().map(|p| p[a]).collect());
            let want: Vec<[f32; 3]> = pts
                .iter()
                .copied()
                .filter(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
                .collect();
            // Where this CPU has AVX-512, the first is its kernel; the second is the portable
            // loop either way.
            type Keep = fn([&[f32]; 3], [f32; 3], [f32; 3], [&mut Vec<f32>; 3]);
            for (name, keep) in [
                ("dispatched", keep_inside as Keep),
                ("portable", keep_inside_portable),
            ] {
                let mut out = [vec![7.0f32], vec![7.0], vec![7.0]];
                let [a, b, c] = &mut out;
                keep([&cols[0], &cols[1], &cols[2]], lo, hi, [a, b, c]);
                let got: Vec<[f32; 3]> = (1..out[0].len())
                    .map(|i| [out[0][i], out[1][i], out[2][i]])
                    .collect();
                assert_eq!(out[0][0], 7.0, "{name}, {n}: what was there before is kept");
                assert_eq!(got.len(), want.len(), "{name}, {n} points");
                assert!(
                    got.iter()
                        .zip(&want)
                        .all(|(g, w)| (0..3).all(|a| g[a].to_bits() == w[a].to_bits())),
                    "{name}, {n} points: other points kept"
                );
            }
            // The scan, its columns padded to whole chunks with far points.
            let finite: Vec<[f32; 3]> = pts.into_iter().filter(|p| p[2].is_finite()).collect();
            let padded = finite.len().next_multiple_of(CHUNK);
            let cols: [Vec<f32>; 3] = [0, 1, 2].map(|a| {
                let mut c: Vec<f32> = finite.iter().map(|p| p[a]).collect();
                c.resize(padded, 1.0e15);
                c
            });
            for _ in 0..5 {
                let q = r.point(2.0);
                let want = finite
                    .iter()
                    .map(|p| crate::nn::dist2(q, *p))
                    .fold(f32::INFINITY, f32::min);
                let pts = [cols[0].as_slice(), &cols[1], &cols[2]];
                for got in [nearest2(q, pts), nearest2_portable(q, pts)] {
                    assert_eq!(got.to_bits(), want.to_bits(), "{n} points, query {q:?}");
                }
            }
        }
    }
}
