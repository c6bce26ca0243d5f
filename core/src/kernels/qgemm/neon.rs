//! AArch64 NEON micro-kernels (every AArch64 CPU): each dot product is a
//! 4-lane `i32` accumulator. Per 16 bytes of a row pair, `smull` / `smull2`
//! (`vmull_s8`, `vmull_high_s8`) give 16 exact `i16` products and `sadalp`
//! (`vpadalq_s16`) adds them in adjacent pairs into the `i32` lanes, so no
//! sum is ever held in 16 bits (two `-128 * -128` products would overflow
//! `i16`). An 8-byte step takes the rest of `k` down to `k % 8` bytes, which
//! are a scalar loop; the lanes are reduced with `addv` (`vaddvq_s32`),
//! all sums wrapping modulo 2^32 as the reference's.

use core::arch::aarch64::{
    int32x4_t, int8x16_t, vaddvq_s32, vdupq_n_s32, vget_low_s8, vld1_s8, vld1q_s8, vmull_high_s8,
    vmull_s8, vpadalq_s16,
};

/// Rows of `a` per tile.
pub const MR: usize = 4;
/// Columns of `c` per tile.
pub const NR: usize = 4;
/// Columns per single-row tile.
pub const NR1: usize = 8;

/// Kernel name.
pub const NAME: &str = "neon";

/// The plain kernel needs no offset correction.
#[inline(always)]
pub fn column_offset(_b_row: &[i8]) -> i32 {
    0
}

/// `out[r][c] = sum_p a[r][p] * b[c][p]` (wrapping) over `p < k`; rows
/// shorter than `k` give zeros.
#[inline(never)]
pub fn tile<const R: usize, const C: usize>(
    a: &[&[i8]; R],
    b: &[&[i8]; C],
    k: usize,
) -> [[i32; C]; R] {
    let mut out = [[0i32; C]; R];
    if a.iter().chain(b.iter()).any(|x| x.len() < k) {
        return out;
    }
    let full = k / 16 * 16;
    let half = k / 8 * 8;
    // SAFETY: every row holds at least `k` bytes (checked above); the
    // 16-byte loads read bytes `p .. p + 16` with `p + 16 <= full <= k`, the
    // 8-byte ones bytes `full .. full + 8` only when `full + 8 <= half <= k`.
    // NEON is part of the AArch64 base architecture (the build's target
    // features), so its intrinsics run on every AArch64 CPU.
    unsafe {
        let mut acc: [[int32x4_t; C]; R] = [[vdupq_n_s32(0); C]; R];
        let mut p = 0;
        while p < full {
            let av: [int8x16_t; R] = core::array::from_fn(|r| vld1q_s8(a[r].as_ptr().add(p)));
            for (c, bc) in b.iter().enumerate() {
                let bv = vld1q_s8(bc.as_ptr().add(p));
                let bl = vget_low_s8(bv);
                for (acc_r, av) in acc.iter_mut().zip(&av) {
                    let lo = vmull_s8(vget_low_s8(*av), bl);
                    let hi = vmull_high_s8(*av, bv);
                    acc_r[c] = vpadalq_s16(vpadalq_s16(acc_r[c], lo), hi);
                }
            }
            p += 16;
        }
        if full < half {
            for (acc_r, ar) in acc.iter_mut().zip(a) {
                let av = vld1_s8(ar.as_ptr().add(full));
                for (acc_rc, bc) in acc_r.iter_mut().zip(b) {
                    let bv = vld1_s8(bc.as_ptr().add(full));
                    *acc_rc = vpadalq_s16(*acc_rc, vmull_s8(av, bv));
                }
            }
        }
        for ((out_r, acc_r), ar) in out.iter_mut().zip(&acc).zip(a) {
            for ((o, v), bc) in out_r.iter_mut().zip(acc_r).zip(b) {
                let mut s = vaddvq_s32(*v);
                for (&x, &w) in ar.iter().zip(bc.iter()).take(k).skip(half) {
                    s = s.wrapping_add(i32::from(x) * i32::from(w));
                }
                *o = s;
            }
        }
    }
    out
}
