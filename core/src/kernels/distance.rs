//! Distances between a query and one database descriptor: squared Euclidean
//! distance in f32 (f32, f16 or int8-refine storage) and the int8 dot
//! product with the stored vector's squared norm, exact in `i32`.
//!
//! Every function reads the common length of its two slices.

use half::f16;

use crate::kernels::isa::{Isa, Kernels};

/// Lanes of partial sums of the float kernels (a fixed summation order, the
/// same on every target).
const LANES: usize = 8;

/// `sum (a[i] - b[i])^2` in f32, summed in 8 interleaved partial sums
/// that are added at the end (as faiss' `fvec_L2sqr` does, up to order).
pub fn squared_l2(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let ac = a.chunks_exact(LANES);
    let bc = b.chunks_exact(LANES);
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for (acc, (x, y)) in acc.iter_mut().zip(x.iter().zip(y)) {
            let d = x - y;
            *acc += d * d;
        }
    }
    for (l, (x, y)) in ar.iter().zip(br).enumerate() {
        let d = x - y;
        acc[l] += d * d;
    }
    acc.iter().sum()
}

/// [`squared_l2`] with the database vector in IEEE half precision, widened
/// exactly to f32.
pub fn squared_l2_f16(a: &[f32], b: &[f16]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let ac = a.chunks_exact(LANES);
    let bc = b.chunks_exact(LANES);
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for (acc, (x, y)) in acc.iter_mut().zip(x.iter().zip(y)) {
            let d = x - y.to_f32();
            *acc += d * d;
        }
    }
    for (l, (x, y)) in ar.iter().zip(br).enumerate() {
        let d = x - y.to_f32();
        acc[l] += d * d;
    }
    acc.iter().sum()
}

/// The value an int8-refine code stands for: `scale * (code + residual /
/// 256)` (the sum is exact in f32, one rounding in the product).
#[inline]
pub fn refined_value(scale: f32, code: i8, residual: i8) -> f32 {
    scale * (f32::from(code) + f32::from(residual) * (1.0 / 256.0))
}

/// [`squared_l2`] with the database vector stored as int8-refine codes:
/// value `i` is `scale * (codes[i] + residuals[i] / 256)`
/// ([`refined_value`]), computed in f32 and summed
/// in the same 8 partial sums, so the result is bit-identical to
/// [`squared_l2`] of the query and the refined vector, on every target.
/// The re-rank stage of int8-refine search (a shortlist of entries, so one
/// portable variant).
pub fn squared_l2_i8_refined(q: &[f32], codes: &[i8], residuals: &[i8], scale: f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (qc, qr) = q.as_chunks::<LANES>();
    let (cc, cr) = codes.as_chunks::<LANES>();
    let (rc, rr) = residuals.as_chunks::<LANES>();
    for ((x, c), r) in qc.iter().zip(cc).zip(rc) {
        // Fixed-size arrays: the lanes vectorize, the results are those of
        // the plain per-element loop.
        let mut d = [0.0f32; LANES];
        for l in 0..LANES {
            d[l] = x[l] - refined_value(scale, c[l], r[l]);
        }
        for l in 0..LANES {
            acc[l] += d[l] * d[l];
        }
    }
    for (a, (x, (&c, &r))) in acc.iter_mut().zip(qr.iter().zip(cr.iter().zip(rr))) {
        let d = x - refined_value(scale, c, r);
        *a += d * d;
    }
    acc.iter().sum()
}

/// `(sum q[i] * x[i], sum x[i] * x[i])` in `i32`: the portable scalar
/// reference. Exact (no overflow) for up to `2^16` elements (the database
/// format's `MAX_DIM`); longer slices never panic, their sums wrap modulo
/// 2^32 (the same in every variant: integer sums modulo 2^32 do not depend
/// on the order).
pub fn dot_norm_i8_reference(q: &[i8], x: &[i8]) -> (i32, i32) {
    let mut dot = 0i32;
    let mut norm = 0i32;
    for (&a, &b) in q.iter().zip(x) {
        dot = dot.wrapping_add(i32::from(a) * i32::from(b));
        norm = norm.wrapping_add(i32::from(b) * i32::from(b));
    }
    (dot, norm)
}

/// The sum of `v`, wrapping (see [`dot_norm_i8_reference`]).
#[inline(always)]
fn wrapping_sum(v: &[i32]) -> i32 {
    v.iter().fold(0i32, |s, &x| s.wrapping_add(x))
}

/// Lanes of [`dot_norm_i8_portable`]'s partial sums.
const I8_LANES: usize = 16;

/// [`dot_norm_i8_reference`] with 16 independent partial sums of `i16`
/// products: the portable variant (integer sums are exact in any order, so
/// it is bit-exact with the reference).
pub fn dot_norm_i8_portable(q: &[i8], x: &[i8]) -> (i32, i32) {
    let mut dot = [0i32; I8_LANES];
    let mut norm = [0i32; I8_LANES];
    let qc = q.chunks_exact(I8_LANES);
    let xc = x.chunks_exact(I8_LANES);
    let (qr, xr) = (qc.remainder(), xc.remainder());
    for (a, b) in qc.zip(xc) {
        let lanes = dot.iter_mut().zip(norm.iter_mut());
        for ((dot, norm), (&a, &b)) in lanes.zip(a.iter().zip(b)) {
            // |a * b| <= 2^14: exact in i16.
            *dot = dot.wrapping_add(i32::from(i16::from(a) * i16::from(b)));
            *norm = norm.wrapping_add(i32::from(i16::from(b) * i16::from(b)));
        }
    }
    let (d, n) = dot_norm_i8_reference(qr, xr);
    (
        wrapping_sum(&dot).wrapping_add(d),
        wrapping_sum(&norm).wrapping_add(n),
    )
}

/// [`dot_norm_i8_reference`] in the variant `kernels` names, bit-exact
/// with it: on x86-64 SSE2, AVX2 or AVX-512 BW `pmaddwd` (the widest the
/// variant has), else [`dot_norm_i8_portable`].
pub fn dot_norm_i8(kernels: Kernels, q: &[i8], x: &[i8]) -> (i32, i32) {
    let len = q.len().min(x.len());
    let (q, x) = (q.get(..len).unwrap_or(&[]), x.get(..len).unwrap_or(&[]));
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 => sse2::dot_norm(q, x),
        // SAFETY: `kernels` proves that the CPU has AVX2.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => unsafe { avx2::dot_norm(q, x) },
        // SAFETY: `kernels` proves that the CPU has AVX-512 F and BW (both
        // variants include them).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx512Vnni => unsafe { avx512::dot_norm(q, x) },
        _ => dot_norm_i8_portable(q, x),
    }
}

/// Name of the variant [`dot_norm_i8`] runs for `kernels`.
pub fn dot_kernel_name(kernels: Kernels) -> &'static str {
    match kernels.isa() {
        Isa::Portable => "portable",
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 => "sse2",
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => "avx2",
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx512Vnni => "avx512bw",
        #[allow(unreachable_patterns)]
        _ => "portable",
    }
}

/// AVX2: 16 bytes of each vector per step, sign-extended to 16 `i16`
/// lanes, multiplied and summed in adjacent pairs by `vpmaddwd` (exact, as
/// in [`sse2`]), accumulated in 8 `i32` lanes.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use core::arch::x86_64::{
        _mm256_add_epi32, _mm256_cvtepi8_epi16, _mm256_madd_epi16, _mm256_setzero_si256,
        _mm256_storeu_si256, _mm_loadu_si128,
    };

    /// `(sum q * x, sum x * x)` of two slices of the same length.
    #[target_feature(enable = "avx2")]
    pub fn dot_norm(q: &[i8], x: &[i8]) -> (i32, i32) {
        let (qc, qr) = q.as_chunks::<16>();
        let (xc, xr) = x.as_chunks::<16>();
        let mut dot = _mm256_setzero_si256();
        let mut norm = _mm256_setzero_si256();
        for (a, b) in qc.iter().zip(xc) {
            // SAFETY: each load reads the 16 bytes of a `[i8; 16]`
            // (unaligned loads).
            let (a, b) = unsafe {
                (
                    _mm_loadu_si128(a.as_ptr().cast()),
                    _mm_loadu_si128(b.as_ptr().cast()),
                )
            };
            let (a, b) = (_mm256_cvtepi8_epi16(a), _mm256_cvtepi8_epi16(b));
            dot = _mm256_add_epi32(dot, _mm256_madd_epi16(a, b));
            norm = _mm256_add_epi32(norm, _mm256_madd_epi16(b, b));
        }
        let (mut d, mut n) = ([0i32; 8], [0i32; 8]);
        // SAFETY: unaligned 32-byte stores into `[i32; 8]`s.
        unsafe {
            _mm256_storeu_si256(d.as_mut_ptr().cast(), dot);
            _mm256_storeu_si256(n.as_mut_ptr().cast(), norm);
        }
        let (rd, rn) = super::dot_norm_i8_reference(qr, xr);
        (
            super::wrapping_sum(&d).wrapping_add(rd),
            super::wrapping_sum(&n).wrapping_add(rn),
        )
    }
}

/// AVX-512 BW: as [`avx2`] with 32 bytes per step into 16 `i32` lanes.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use core::arch::x86_64::{
        _mm256_loadu_si256, _mm512_add_epi32, _mm512_cvtepi8_epi16, _mm512_madd_epi16,
        _mm512_setzero_si512, _mm512_storeu_si512,
    };

    /// `(sum q * x, sum x * x)` of two slices of the same length.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub fn dot_norm(q: &[i8], x: &[i8]) -> (i32, i32) {
        let (qc, qr) = q.as_chunks::<32>();
        let (xc, xr) = x.as_chunks::<32>();
        let mut dot = _mm512_setzero_si512();
        let mut norm = _mm512_setzero_si512();
        for (a, b) in qc.iter().zip(xc) {
            // SAFETY: each load reads the 32 bytes of a `[i8; 32]`
            // (unaligned loads).
            let (a, b) = unsafe {
                (
                    _mm256_loadu_si256(a.as_ptr().cast()),
                    _mm256_loadu_si256(b.as_ptr().cast()),
                )
            };
            let (a, b) = (_mm512_cvtepi8_epi16(a), _mm512_cvtepi8_epi16(b));
            dot = _mm512_add_epi32(dot, _mm512_madd_epi16(a, b));
            norm = _mm512_add_epi32(norm, _mm512_madd_epi16(b, b));
        }
        let (mut d, mut n) = ([0i32; 16], [0i32; 16]);
        // SAFETY: unaligned 64-byte stores into `[i32; 16]`s.
        unsafe {
            _mm512_storeu_si512(d.as_mut_ptr().cast(), dot);
            _mm512_storeu_si512(n.as_mut_ptr().cast(), norm);
        }
        let (rd, rn) = super::dot_norm_i8_reference(qr, xr);
        (
            super::wrapping_sum(&d).wrapping_add(rd),
            super::wrapping_sum(&n).wrapping_add(rn),
        )
    }
}

/// SSE2: 16 bytes of each vector per step, sign-extended to two `i16`
/// vectors, multiplied and summed in adjacent pairs by `pmaddwd` (exactly:
/// two products of at most `2^14` each), accumulated in 4 `i32` lanes.
#[cfg(target_arch = "x86_64")]
mod sse2 {
    use core::arch::x86_64::{
        __m128i, _mm_add_epi32, _mm_loadu_si128, _mm_madd_epi16, _mm_setzero_si128, _mm_srai_epi16,
        _mm_storeu_si128, _mm_unpackhi_epi8, _mm_unpacklo_epi8,
    };

    /// The low and high 8 bytes of `v`, sign-extended to `i16` lanes.
    #[inline(always)]
    fn widen(v: __m128i) -> (__m128i, __m128i) {
        // SAFETY: register-only SSE2, part of x86-64. Each byte goes into the high half of its i16 lane, then
        // an arithmetic shift back down sign-extends it.
        unsafe {
            (
                _mm_srai_epi16::<8>(_mm_unpacklo_epi8(v, v)),
                _mm_srai_epi16::<8>(_mm_unpackhi_epi8(v, v)),
            )
        }
    }

    fn sum(v: __m128i) -> i32 {
        let mut lanes = [0i32; 4];
        // SAFETY: an unaligned store of 16 bytes into a `[i32; 4]`.
        unsafe { _mm_storeu_si128(lanes.as_mut_ptr().cast(), v) };
        super::wrapping_sum(&lanes)
    }

    /// `(sum q * x, sum x * x)` of two slices of the same length.
    pub fn dot_norm(q: &[i8], x: &[i8]) -> (i32, i32) {
        let qc = q.chunks_exact(16);
        let xc = x.chunks_exact(16);
        let (qr, xr) = (qc.remainder(), xc.remainder());
        // SAFETY: each load reads the 16 bytes of a 16-byte chunk
        // (`_mm_loadu_si128` has no alignment requirement); the rest is
        // register-only SSE2, part of x86-64.
        let (dot, norm) = unsafe {
            let mut dot = _mm_setzero_si128();
            let mut norm = _mm_setzero_si128();
            for (a, b) in qc.zip(xc) {
                let (a0, a1) = widen(_mm_loadu_si128(a.as_ptr().cast()));
                let (b0, b1) = widen(_mm_loadu_si128(b.as_ptr().cast()));
                dot = _mm_add_epi32(dot, _mm_madd_epi16(a0, b0));
                dot = _mm_add_epi32(dot, _mm_madd_epi16(a1, b1));
                norm = _mm_add_epi32(norm, _mm_madd_epi16(b0, b0));
                norm = _mm_add_epi32(norm, _mm_madd_epi16(b1, b1));
            }
            (sum(dot), sum(norm))
        };
        let (d, n) = super::dot_norm_i8_reference(qr, xr);
        (dot.wrapping_add(d), norm.wrapping_add(n))
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    #[test]
    fn squared_l2_matches_a_plain_sum() {
        let mut rng = Rng(7);
        for len in [0, 1, 7, 8, 9, 64, 255, 256] {
            let mut a = std::vec![0.0; len];
            let mut b = std::vec![0.0; len];
            rng.fill(&mut a);
            rng.fill(&mut b);
            let plain: f64 = a
                .iter()
                .zip(&b)
                .map(|(x, y)| ((x - y) as f64).powi(2))
                .sum();
            let got = squared_l2(&a, &b) as f64;
            assert!((got - plain).abs() <= 1e-5 * plain.max(1.0), "{len}");
            let b16: Vec<f16> = b.iter().map(|&v| f16::from_f32(v)).collect();
            let b_back: Vec<f32> = b16.iter().map(|v| v.to_f32()).collect();
            assert_eq!(squared_l2_f16(&a, &b16), squared_l2(&a, &b_back), "{len}");
        }
    }

    #[test]
    fn refined_l2_is_squared_l2_of_the_refined_vector() {
        let mut rng = Rng(13);
        for len in [0, 1, 7, 8, 9, 64, 255, 256] {
            let mut q = std::vec![0.0; len];
            rng.fill(&mut q);
            let codes = rng.i8s(len);
            let residuals = rng.i8s(len);
            let scale = 0.037;
            let x: Vec<f32> = codes
                .iter()
                .zip(&residuals)
                .map(|(&c, &r)| refined_value(scale, c, r))
                .collect();
            assert_eq!(
                squared_l2_i8_refined(&q, &codes, &residuals, scale).to_bits(),
                squared_l2(&q, &x).to_bits(),
                "{len}"
            );
        }
    }

    #[test]
    fn dot_norm_i8_is_bit_exact_with_the_reference() {
        let mut rng = Rng(11);
        for len in [0, 1, 15, 16, 17, 64, 256, 1000, 4099] {
            let q = rng.i8s(len);
            let x = rng.i8s(len);
            let want = dot_norm_i8_reference(&q, &x);
            for kernels in Kernels::supported() {
                assert_eq!(dot_norm_i8(kernels, &q, &x), want, "{kernels:?} {len}");
            }
            assert_eq!(dot_norm_i8_portable(&q, &x), want, "{len}");
        }
        // Extremes: -128 * -128 at the largest length the format allows.
        let len = 1 << 16; // the database format's `MAX_DIM`
        let q = std::vec![-128i8; len];
        let (dot, norm) = dot_norm_i8(Kernels::detect(), &q, &q);
        assert_eq!((dot, norm), dot_norm_i8_reference(&q, &q));
        assert_eq!((dot, norm), dot_norm_i8_portable(&q, &q));
        assert_eq!(dot, 1 << 30);
        let x = std::vec![127i8; len];
        assert_eq!(
            dot_norm_i8(Kernels::detect(), &q, &x),
            (-128 * 127 * len as i32, 127 * 127 * len as i32)
        );
    }

    /// Longer vectors than the format allows, whose sums overflow `i32`,
    /// never panic: every variant wraps modulo 2^32, the same.
    #[test]
    fn dot_norm_i8_wraps_past_the_exact_range() {
        for len in [(1 << 17) + 33, (1 << 18) + 16] {
            let q = std::vec![-128i8; len];
            let x = std::vec![-128i8; len];
            let y = std::vec![127i8; len];
            let square = (16384 * len as i64) as i32;
            let qy = (-128 * 127 * len as i64) as i32;
            let yy = (127 * 127 * len as i64) as i32;
            assert_eq!(dot_norm_i8_reference(&q, &x), (square, square));
            assert_eq!(dot_norm_i8_portable(&q, &x), (square, square));
            assert_eq!(dot_norm_i8_portable(&q, &y), (qy, yy));
            for kernels in Kernels::supported() {
                assert_eq!(
                    dot_norm_i8(kernels, &q, &x),
                    (square, square),
                    "{kernels:?}"
                );
                assert_eq!(dot_norm_i8(kernels, &q, &y), (qy, yy), "{kernels:?}");
                // Slices of different lengths: the common length.
                assert_eq!(
                    dot_norm_i8(kernels, &q, &x[..len - 1]),
                    dot_norm_i8_reference(&q[..len - 1], &x[..len - 1])
                );
            }
        }
    }
}
