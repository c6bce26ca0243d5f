//! The spherical bilinear max-pool on int8 in a form with a straight channel
//! loop (no per-channel bounds checks or branches), the form the int8 graph
//! runs on every target: Cortex-M has no branches per channel, and LLVM
//! vectorises the loop (on x86-64 the AVX2 build runs it about 5x faster
//! than the reference form). Bit-identical to the reference
//! [`super::pool::bilinear_max_pool_row_i8`].

use crate::error::{Error, Result};
use crate::kernels::pool::bilinear_row_width_i8;
#[cfg(test)]
use crate::kernels::pool::q15_weight;
use crate::kernels::taps::{BilinearTap, OUTSIDE};

/// One output row of the spherical bilinear max-pool on int8, same contract
/// and results as [`super::pool::bilinear_max_pool_row_i8`]: tap value
/// `clamp(z + floor((sum_n w_n * (q_n - z) + 2^14) / 2^15), -128, 127)` with
/// the Q15 weights of [`q15_weight`](crate::kernels::pool::q15_weight) and
/// [`OUTSIDE`] neighbours contributing 0; the output is the max over the taps.
///
/// Computed as `sum_n w_n * q_n - z * sum_n w_n` (exact in `i32`: `|w_n| <=
/// 2^15`), with an outside neighbour read from an inside one at weight 0 (or,
/// when all four are outside, the tap value is the constant `clamp(z)`).
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn bilinear_max_pool_row_i8_flat(
    src: &[i8],
    c: usize,
    zero_point: i32,
    taps_row: &[BilinearTap],
    taps: usize,
    out: &mut [i8],
) -> Result<()> {
    let out_w = bilinear_row_width_i8(c, zero_point, taps_row.len(), taps, out.len())?;
    let pixel = |index: u32| -> Result<&[i8]> {
        let start = (index as usize).checked_mul(c).ok_or(Error::BadGraph)?;
        src.get(start..start + c).ok_or(Error::BadGraph)
    };
    let z = zero_point;
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(i8::MIN);
        for t in 0..taps {
            let tap = taps_row.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            let Some(&any) = tap.idx.iter().find(|&&i| i != OUTSIDE) else {
                // All four outside: every channel's tap value is clamp(z).
                let v = z.clamp(-128, 127) as i8;
                dst.iter_mut().for_each(|o| *o = (*o).max(v));
                continue;
            };
            let mut corner: [&[i8]; 4] = [&[]; 4];
            let mut weight = [0i32; 4];
            for ((cn, wq), (&i, &w)) in corner
                .iter_mut()
                .zip(weight.iter_mut())
                .zip(tap.idx.iter().zip(&tap.weight))
            {
                if i == OUTSIDE {
                    *cn = pixel(any)?;
                } else {
                    *cn = pixel(i)?;
                    *wq = q15_weight_trunc(w);
                }
            }
            let [w0, w1, w2, w3] = weight;
            // |w_n| <= 2^15, |z| <= 128: no overflow.
            let offset = (1 << 14) - z * (w0 + w1 + w2 + w3);
            let [c0, c1, c2, c3] = corner;
            let cells = dst.iter_mut().zip(c0).zip(c1).zip(c2).zip(c3);
            for ((((o, &q0), &q1), &q2), &q3) in cells {
                let s = w0 * i32::from(q0)
                    + w1 * i32::from(q1)
                    + w2 * i32::from(q2)
                    + w3 * i32::from(q3)
                    + offset;
                let v = (z + (s >> 15)).clamp(-128, 127) as i8;
                *o = (*o).max(v);
            }
        }
    }
    Ok(())
}

/// [`q15_weight`] with `floorf` (a software routine on Cortex-M) only for
/// negative `x = w * 2^15 + 1/2` (never for bilinear weights, which lie in
/// `0 ..= 1`): for `x >= 0` `floor(x)` is the truncation, and `x as i32`
/// saturates like `floorf(x) as i32`; NaN gives 0 both ways. The clamp is
/// the same.
#[inline(always)]
fn q15_weight_trunc(w: f32) -> i32 {
    let x = w * 32768.0 + 0.5;
    let t = if x < 0.0 {
        libm::floorf(x) as i32
    } else {
        x as i32
    };
    t.clamp(-32768, 32768)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::pool::bilinear_max_pool_row_i8;
    use crate::kernels::test_rng::Rng;
    use std::vec;
    use std::vec::Vec;

    /// The truncating Q15 weight against `q15_weight` on a spread of every
    /// `f32` bit pattern (a stride coprime to 2^32), and the edges.
    #[test]
    fn q15_weight_trunc_equals_q15_weight() {
        let edges = [
            0.0f32,
            -0.0,
            1.0,
            -1.0,
            0.5,
            -0.5,
            1.0 / 65536.0,
            -1.0 / 65536.0,
            1.5 / 65536.0,
            -1.5 / 65536.0,
            65536.0,
            -65536.0,
            2.0e9,
            -2.0e9,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
        ];
        for w in edges {
            assert_eq!(q15_weight_trunc(w), q15_weight(w), "{w}");
        }
        let mut bits = 0u32;
        for _ in 0..(1u32 << 22) {
            let w = f32::from_bits(bits);
            assert_eq!(q15_weight_trunc(w), q15_weight(w), "{bits:#x}");
            bits = bits.wrapping_add(1021);
        }
        // Every weight near the range's ends and around the half-way
        // points.
        for i in -70_000i32..=70_000 {
            for d in [-1, 0, 1] {
                let w = f32::from_bits(((i as f32) / 32768.0).to_bits().wrapping_add(d as u32));
                assert_eq!(q15_weight_trunc(w), q15_weight(w), "{w}");
                let h = (i as f32 + 0.5) / 32768.0;
                assert_eq!(q15_weight_trunc(h), q15_weight(h), "{h}");
            }
        }
    }

    #[test]
    fn flat_bilinear_pool_equals_reference() {
        let mut rng = Rng(0x600d_f00d);
        for c in [1, 3, 8, 16, 17] {
            let (pixels, taps, out_w) = (30, 9, 6);
            let src = rng.i8s(pixels * c);
            let taps_row: Vec<BilinearTap> = (0..taps * out_w)
                .map(|_| {
                    let mut tap = BilinearTap::default();
                    for n in 0..4 {
                        tap.idx[n] = match rng.below(4) {
                            0 => OUTSIDE,
                            _ => rng.below(pixels) as u32,
                        };
                        tap.weight[n] = match rng.below(8) {
                            0 => 1.0,
                            1 => -0.25,
                            _ => rng.f32().abs(),
                        };
                    }
                    if rng.below(6) == 0 {
                        tap.idx = [OUTSIDE; 4];
                    }
                    tap
                })
                .collect();
            for z in [-128, -3, 0, 127] {
                let mut want = vec![0i8; out_w * c];
                let mut got = vec![0i8; out_w * c];
                bilinear_max_pool_row_i8(&src, c, z, &taps_row, taps, &mut want).unwrap();
                bilinear_max_pool_row_i8_flat(&src, c, z, &taps_row, taps, &mut got).unwrap();
                assert_eq!(got, want, "c {c} z {z}");
            }
            let mut bad = taps_row.clone();
            bad[0].idx[0] = pixels as u32;
            let mut out = vec![0i8; out_w * c];
            assert!(bilinear_max_pool_row_i8_flat(&src, c, 0, &bad, taps, &mut out).is_err());
        }
    }
}
