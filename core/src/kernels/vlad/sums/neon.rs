//! AArch64 NEON kernel of the logits (every AArch64 CPU): 8 features
//! sign-extended to `i16` (`sxtl`, `vmovl_s8`), multiplied by 8 weights into
//! `i32` lanes (`smlal` / `smlal2`, `vmlal_s16` / `vmlal_high_s16`: exact
//! products, wrapping sums), reduced with `addv`. The aggregation runs the
//! portable code.

use core::arch::aarch64::{
    int16x8_t, int32x4_t, vaddvq_s32, vdupq_n_s32, vget_low_s16, vld1_s8, vld1q_s16,
    vmlal_high_s16, vmlal_s16, vmovl_s8,
};

/// `out[r][cc] = sum_p x[r][p] * w[cc][p]` over `p < c` for rows of
/// `c` features and `c` weights (wrapping); rows shorter than `c` give
/// zeros.
#[inline(always)]
fn tile<const R: usize, const C: usize>(x: [&[i8]; R], w: [&[i16]; C], c: usize) -> [[i32; C]; R] {
    let mut out = [[0i32; C]; R];
    if x.iter().any(|r| r.len() < c) || w.iter().any(|r| r.len() < c) {
        return out;
    }
    let full = c / 8 * 8;
    // SAFETY: NEON is part of the AArch64 base architecture. Every row
    // holds at least `c` elements (checked above); the loads read elements
    // `p .. p + 8` with `p + 8 <= full <= c` (8 bytes of `x`, 16 of `w`).
    unsafe {
        let mut acc: [[int32x4_t; C]; R] = [[vdupq_n_s32(0); C]; R];
        let mut p = 0;
        while p < full {
            let xv: [int16x8_t; R] =
                core::array::from_fn(|r| vmovl_s8(vld1_s8(x[r].as_ptr().add(p))));
            for (cc, wr) in w.iter().enumerate() {
                let wv = vld1q_s16(wr.as_ptr().add(p));
                let wl = vget_low_s16(wv);
                for (acc_r, xr) in acc.iter_mut().zip(&xv) {
                    let lo = vmlal_s16(acc_r[cc], vget_low_s16(*xr), wl);
                    acc_r[cc] = vmlal_high_s16(lo, *xr, wv);
                }
            }
            p += 8;
        }
        for ((o_r, acc_r), xr) in out.iter_mut().zip(&acc).zip(&x) {
            for ((o, &v), wr) in o_r.iter_mut().zip(acc_r).zip(&w) {
                let mut s = vaddvq_s32(v);
                for (&a, &b) in xr.iter().zip(wr.iter()).take(c).skip(full) {
                    s = s.wrapping_add(i32::from(a) * i32::from(b));
                }
                *o = s;
            }
        }
    }
    out
}

/// [`super::logits`] with `smlal`: tiles of 4 rows x 4 clusters (16
/// accumulators), the last rows and clusters one at a time.
pub fn logits(n: usize, c: usize, k: usize, q: &[i8], w: &[i16], out: &mut [i32]) {
    super::logits_by_tiles::<Tiles, 4>(n, c, k, q, w, out);
}

/// This module's [`tile`].
struct Tiles;

impl super::LogitsTile for Tiles {
    #[inline(always)]
    fn tile<const R: usize, const C: usize>(
        x: [&[i8]; R],
        w: [&[i16]; C],
        c: usize,
    ) -> [[i32; C]; R] {
        tile::<R, C>(x, w, c)
    }
}
