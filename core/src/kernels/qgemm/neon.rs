//! AArch64 NEON micro-kernels (every AArch64 CPU): each dot product is a
//! 4-lane `i32` accumulator. Per 16 bytes of a row pair, `smull` / `smull2`
//! (`vmull_s8`, `vmull_high_s8`) give 16 exact `i16` products and `sadalp`
//! (`vpadalq_s16`) adds them in adjacent pairs into the `i32` lanes, so no
//! sum is ever held in 16 bits (two `-128 * -128` products would overflow
//! `i16`). The last `k % 16` bytes are one more step on zero-padded copies;
//! the lanes are reduced with `addv` (`vaddvq_s32`), all sums wrapping
//! modulo 2^32 as the reference's.

use core::arch::aarch64::{
    int32x4_t, int8x16_t, vaddvq_s32, vdupq_n_s32, vget_low_s8, vld1q_s8, vmull_high_s8, vmull_s8,
    vpadalq_s16,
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
    // SAFETY: every row holds at least `k` bytes (checked above) and the
    // loads read bytes `p .. p + 16` with `p + 16 <= full <= k`, or a
    // 16-byte local array. NEON is part of the AArch64 base architecture
    // (the build's target features), so its intrinsics run on every AArch64
    // CPU.
    unsafe {
        let mut acc: [[int32x4_t; C]; R] = [[vdupq_n_s32(0); C]; R];
        let mut p = 0;
        while p < full {
            let av: [int8x16_t; R] = core::array::from_fn(|r| vld1q_s8(a[r].as_ptr().add(p)));
            let bv: [int8x16_t; C] = core::array::from_fn(|c| vld1q_s8(b[c].as_ptr().add(p)));
            step(&mut acc, &av, &bv);
            p += 16;
        }
        if full < k {
            // The last `k % 16` bytes, zero-padded (zeros add nothing).
            let ap: [[i8; 16]; R] = core::array::from_fn(|r| padded(a[r], full, k));
            let bp: [[i8; 16]; C] = core::array::from_fn(|c| padded(b[c], full, k));
            let av: [int8x16_t; R] = core::array::from_fn(|r| vld1q_s8(ap[r].as_ptr()));
            let bv: [int8x16_t; C] = core::array::from_fn(|c| vld1q_s8(bp[c].as_ptr()));
            step(&mut acc, &av, &bv);
        }
        for (out_r, acc_r) in out.iter_mut().zip(&acc) {
            for (o, v) in out_r.iter_mut().zip(acc_r) {
                *o = vaddvq_s32(*v);
            }
        }
    }
    out
}

/// `acc[r][c] += a[r] * b[c]` for 16 bytes: `smull` / `smull2` to exact
/// `i16` products, `sadalp` adds them in pairs to the `i32` lanes.
#[inline(always)]
fn step<const R: usize, const C: usize>(
    acc: &mut [[int32x4_t; C]; R],
    a: &[int8x16_t; R],
    b: &[int8x16_t; C],
) {
    for (c, bv) in b.iter().enumerate() {
        // SAFETY: NEON is part of the AArch64 base architecture (these
        // intrinsics only read and write registers).
        unsafe {
            let bl = vget_low_s8(*bv);
            for (acc_r, av) in acc.iter_mut().zip(a) {
                let lo = vmull_s8(vget_low_s8(*av), bl);
                let hi = vmull_high_s8(*av, *bv);
                acc_r[c] = vpadalq_s16(vpadalq_s16(acc_r[c], lo), hi);
            }
        }
    }
}

/// Bytes `p .. k` of `x` (fewer than 16), zero-padded to 16.
#[inline(always)]
pub(super) fn padded(x: &[i8], p: usize, k: usize) -> [i8; 16] {
    let mut v = [0i8; 16];
    for (d, s) in v.iter_mut().zip(x.get(p..k).unwrap_or(&[])) {
        *d = *s;
    }
    v
}
