//! AArch64 dot-product micro-kernels (the `dotprod` extension, Armv8.2-A
//! and later; optional there, standard from Armv8.4-A): one `sdot` per 16
//! bytes of a row pair adds four sums of four exact `i8 * i8` products (at
//! most `4 * 2^14` in magnitude) to the four `i32` lanes of the dot
//! product's accumulator, wrapping modulo 2^32 as the reference's sums. The
//! last `k % 16` bytes are one more step on zero-padded copies; the lanes
//! are reduced with `addv` (`vaddvq_s32`). `sdot` is issued with `asm!`: its intrinsic
//! (`vdotq_s32`) is not stable.

use core::arch::aarch64::{int32x4_t, int8x16_t, vaddvq_s32, vdupq_n_s32, vld1q_s8};
use core::arch::asm;

use super::neon::padded;

/// Rows of `a` per tile.
pub const MR: usize = 4;
/// Columns of `c` per tile.
pub const NR: usize = 4;
/// Columns per single-row tile.
pub const NR1: usize = 8;

/// Kernel name.
pub const NAME: &str = "neon-dot";

/// The plain kernel needs no offset correction.
#[inline(always)]
pub fn column_offset(_b_row: &[i8]) -> i32 {
    0
}

/// `acc[l] += sum_{q < 4} a[4 l + q] * b[4 l + q]` (`sdot`), wrapping.
#[inline(always)]
fn sdot(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: `sdot` reads and writes only the three vector registers
    // given (no memory, no flags, no stack); the function calling it is
    // compiled with `dotprod`, which the caller of the kernel guarantees.
    unsafe {
        asm!(
            "sdot {acc:v}.4s, {a:v}.16b, {b:v}.16b",
            acc = inout(vreg) acc,
            a = in(vreg) a,
            b = in(vreg) b,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

/// `out[r][c] = sum_p a[r][p] * b[c][p]` (wrapping) over `p < k`; rows
/// shorter than `k` give zeros.
#[inline(never)]
#[target_feature(enable = "neon,dotprod")]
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
    // 16-byte local array. NEON is part of the AArch64 base architecture;
    // `dotprod` is this function's.
    unsafe {
        let mut acc: [[int32x4_t; C]; R] = [[vdupq_n_s32(0); C]; R];
        let mut p = 0;
        while p < full {
            let av: [int8x16_t; R] = core::array::from_fn(|r| vld1q_s8(a[r].as_ptr().add(p)));
            for (c, bc) in b.iter().enumerate() {
                let bv = vld1q_s8(bc.as_ptr().add(p));
                for (acc_r, av) in acc.iter_mut().zip(&av) {
                    acc_r[c] = sdot(acc_r[c], *av, bv);
                }
            }
            p += 16;
        }
        if full < k {
            // The last `k % 16` bytes, zero-padded (zeros add nothing).
            let ap: [[i8; 16]; R] = core::array::from_fn(|r| padded(a[r], full, k));
            let av: [int8x16_t; R] = core::array::from_fn(|r| vld1q_s8(ap[r].as_ptr()));
            for (c, bc) in b.iter().enumerate() {
                let bp = padded(bc, full, k);
                let bv = vld1q_s8(bp.as_ptr());
                for (acc_r, av) in acc.iter_mut().zip(&av) {
                    acc_r[c] = sdot(acc_r[c], *av, bv);
                }
            }
        }
        for (out_r, acc_r) in out.iter_mut().zip(&acc) {
            for (o, v) in out_r.iter_mut().zip(acc_r) {
                *o = vaddvq_s32(*v);
            }
        }
    }
    out
}
