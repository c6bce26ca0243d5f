//! SSE2 micro-kernels (every x86-64): each dot product is a 4-lane `i32`
//! accumulator fed by `pmaddwd` (8 bytes of each row sign-extended to `i16`,
//! multiplied lane-wise and summed in adjacent pairs, exactly), reduced
//! horizontally at the end; the last `k % 8` bytes are a scalar loop.

use core::arch::x86_64::{
    __m128i, _mm_add_epi32, _mm_madd_epi16, _mm_setzero_si128, _mm_storeu_si128,
};

use crate::kernels::sse2::load8;

/// Rows of `a` per tile.
pub const MR: usize = RC.0;
/// Columns of `c` per tile.
pub const NR: usize = RC.1;
/// Columns per single-row tile.
pub const NR1: usize = 8;
const RC: (usize, usize) = (3, 4);

/// Kernel name.
pub const NAME: &str = "sse2";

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
    let full = k / 8 * 8;
    // SAFETY: every row holds at least `k` bytes (checked above) and the
    // loads read bytes `p .. p + 8` with `p + 8 <= full <= k`; the stores
    // write 4 `i32`s into a `[i32; 4]`. SSE2 is part of x86-64.
    unsafe {
        let mut acc = [[_mm_setzero_si128(); C]; R];
        let mut p = 0;
        while p < full {
            let av: [__m128i; R] = core::array::from_fn(|r| load8(a[r].as_ptr().add(p)));
            for (c, bc) in b.iter().enumerate() {
                let bv = load8(bc.as_ptr().add(p));
                for (acc_r, av) in acc.iter_mut().zip(&av) {
                    acc_r[c] = _mm_add_epi32(acc_r[c], _mm_madd_epi16(*av, bv));
                }
            }
            p += 8;
        }
        for ((out_r, acc_r), ar) in out.iter_mut().zip(&acc).zip(a) {
            for ((o, v), bc) in out_r.iter_mut().zip(acc_r).zip(b) {
                let mut lanes = [0i32; 4];
                _mm_storeu_si128(lanes.as_mut_ptr().cast(), *v);
                let mut s = lanes.iter().fold(0i32, |x, y| x.wrapping_add(*y));
                for (&x, &w) in ar.iter().zip(bc.iter()).take(k).skip(full) {
                    s = s.wrapping_add(i32::from(x) * i32::from(w));
                }
                *o = s;
            }
        }
    }
    out
}
