//! Portable micro-kernels: `R x C` dot products, each with `2 * L` `i32`
//! lanes of exact `i16` products (`2 * L` bytes per step).

/// Rows of `a` per tile.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
pub const MR: usize = 2;
/// Columns of `c` per tile.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
pub const NR: usize = 2;
/// Columns per single-row tile.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
pub const NR1: usize = 4;
/// `i32` lanes per dot product.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
const L: usize = 1;

/// Rows of `a` per tile.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub const MR: usize = 4;
/// Columns of `c` per tile.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub const NR: usize = 2;
/// Columns per single-row tile.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub const NR1: usize = 8;
/// `i32` lanes per dot product.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
const L: usize = 4;

const STEP: usize = 2 * L;

/// Kernel name.
pub const NAME: &str = "portable";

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
    let a: [&[i8]; R] = core::array::from_fn(|r| a[r].get(..k).unwrap_or(&[]));
    let b: [&[i8]; C] = core::array::from_fn(|c| b[c].get(..k).unwrap_or(&[]));
    if a.iter().chain(b.iter()).any(|x| x.len() != k) {
        return out;
    }
    let mut acc = [[[0i32; STEP]; C]; R];
    let full = k / STEP * STEP;
    let mut p = 0;
    while p < full {
        let av: [[i16; STEP]; R] = core::array::from_fn(|r| widen(a[r], p));
        let bv: [[i16; STEP]; C] = core::array::from_fn(|c| widen(b[c], p));
        for (acc_r, ar) in acc.iter_mut().zip(&av) {
            for (acc_rc, bc) in acc_r.iter_mut().zip(&bv) {
                for ((s, x), w) in acc_rc.iter_mut().zip(ar).zip(bc) {
                    // |x * w| <= 2^14: the product is exact in i16.
                    *s = s.wrapping_add(i32::from(x.wrapping_mul(*w)));
                }
            }
        }
        p += STEP;
    }
    for ((out_r, acc_r), ar) in out.iter_mut().zip(&acc).zip(&a) {
        for ((o, acc_rc), bc) in out_r.iter_mut().zip(acc_r).zip(&b) {
            let mut s = acc_rc.iter().fold(0i32, |x, y| x.wrapping_add(*y));
            for (&x, &w) in ar.iter().zip(bc.iter()).skip(full) {
                s = s.wrapping_add(i32::from(x) * i32::from(w));
            }
            *o = s;
        }
    }
    out
}

/// `STEP` bytes of `x` from `p`, as `i16` (zeros if out of range).
#[inline(always)]
fn widen(x: &[i8], p: usize) -> [i16; STEP] {
    let mut v = [0i16; STEP];
    if let Some(src) = x.get(p..p + STEP) {
        for (d, s) in v.iter_mut().zip(src) {
            *d = i16::from(*s);
        }
    }
    v
}
