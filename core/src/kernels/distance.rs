//! Distances between a query and one database descriptor: squared Euclidean
//! distance in f32 (f32 or f16 storage) and the int8 dot product with the
//! stored vector's squared norm, exact in `i32`.
//!
//! Every function reads the common length of its two slices.

use half::f16;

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
        for l in 0..LANES {
            let d = x[l] - y[l];
            acc[l] += d * d;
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
        for l in 0..LANES {
            let d = x[l] - y[l].to_f32();
            acc[l] += d * d;
        }
    }
    for (l, (x, y)) in ar.iter().zip(br).enumerate() {
        let d = x - y.to_f32();
        acc[l] += d * d;
    }
    acc.iter().sum()
}

/// `(sum q[i] * x[i], sum x[i] * x[i])` in `i32`: the portable scalar
/// reference. Exact (no overflow) for up to `2^16` elements (the database
/// format's `MAX_DIM`).
pub fn dot_norm_i8_reference(q: &[i8], x: &[i8]) -> (i32, i32) {
    let mut dot = 0i32;
    let mut norm = 0i32;
    for (&a, &b) in q.iter().zip(x) {
        dot += i32::from(a) * i32::from(b);
        norm += i32::from(b) * i32::from(b);
    }
    (dot, norm)
}

/// Lanes of [`dot_norm_i8`]'s partial sums.
const I8_LANES: usize = 16;

/// [`dot_norm_i8_reference`], bit for bit (integer sums are exact in any
/// order), with 16 independent partial sums of `i16` products so
/// that the compiler vectorises it (`pmaddwd` on x86, `smlal` on Arm).
pub fn dot_norm_i8(q: &[i8], x: &[i8]) -> (i32, i32) {
    let mut dot = [0i32; I8_LANES];
    let mut norm = [0i32; I8_LANES];
    let qc = q.chunks_exact(I8_LANES);
    let xc = x.chunks_exact(I8_LANES);
    let (qr, xr) = (qc.remainder(), xc.remainder());
    for (a, b) in qc.zip(xc) {
        for l in 0..I8_LANES {
            // |a * b| <= 2^14: exact in i16.
            dot[l] += i32::from(i16::from(a[l]) * i16::from(b[l]));
            norm[l] += i32::from(i16::from(b[l]) * i16::from(b[l]));
        }
    }
    let (d, n) = dot_norm_i8_reference(qr, xr);
    (dot.iter().sum::<i32>() + d, norm.iter().sum::<i32>() + n)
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
    fn dot_norm_i8_is_bit_exact_with_the_reference() {
        let mut rng = Rng(11);
        for len in [0, 1, 15, 16, 17, 64, 256, 1000, 4099] {
            let q = rng.i8s(len);
            let x = rng.i8s(len);
            assert_eq!(dot_norm_i8(&q, &x), dot_norm_i8_reference(&q, &x), "{len}");
        }
        // Extremes: -128 * -128 at the largest length the format allows.
        let len = crate::format::database::MAX_DIM;
        let q = std::vec![-128i8; len];
        let (dot, norm) = dot_norm_i8(&q, &q);
        assert_eq!((dot, norm), dot_norm_i8_reference(&q, &q));
        assert_eq!(dot, 1 << 30);
        let x = std::vec![127i8; len];
        assert_eq!(
            dot_norm_i8(&q, &x),
            (-128 * 127 * len as i32, 127 * 127 * len as i32)
        );
    }
}
