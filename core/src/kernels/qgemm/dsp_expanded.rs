//! The DSP driver with both operands expanded (ARMv7E-M): for GEMMs whose
//! column blocks, sign-extended into halfword pairs, fit a small buffer
//! (the stem's `k = 147` by 8 or 16 channels, the first 3x3 convs). The
//! weights of a block of column pairs are expanded once per call, as
//! [`super::dsp::drive_row_pairs`] expands a row pair, so the inner loop
//! is only loads and `SMLAD`: per 4 bytes and `2 x 2` outputs 4 `LDRD` and
//! 8 `SMLAD` with 2 of loop (14 instructions, 0.875 per MAC, against 19).
//! A partial last word is zero padded on both sides, so `k % 4` needs no
//! scalar tail. Same contract and results as `drive_row_pairs` (see
//! [`super::dsp`] for the arithmetic); host test builds run a Rust model of
//! the assembly loop.

// Host test builds compile the module only for its unit tests.
#![cfg_attr(not(panoloc_arm_dsp), allow(dead_code))]

use core::mem::MaybeUninit;

use super::dsp::expand_pair;
#[cfg(not(panoloc_arm_dsp))]
use super::dsp::smlad;

/// Expanded words of `b` per block: 16-byte slots, one per 4 bytes of `k`
/// and column pair (2.5 KB of stack).
const WQ_SLOTS: usize = 160;
/// Expanded words of a row pair: 16-byte slots, so `k <= 4 * XQ_SLOTS`
/// (1.25 KB of stack).
const XQ_SLOTS: usize = 80;
/// Columns per block at most (the accumulators, `2 * NBX` `i32`s).
const NBX: usize = 32;

/// The driver with both operands expanded, if it covers the GEMM and pays
/// for its weight expansion: then calls `emit(i, j0, acc)` as
/// [`super::dsp::drive_row_pairs`] does (`acc[jj]` = `bias[j0 + jj] +
/// sum_p a[i][p] * b[j0 + jj][p]`, wrapping, for every row `i` and column
/// block `j0`) and returns `true`; `false`, `emit` never called, otherwise.
/// Its own function (one copy for every output stage; its buffers only on
/// its frame).
#[inline(never)]
pub fn drive(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    emit: &mut dyn FnMut(usize, usize, &[i32]),
) -> bool {
    let steps = k.div_ceil(4);
    let (Some(a_len), Some(b_len)) = (m.checked_mul(k), n.checked_mul(k)) else {
        return false;
    };
    if m < 2 || steps == 0 || steps > XQ_SLOTS || a.len() < a_len || b.len() < b_len {
        return false;
    }
    if bias.len() < n {
        return false;
    }
    // Column pairs per block, and whether the saving (5 instructions per
    // step, row pair and column pair) clearly beats the cost (about 10 per
    // step to expand a column pair once, and a row pair once more per
    // extra block; at 2 rather than 3 times the cost, a 3x3 conv with 16
    // input and 32 output channels over 8 columns took 3 % longer).
    let fit = (WQ_SLOTS / steps).min(NBX / 2);
    let (pairs, row_pairs) = (n.div_ceil(2), m.div_ceil(2));
    if fit == 0 {
        return false;
    }
    let blocks = pairs.div_ceil(fit);
    if row_pairs * pairs <= 3 * ((blocks - 1) * row_pairs + pairs) {
        return false;
    }
    let mut wq_buf = [MaybeUninit::<[u32; 4]>::uninit(); WQ_SLOTS];
    let mut xq_buf = [MaybeUninit::<[u32; 4]>::uninit(); XQ_SLOTS];
    let mut acc_buf = [[[0i32; 2]; NBX / 2]; 2];
    let mut bias_buf = [[0i32; 2]; NBX / 2];
    let mut q0 = 0;
    while q0 < pairs {
        let q1 = pairs.min(q0 + fit);
        let (j0, j1) = (2 * q0, n.min(2 * q1));
        let Some(wq) = expand_columns(b, k, n, q0..q1, &mut wq_buf) else {
            return true;
        };
        let Some(col_bias) = bias.get(j0..j1) else {
            return true;
        };
        // The block's biases in pairs (an odd last column's partner 0).
        let pair_bias = bias_buf.get_mut(..q1 - q0).unwrap_or(&mut []);
        for (p, b) in pair_bias.iter_mut().zip(col_bias.chunks(2)) {
            *p = [
                b.first().copied().unwrap_or(0),
                b.get(1).copied().unwrap_or(0),
            ];
        }
        let mut i0 = 0;
        while i0 < m {
            let i1 = if i0 + 1 < m { i0 + 1 } else { i0 };
            let (a0, a1) = (row(a, i0, k), row(a, i1, k));
            let xq = expand_pair(a0, a1, &mut xq_buf);
            let [acc0, acc1] = &mut acc_buf;
            block_dots(xq, wq, steps, pair_bias, acc0, acc1);
            let (Some(acc0), Some(acc1)) = (
                acc0.as_flattened().get(..j1 - j0),
                acc1.as_flattened().get(..j1 - j0),
            ) else {
                return true;
            };
            emit(i0, j0, acc0);
            if i1 != i0 {
                emit(i1, j0, acc1);
            }
            i0 += 2;
        }
        q0 = q1;
    }
    true
}

/// Expands the column pairs `pairs` of `b` (`n` rows of `k` bytes; an odd
/// last column paired with itself) into `buf`, `k.div_ceil(4)` slots per
/// pair, and returns the slots written, or `None` if `buf` is too short.
#[inline(always)]
fn expand_columns<'w>(
    b: &[i8],
    k: usize,
    n: usize,
    pairs: core::ops::Range<usize>,
    buf: &'w mut [MaybeUninit<[u32; 4]>],
) -> Option<&'w [u32]> {
    let steps = k.div_ceil(4);
    let total = pairs.len().checked_mul(steps)?;
    if total > buf.len() {
        return None;
    }
    for (s, q) in pairs.enumerate() {
        let c1 = (2 * q + 1).min(n - 1);
        let slots = buf.get_mut(s * steps..(s + 1) * steps)?;
        if expand_pair(row(b, 2 * q, k), row(b, c1, k), slots).len() != 4 * steps {
            return None;
        }
    }
    let done = buf.get(..total)?;
    // SAFETY: each of the `total / steps` pairs wrote its `steps` slots
    // (checked above), which are the first `total`, and `MaybeUninit<T>`
    // has the layout of `T`.
    let done: &[[u32; 4]] =
        unsafe { core::slice::from_raw_parts(done.as_ptr().cast(), done.len()) };
    Some(done.as_flattened())
}

/// The sums of the expanded row pair `xq` (`steps` slots) against every
/// column pair of the expanded block `wq`, the bias added: `acc0[q]` for
/// row 0 and `acc1[q]` for row 1, pair `q` of the block (`bias` holds the
/// block's biases in pairs, an odd last column's partner any value).
#[inline(always)]
fn block_dots(
    xq: &[u32],
    wq: &[u32],
    steps: usize,
    bias: &[[i32; 2]],
    acc0: &mut [[i32; 2]],
    acc1: &mut [[i32; 2]],
) {
    let width = 4 * steps;
    let Some(xq) = xq.get(..width) else {
        return;
    };
    if steps == 0 {
        return;
    }
    let sums = acc0.iter_mut().zip(acc1.iter_mut());
    for (w, (&[b0, b1], (s0, s1))) in wq.chunks_exact(width).zip(bias.iter().zip(sums)) {
        let mut c = [b0, b1, b0, b1];
        dots(xq, w, steps, &mut c);
        *s0 = [c[0], c[1]];
        *s1 = [c[2], c[3]];
    }
}

/// Adds the `2 x 2` sums `[a0.w0, a0.w1, a1.w0, a1.w1]` of the expanded
/// row pair `xq` and column pair `wq` (`steps >= 1` slots each, `xq.len()
/// == wq.len() == 4 * steps`, which the caller ensures) to `c`: one loop
/// of inline assembly over pairs of steps, 13 instructions per 4 bytes
/// (an odd step first, then 26 per pair of steps).
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
fn dots(xq: &[u32], wq: &[u32], steps: usize, c: &mut [i32; 4]) {
    debug_assert!(steps >= 1 && xq.len() == 4 * steps && wq.len() == 4 * steps);
    let [mut c00, mut c01, mut c10, mut c11] = *c;
    // SAFETY: per step the loop reads 16 bytes of `xq` and of `wq` (two
    // `LDRD` each, word aligned as both are `[u32]`), `steps` steps in
    // all (`steps % 2`, then `steps / 2` times two): `4 * steps` words of
    // each, their lengths. `LSRS` sets C to the odd step and Z for no
    // pair of steps; `LDRD` and `SMLAD` leave both flags alone (`SMLAD`
    // sets only Q), so the `BEQ` tests the `LSRS`. Only registers and the
    // flags are written.
    unsafe {
        core::arch::asm!(
            "lsrs {n}, {n}, #1",
            "bcc 3f",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldrd {ya}, {yb}, [{pb}], #8",
            "smlad {c00}, {xa}, {ya}, {c00}",
            "smlad {c01}, {xa}, {yb}, {c01}",
            "smlad {c10}, {xb}, {ya}, {c10}",
            "smlad {c11}, {xb}, {yb}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldrd {ya}, {yb}, [{pb}], #8",
            "smlad {c00}, {xa}, {ya}, {c00}",
            "smlad {c01}, {xa}, {yb}, {c01}",
            "smlad {c10}, {xb}, {ya}, {c10}",
            "smlad {c11}, {xb}, {yb}, {c11}",
            "3:",
            "beq 4f",
            "2:",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldrd {ya}, {yb}, [{pb}], #8",
            "smlad {c00}, {xa}, {ya}, {c00}",
            "smlad {c01}, {xa}, {yb}, {c01}",
            "smlad {c10}, {xb}, {ya}, {c10}",
            "smlad {c11}, {xb}, {yb}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldrd {ya}, {yb}, [{pb}], #8",
            "smlad {c00}, {xa}, {ya}, {c00}",
            "smlad {c01}, {xa}, {yb}, {c01}",
            "smlad {c10}, {xb}, {ya}, {c10}",
            "smlad {c11}, {xb}, {yb}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldrd {ya}, {yb}, [{pb}], #8",
            "smlad {c00}, {xa}, {ya}, {c00}",
            "smlad {c01}, {xa}, {yb}, {c01}",
            "smlad {c10}, {xb}, {ya}, {c10}",
            "smlad {c11}, {xb}, {yb}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldrd {ya}, {yb}, [{pb}], #8",
            "smlad {c00}, {xa}, {ya}, {c00}",
            "smlad {c01}, {xa}, {yb}, {c01}",
            "smlad {c10}, {xb}, {ya}, {c10}",
            "smlad {c11}, {xb}, {yb}, {c11}",
            "subs {n}, {n}, #1",
            "bne 2b",
            "4:",
            pa = inout(reg) xq.as_ptr() => _,
            pb = inout(reg) wq.as_ptr() => _,
            n = inout(reg) steps => _,
            c00 = inout(reg) c00,
            c01 = inout(reg) c01,
            c10 = inout(reg) c10,
            c11 = inout(reg) c11,
            xa = out(reg) _,
            xb = out(reg) _,
            ya = out(reg) _,
            yb = out(reg) _,
            options(nostack, readonly),
        );
    }
    *c = [c00, c01, c10, c11];
}

/// Host model of the assembly loop of [`dots`] (same reads, same
/// instruction semantics).
#[cfg(not(panoloc_arm_dsp))]
fn dots(xq: &[u32], wq: &[u32], steps: usize, c: &mut [i32; 4]) {
    for (x, w) in xq.chunks_exact(2).zip(wq.chunks_exact(2)).take(2 * steps) {
        c[0] = smlad(x[0], w[0], c[0]);
        c[1] = smlad(x[0], w[1], c[1]);
        c[2] = smlad(x[1], w[0], c[2]);
        c[3] = smlad(x[1], w[1], c[3]);
    }
}

/// Row `i` (`len` long) of a row-major matrix, or empty if out of range.
#[inline(always)]
fn row(x: &[i8], i: usize, len: usize) -> &[i8] {
    x.get(i * len..i * len + len).unwrap_or(&[])
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    /// The driver (both expansions, blocks of column pairs, odd `m` and
    /// `n`, `k % 4` of 0 to 3) against the scalar reference, and the shapes
    /// it declines.
    #[test]
    fn dsp_expanded_driver_matches_reference() {
        let mut rng = Rng(0x0e8a_d5b1);
        let mut covered = 0;
        for (m, k, n) in [
            (64, 147, 8),
            (64, 147, 16),
            (32, 72, 8),
            (16, 72, 16),
            (16, 144, 16),
            (9, 13, 5),
            (7, 2, 3),
            (33, 1, 1),
            (8, 320, 4),
            (40, 41, 130),
            (2, 147, 8),
            (8, 321, 8),
            (1, 8, 8),
        ] {
            let a = rng.i8s(m * k);
            let mut b = rng.i8s(n * k);
            b[0] = i8::MIN;
            let bias: Vec<i32> = (0..n).map(|_| rng.next() as i32).collect();
            let mut got = std::vec![0i32; m * n];
            let mut seen = std::vec![0u32; m * n];
            let done = drive(m, k, n, &a, &b, &bias, &mut |i, j0, acc| {
                for (jj, &v) in acc.iter().enumerate() {
                    got[i * n + j0 + jj] = v;
                    seen[i * n + j0 + jj] += 1;
                }
            });
            if !done {
                assert!(seen.iter().all(|&s| s == 0), "{m} {k} {n}");
                continue;
            }
            covered += 1;
            assert!(seen.iter().all(|&s| s == 1), "{m} {k} {n}");
            for i in 0..m {
                for j in 0..n {
                    let want = a[i * k..][..k]
                        .iter()
                        .zip(&b[j * k..][..k])
                        .fold(bias[j], |s, (&x, &w)| {
                            s.wrapping_add(i32::from(x) * i32::from(w))
                        });
                    assert_eq!(got[i * n + j], want, "{m} {k} {n}: ({i}, {j})");
                }
            }
        }
        assert!(covered >= 8, "{covered}");
        // Declined: too few rows, `k` past the row buffer, short operands.
        let (a, b, bias) = (rng.i8s(64 * 400), rng.i8s(16 * 400), [0i32; 16]);
        let mut none = |_: usize, _: usize, _: &[i32]| panic!("emitted");
        assert!(!drive(1, 147, 8, &a, &b, &bias, &mut none));
        assert!(!drive(64, 321, 8, &a, &b, &bias, &mut none));
        assert!(!drive(64, 147, 8, &a[..100], &b, &bias, &mut none));
        assert!(!drive(64, 147, 8, &a, &b, &bias[..7], &mut none));
    }
}
