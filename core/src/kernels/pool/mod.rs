//! Max pooling over k x k taps, f32 and int8: plain (padding reads minus
//! infinity, or is skipped) and spherical (each tap bilinearly sampled,
//! outside neighbours read zero). The references are here;
//! [`bilinear_i8`] is the int8 spherical pool in the form every target runs.

pub mod bilinear_i8;

use crate::error::{Error, Result};
use crate::kernels::gather::pixel;
use crate::kernels::taps::{BilinearTap, OUTSIDE};

/// One output row of a plain max-pool: `idx` from
/// [`super::gather::plain_row_indices`] (`[taps][out_w]`), `src` `[pixels][c]`,
/// `out` `[out_w][c]`. Padding taps are skipped (PyTorch pads with -inf).
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn max_pool_row(
    src: &[f32],
    c: usize,
    idx: &[u32],
    taps: usize,
    out: &mut [f32],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    if Some(out.len()) != out_w.checked_mul(c) {
        return Err(Error::BadGraph);
    }
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(f32::NEG_INFINITY);
        for t in 0..taps {
            // `wo < out_w`, `t < taps`: below `taps * out_w = idx.len()`.
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                continue;
            }
            let px = pixel(src, index, c)?;
            dst.iter_mut().zip(px).for_each(|(o, &x)| *o = o.max(x));
        }
    }
    Ok(())
}

/// One output row of the spherical max-pool: `taps_row` from
/// [`crate::sphere::BilinearTable::fill_row`] (`[taps][out_w]`), `src`
/// `[pixels][c]`, `out` `[out_w][c]`.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn bilinear_max_pool_row(
    src: &[f32],
    c: usize,
    taps_row: &[BilinearTap],
    taps: usize,
    out: &mut [f32],
) -> Result<()> {
    if taps == 0 || c == 0 || !taps_row.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = taps_row.len() / taps;
    if Some(out.len()) != out_w.checked_mul(c) {
        return Err(Error::BadGraph);
    }
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(f32::NEG_INFINITY);
        for t in 0..taps {
            // `wo < out_w`, `t < taps`: below `taps * out_w = taps_row.len()`.
            let tap = taps_row.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            let mut corner: [&[f32]; 4] = [&[]; 4];
            let mut weight = [0.0f32; 4];
            for n in 0..4 {
                if tap.idx[n] != OUTSIDE {
                    corner[n] = pixel(src, tap.idx[n], c)?;
                    weight[n] = tap.weight[n];
                }
            }
            for (ch, o) in dst.iter_mut().enumerate() {
                let mut v = 0.0;
                for n in 0..4 {
                    if let Some(&x) = corner[n].get(ch) {
                        v += x * weight[n];
                    }
                }
                *o = o.max(v);
            }
        }
    }
    Ok(())
}

/// One output row of a plain int8 max-pool, same contract as
/// [`max_pool_row`]: `idx` `[taps][out_w]`, `src` `[pixels][c]`,
/// `out` `[out_w][c]`; padding taps are skipped (an output whose taps are all
/// padding is -128). Max-pooling commutes with the (monotone) quantization,
/// so input and output share scale and zero point.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn max_pool_row_i8(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    out: &mut [i8],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    if Some(out.len()) != out_w.checked_mul(c) {
        return Err(Error::BadGraph);
    }
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(i8::MIN);
        for t in 0..taps {
            // `wo < out_w`, `t < taps`: below `taps * out_w = idx.len()`.
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                continue;
            }
            let px = pixel(src, index, c)?;
            dst.iter_mut().zip(px).for_each(|(o, &x)| *o = (*o).max(x));
        }
    }
    Ok(())
}

/// A bilinear weight in Q15: `floor(w * 2^15 + 1/2)` (nearest, ties up),
/// clamped to `-2^15 ..= 2^15`; NaN gives 0. `w * 2^15` and the `+ 1/2` are
/// exact in `f32` for `|w| <= 128`, so this is identical on every target.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn q15_weight(w: f32) -> i32 {
    let x = libm::floorf(w * 32768.0 + 0.5);
    // `as` saturates and maps NaN to 0.
    (x as i32).clamp(-32768, 32768)
}

/// The output width of one int8 bilinear max-pool row, after checking its
/// arguments (`taps` and `c` non-zero, `taps_row_len` a multiple of `taps`,
/// `out_len = out_w * c`, `zero_point` in `-128 ..= 127`; else
/// [`Error::BadGraph`]): shared by [`bilinear_max_pool_row_i8`] and its
/// straight-loop form.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub(crate) fn bilinear_row_width_i8(
    c: usize,
    zero_point: i32,
    taps_row_len: usize,
    taps: usize,
    out_len: usize,
) -> Result<usize> {
    if taps == 0
        || c == 0
        || !taps_row_len.is_multiple_of(taps)
        || !(-128..=127).contains(&zero_point)
    {
        return Err(Error::BadGraph);
    }
    let out_w = taps_row_len / taps;
    if Some(out_len) != out_w.checked_mul(c) {
        return Err(Error::BadGraph);
    }
    Ok(out_w)
}

/// One output row of the spherical bilinear max-pool on int8, with the same
/// scale and zero point in and out (`taps_row` and shapes as in
/// [`bilinear_max_pool_row`]).
///
/// Each tap's weights are converted to Q15 by [`q15_weight`]; the tap value is
/// `clamp(z + floor((sum_n w_n * (q_n - z) + 2^14) / 2^15), -128, 127)`
/// (nearest, ties toward plus infinity), where [`OUTSIDE`] neighbours
/// contribute 0 (real zero); the output is the max over the taps. `zero_point`
/// must be in `-128 ..= 127`; bad lengths or indices are
/// [`Error::BadGraph`].
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn bilinear_max_pool_row_i8(
    src: &[i8],
    c: usize,
    zero_point: i32,
    taps_row: &[BilinearTap],
    taps: usize,
    out: &mut [i8],
) -> Result<()> {
    let out_w = bilinear_row_width_i8(c, zero_point, taps_row.len(), taps, out.len())?;
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(i8::MIN);
        for t in 0..taps {
            // `wo < out_w`, `t < taps`: below `taps * out_w = taps_row.len()`.
            let tap = taps_row.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            let mut corner: [&[i8]; 4] = [&[]; 4];
            let mut weight = [0i32; 4];
            for (nb, (cn, wq)) in corner.iter_mut().zip(weight.iter_mut()).enumerate() {
                if tap.idx[nb] != OUTSIDE {
                    *cn = pixel(src, tap.idx[nb], c)?;
                    *wq = q15_weight(tap.weight[nb]);
                }
            }
            for (ch, o) in dst.iter_mut().enumerate() {
                let mut s = 0i32;
                for (cn, &wq) in corner.iter().zip(&weight) {
                    if let Some(&q) = cn.get(ch) {
                        // |wq| <= 2^15, |q - z| <= 255: |s| < 2^26.
                        s += wq * (i32::from(q) - zero_point);
                    }
                }
                let v = (zero_point + ((s + (1 << 14)) >> 15)).clamp(-128, 127) as i8;
                *o = (*o).max(v);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::quantize::dequantize;
    use crate::kernels::test_rng::Rng;
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn plain_pool_skips_padding() {
        let src = [-5.0, -7.0]; // 2 pixels, 1 channel
        let mut out = [0.0];
        max_pool_row(&src, 1, &[OUTSIDE, 0, 1], 3, &mut out).unwrap();
        assert_eq!(out, [-5.0]);
    }

    #[test]
    fn bilinear_pool_weights_and_zero_outside() {
        let src = [2.0, 4.0];
        let tap = BilinearTap {
            idx: [0, 1, OUTSIDE, OUTSIDE],
            weight: [0.25, 0.25, 0.25, 0.25],
        };
        let mut out = [0.0];
        bilinear_max_pool_row(&src, 1, &[tap], 1, &mut out).unwrap();
        assert_eq!(out, [1.5]);
    }

    #[test]
    fn int8_max_pool_skips_padding() {
        let src = [-5i8, -7, 127, -128]; // 2 pixels x 2 channels
        let mut out = [0i8; 2];
        max_pool_row_i8(&src, 2, &[OUTSIDE, 0, 1], 3, &mut out).unwrap();
        assert_eq!(out, [127, -7]);
        max_pool_row_i8(&src, 2, &[OUTSIDE, OUTSIDE], 2, &mut out).unwrap();
        assert_eq!(out, [-128, -128]);
        let bad = Err(Error::BadGraph);
        assert_eq!(max_pool_row_i8(&src, 2, &[2], 1, &mut out), bad);
        assert_eq!(max_pool_row_i8(&src, 2, &[0, 1], 1, &mut out), bad);
        assert_eq!(max_pool_row_i8(&src, 2, &[0, 1, 0], 2, &mut out), bad);
        assert_eq!(max_pool_row_i8(&src, 0, &[0], 1, &mut []), bad);
    }

    #[test]
    fn int8_bilinear_pool_rounds_and_saturates() {
        let tap = |idx: [u32; 4], weight: [f32; 4]| BilinearTap { idx, weight };
        // Real values (z = -10): 12 and 14 -> 0.25 * (12 + 14) = 6.5 -> 7.
        let src = [2i8, 4, 127, -128];
        let mut out = [0i8];
        let t = tap([0, 1, OUTSIDE, OUTSIDE], [0.25; 4]);
        bilinear_max_pool_row_i8(&src, 1, -10, &[t], 1, &mut out).unwrap();
        assert_eq!(out, [-3]);
        // All outside: real zero.
        let t0 = tap([OUTSIDE; 4], [0.25; 4]);
        bilinear_max_pool_row_i8(&src, 1, -10, &[t0], 1, &mut out).unwrap();
        assert_eq!(out, [-10]);
        // Max over taps: the outside tap (real 0) beats a negative one.
        let neg = tap([3, 3, 3, 3], [0.25; 4]);
        bilinear_max_pool_row_i8(&src, 1, -10, &[neg, t0], 2, &mut out).unwrap();
        assert_eq!(out, [-10]);
        // Saturation: weights summing above 1 on 127 with z = -128.
        let hot = tap([2, 2, 2, 2], [0.5; 4]);
        bilinear_max_pool_row_i8(&src, 1, -128, &[hot], 1, &mut out).unwrap();
        assert_eq!(out, [127]);
        let cold = tap([3, 3, 3, 3], [0.5; 4]);
        bilinear_max_pool_row_i8(&src, 1, 127, &[cold], 1, &mut out).unwrap();
        assert_eq!(out, [-128]);
        // Ties round up: real -1 * 0.5 = -0.5 -> 0.
        let half = tap([0, OUTSIDE, OUTSIDE, OUTSIDE], [0.5, 0.0, 0.0, 0.0]);
        bilinear_max_pool_row_i8(&[-1], 1, 0, &[half], 1, &mut out).unwrap();
        assert_eq!(out, [0]);
        // Close to the float pool on random data.
        let mut rng = Rng(77);
        let c = 8;
        let px = rng.i8s(6 * c);
        let taps: Vec<BilinearTap> = (0..9 * 5)
            .map(|_| {
                let wx = (rng.next() % 1000) as f32 / 1000.0;
                let wy = (rng.next() % 1000) as f32 / 1000.0;
                let mut idx = [0u32; 4];
                for i in &mut idx {
                    *i = if rng.next().is_multiple_of(5) {
                        OUTSIDE
                    } else {
                        rng.next() % 6
                    };
                }
                let mut w = [
                    (1.0 - wx) * (1.0 - wy),
                    wx * (1.0 - wy),
                    (1.0 - wx) * wy,
                    wx * wy,
                ];
                for (wi, ii) in w.iter_mut().zip(&idx) {
                    if *ii == OUTSIDE {
                        *wi = 0.0;
                    }
                }
                tap(idx, w)
            })
            .collect();
        let (s, z) = (0.05f32, 3);
        let mut q_out = vec![0i8; 5 * c];
        bilinear_max_pool_row_i8(&px, c, z, &taps, 9, &mut q_out).unwrap();
        let mut real = vec![0.0f32; 6 * c];
        dequantize(&px, s, z, &mut real).unwrap();
        let mut f_out = vec![0.0f32; 5 * c];
        crate::kernels::pool::bilinear_max_pool_row(&real, c, &taps, 9, &mut f_out).unwrap();
        for (q, f) in q_out.iter().zip(&f_out) {
            let want = (f / s).round() as i32 + z;
            assert!(
                (i32::from(*q) - want.clamp(-128, 127)).abs() <= 1,
                "{q} {f}"
            );
        }
        let bad = Err(Error::BadGraph);
        assert_eq!(
            bilinear_max_pool_row_i8(&src, 1, -10, &[t], 2, &mut out),
            bad
        );
        assert_eq!(
            bilinear_max_pool_row_i8(&src, 1, 200, &[t], 1, &mut out),
            bad
        );
        assert_eq!(bilinear_max_pool_row_i8(&src, 2, 0, &[t], 1, &mut out), bad);
        let far = tap([4, 0, 0, 0], [0.25; 4]);
        assert_eq!(
            bilinear_max_pool_row_i8(&src, 1, 0, &[far], 1, &mut out),
            bad
        );
        assert_eq!(bilinear_max_pool_row_i8(&src, 0, 0, &[t], 1, &mut []), bad);
    }

    /// Sizes whose products overflow `usize` (standing in for Cortex-M's
    /// 32-bit overflows) are errors, never panics.
    #[test]
    fn pools_reject_absurd_sizes() {
        let bad = Err(Error::BadGraph);
        let half = usize::MAX / 2 + 1;
        let src = [1.0f32; 4];
        let src8 = [1i8; 4];
        let tap = BilinearTap {
            idx: [0, 1, OUTSIDE, OUTSIDE],
            weight: [0.25; 4],
        };
        let mut out = [0.0f32; 4];
        let mut out8 = [0i8; 4];
        for c in [half, usize::MAX, 1 << 62] {
            for n in [0, 1, 2, 4] {
                // `out_w * c` overflows (out_w = 2, 4).
                let idx = [0u32; 4];
                assert_eq!(max_pool_row(&src, c, &idx, 1, &mut out[..n]), bad);
                assert_eq!(max_pool_row_i8(&src8, c, &idx, 1, &mut out8[..n]), bad);
                let taps = [tap; 4];
                assert_eq!(bilinear_max_pool_row(&src, c, &taps, 1, &mut out[..n]), bad);
                assert_eq!(
                    bilinear_max_pool_row_i8(&src8, c, 0, &taps, 1, &mut out8[..n]),
                    bad
                );
                // One output column, an output too short for `c`.
                assert_eq!(max_pool_row(&src, c, &[1], 1, &mut out[..n]), bad);
                assert_eq!(max_pool_row_i8(&src8, c, &[1], 1, &mut out8[..n]), bad);
            }
        }
        // Huge indices on a valid shape.
        for index in [u32::MAX - 1, 1 << 31, 4] {
            assert_eq!(max_pool_row(&src, 2, &[index], 1, &mut out[..2]), bad);
            assert_eq!(max_pool_row_i8(&src8, 2, &[index], 1, &mut out8[..2]), bad);
            let far = BilinearTap {
                idx: [index, 0, 0, 0],
                weight: [0.25; 4],
            };
            assert_eq!(
                bilinear_max_pool_row(&src, 2, &[far], 1, &mut out[..2]),
                bad
            );
            assert_eq!(
                bilinear_max_pool_row_i8(&src8, 2, 0, &[far], 1, &mut out8[..2]),
                bad
            );
        }
        // `usize::MAX` taps and no column: nothing to do.
        assert_eq!(max_pool_row(&src, 1, &[], usize::MAX, &mut []), Ok(()));
        assert_eq!(
            bilinear_max_pool_row(&src, 1, &[], usize::MAX, &mut []),
            Ok(())
        );
        assert_eq!(
            bilinear_row_width_i8(half, 0, 2, 1, 0),
            Err(Error::BadGraph)
        );
    }

    #[test]
    fn int8_q15_weights() {
        assert_eq!(q15_weight(0.0), 0);
        assert_eq!(q15_weight(1.0), 32768);
        assert_eq!(q15_weight(0.5), 16384);
        assert_eq!(q15_weight(1.5 / 32768.0), 2); // tie up
        assert_eq!(q15_weight(-1.5 / 32768.0), -1); // tie up
        assert_eq!(q15_weight(f32::NAN), 0);
        assert_eq!(q15_weight(f32::INFINITY), 32768);
        assert_eq!(q15_weight(-1e30), -32768);
    }
}
