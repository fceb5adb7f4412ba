//! The single-core affine layer of folded inference: `out = x w + b`, rectified where asked,
//! for a block of rows.
//!
//! Where the CPU has AVX-512 and the product's width is a multiple of 16, a kernel of this
//! module runs it: eight rows by two vectors of 16 outputs in registers, the weights' rows
//! streamed once per eight rows. Otherwise `gemm` (already under Candle) does, whose build here
//! has kernels up to AVX2 (its AVX-512 kernels would need a feature that rebuilds most of the
//! dependency tree). Either way each output is a function of its own row alone: the kernel sums
//! every output as a chain of fused multiply-adds in the order of `k` whatever rows share the
//! block, so a point's score does not depend on which points are scored with it. The bias and
//! the ReLU are applied to each output as it leaves the registers (the kernel) or in a pass
//! after the product (`gemm`), the same two operations either way.

/// A layer's shape and what follows its product: `w` `[k, n]` row-major, the bias `b` `[n]`,
/// and whether the outputs are rectified.
#[derive(Clone, Copy)]
pub(crate) struct Layer<'a> {
    pub w: &'a [f32],
    pub b: &'a [f32],
    pub k: usize,
    pub n: usize,
    pub relu: bool,
}

/// `out = x w + b`, rectified where `l.relu`, for row-major `x` `[rows, k]` and `out`
/// `[rows, n]`, on the calling thread (the callers' blocks are the parallel work).
pub(crate) fn affine(out: &mut [f32], x: &[f32], l: Layer, rows: usize) {
    let (k, n) = (l.k, l.n);
    assert!(
        x.len() >= rows * k && l.w.len() >= k * n && l.b.len() >= n && out.len() >= rows * n,
        "affine: buffers smaller than their shapes"
    );
    if rows == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if k > 0 && n.is_multiple_of(avx512::WIDTH) && std::arch::is_x86_feature_detected!("avx512f") {
        avx512::affine(out, x, l, rows);
        return;
    }
    if k == 0 {
        out[..rows * n].fill(0.0);
    } else {
        with_gemm(out, x, l.w, rows, k, n);
    }
    for row in out[..rows * n].chunks_exact_mut(n) {
        for (v, &b) in row.iter_mut().zip(l.b) {
            let y = *v + b;
            *v = if l.relu { y.max(0.0) } else { y };
        }
    }
}

/// `out = x w` by `gemm`, for shapes already checked.
#[allow(unsafe_code)]
fn with_gemm(out: &mut [f32], x: &[f32], w: &[f32], rows: usize, k: usize, n: usize) {
    // SAFETY: `x`, `w` and `out` hold at least the row-major `rows x k`, `k x n` and `rows x n`
    // matrices that these sizes and strides describe (checked by `affine`), gemm reads and
    // writes only inside them, and `out` is a unique borrow, so it aliases neither input.
    unsafe {
        gemm::gemm(
            rows,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512 {
    use std::arch::x86_64::{
        __m512, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_max_ps, _mm512_set1_ps,
        _mm512_setzero_ps, _mm512_storeu_ps,
    };

    use super::Layer;

    /// Outputs in a vector.
    pub(super) const WIDTH: usize = 16;
    /// Rows the main kernel keeps in registers.
    const ROWS: usize = 8;

    /// A layer's buffers and shapes: `out` `[.., n]`, `x` `[.., k]`, `w` `[k, n]`, row-major,
    /// the bias `b` `[n]`, and whether the outputs are rectified.
    #[derive(Clone, Copy)]
    struct Operands {
        out: *mut f32,
        x: *const f32,
        w: *const f32,
        b: *const f32,
        k: usize,
        n: usize,
        relu: bool,
    }

    /// `acc + b`, rectified where `relu`: what leaves the registers.
    ///
    /// # Safety
    /// AVX-512F is present, and `b` points at 16 readable values.
    #[target_feature(enable = "avx512f")]
    unsafe fn finish(acc: __m512, b: *const f32, relu: bool) -> __m512 {
        // SAFETY: 16 values at `b` (the caller's promise).
        let y = _mm512_add_ps(acc, unsafe { _mm512_loadu_ps(b) });
        // `max(y, 0)` gives 0 for a NaN `y`, as `f32::max` does.
        if relu {
            _mm512_max_ps(y, _mm512_setzero_ps())
        } else {
            y
        }
    }

    /// [`super::affine`] with `n` a multiple of [`WIDTH`] and `k` at least 1, on a CPU with
    /// AVX-512F (the caller checked these, and the buffers' sizes): eight rows by 32 outputs
    /// at a time, then what is left a row by 16 outputs at a time.
    pub(super) fn affine(out: &mut [f32], x: &[f32], l: Layer, rows: usize) {
        let (k, n) = (l.k, l.n);
        assert!(n.is_multiple_of(WIDTH));
        assert!(
            x.len() >= rows * k && l.w.len() >= k * n && l.b.len() >= n && out.len() >= rows * n
        );
        let m = Operands {
            out: out.as_mut_ptr(),
            x: x.as_ptr(),
            w: l.w.as_ptr(),
            b: l.b.as_ptr(),
            k,
            n,
            relu: l.relu,
        };
        let whole = rows / ROWS * ROWS;
        let pairs = n / (2 * WIDTH) * (2 * WIDTH);
        for r in (0..whole).step_by(ROWS) {
            for c in (0..pairs).step_by(2 * WIDTH) {
                // SAFETY: AVX-512F is present (checked by the caller); rows `r..r + 8` of `x`
                // and `out` and columns `c..c + 32` of `w` and `out` lie inside the buffers
                // (their sizes checked above).
                unsafe { eight_by_two(m, r, c) };
            }
        }
        for r in 0..rows {
            let first = if r < whole { pairs } else { 0 };
            for c in (first..n).step_by(WIDTH) {
                // SAFETY: as above, for row `r` and columns `c..c + 16`.
                unsafe { one_by_one(m, r, c) };
            }
        }
    }

    /// Rows `r..r + 8` of `out`, columns `c..c + 32`: each output a chain of fused
    /// multiply-adds over `k` in order, from zero, then [`finish`]ed.
    ///
    /// # Safety
    /// AVX-512F is present, and those rows and columns lie inside the buffers of `m`.
    #[target_feature(enable = "avx512f")]
    unsafe fn eight_by_two(m: Operands, r: usize, c: usize) {
        let z = _mm512_setzero_ps();
        let mut acc: [[__m512; 2]; ROWS] = [[z; 2]; ROWS];
        let rows: [*const f32; ROWS] = std::array::from_fn(|i| m.x.wrapping_add((r + i) * m.k));
        let mut b = m.w.wrapping_add(c);
        for kk in 0..m.k {
            // SAFETY: `b` points at row `kk` of `w`, columns `c..c + 32`, inside it.
            let (b0, b1) = unsafe { (_mm512_loadu_ps(b), _mm512_loadu_ps(b.wrapping_add(WIDTH))) };
            b = b.wrapping_add(m.n);
            for i in 0..ROWS {
                // SAFETY: element `kk` of row `r + i` of `x`, inside it.
                let a = _mm512_set1_ps(unsafe { *rows[i].wrapping_add(kk) });
                acc[i][0] = _mm512_fmadd_ps(a, b0, acc[i][0]);
                acc[i][1] = _mm512_fmadd_ps(a, b1, acc[i][1]);
            }
        }
        let b = m.b.wrapping_add(c);
        for (i, [a0, a1]) in acc.into_iter().enumerate() {
            let o = m.out.wrapping_add((r + i) * m.n + c);
            // SAFETY: row `r + i`, columns `c..c + 32` of `out`, and of the bias, inside them.
            unsafe {
                _mm512_storeu_ps(o, finish(a0, b, m.relu));
                _mm512_storeu_ps(
                    o.wrapping_add(WIDTH),
                    finish(a1, b.wrapping_add(WIDTH), m.relu),
                );
            }
        }
    }

    /// Row `r` of `out`, columns `c..c + 16`: the same chain per output as
    /// [`eight_by_two`]'s.
    ///
    /// # Safety
    /// As [`eight_by_two`]'s, for that row and those columns.
    #[target_feature(enable = "avx512f")]
    unsafe fn one_by_one(m: Operands, r: usize, c: usize) {
        let mut acc = _mm512_setzero_ps();
        let row = m.x.wrapping_add(r * m.k);
        let mut b = m.w.wrapping_add(c);
        for kk in 0..m.k {
            // SAFETY: element `kk` of row `r` of `x`, and row `kk` of `w` from column `c`.
            let (a, bv) = unsafe { (*row.wrapping_add(kk), _mm512_loadu_ps(b)) };
            acc = _mm512_fmadd_ps(_mm512_set1_ps(a), bv, acc);
            b = b.wrapping_add(m.n);
        }
        // SAFETY: row `r`, columns `c..c + 16` of `out`, and of the bias, inside them.
        unsafe {
            let y = finish(acc, m.b.wrapping_add(c), m.relu);
            _mm512_storeu_ps(m.out.wrapping_add(r * m.n + c), y);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values in [-1, 1) from a fixed stream.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut r = lts_core::rng::SplitMix64::new(seed);
        (0..n).map(|_| r.range_f32(-1.0, 1.0)).collect()
    }

    /// The layer equals the sums written out plus the bias, rectified where asked, for widths
    /// that take the vector kernel (16, 48, 64) and those that do not (1, 2, 20), row counts
    /// around its eight and depths from one; and a row's result is the same to the bit
    /// whichever rows share the call.
    #[test]
    fn the_layer_is_the_sums_written_out_and_each_row_its_own() {
        for (rows, k, n) in [
            (8, 5, 16),
            (19, 7, 48),
            (256, 67, 64),
            (3, 1, 32),
            (13, 9, 1),
            (10, 4, 2),
            (9, 6, 20),
        ] {
            let (x, w, b) = (
                values(rows * k, rows as u64),
                values(k * n, n as u64),
                values(n, k as u64),
            );
            for relu in [false, true] {
                let l = Layer {
                    w: &w,
                    b: &b,
                    k,
                    n,
                    relu,
                };
                let mut out = vec![f32::NAN; rows * n];
                affine(&mut out, &x, l, rows);
                for r in 0..rows {
                    for c in 0..n {
                        let sum: f64 = (0..k)
                            .map(|i| x[r * k + i] as f64 * w[i * n + c] as f64)
                            .sum::<f64>()
                            + b[c] as f64;
                        let want = if relu { sum.max(0.0) } else { sum };
                        let got = out[r * n + c];
                        assert!(
                            (got as f64 - want).abs() < 1e-5,
                            "{rows}x{k}x{n} ({relu}), row {r}, column {c}: {got} vs {want}"
                        );
                    }
                }
                // Rows 1.. alone, so that each sits elsewhere in its block of eight.
                let mut alone = vec![0.0; (rows - 1) * n];
                affine(&mut alone, &x[k..], l, rows - 1);
                assert_eq!(alone, out[n..], "{rows}x{k}x{n}: rows moved");
            }
        }
    }
}
