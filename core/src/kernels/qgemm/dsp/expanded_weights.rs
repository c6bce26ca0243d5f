//! The DSP driver with both operands expanded (ARMv7E-M): for GEMMs whose
//! column blocks, sign-extended into halfword pairs, fit a small buffer
//! (the stem's `k = 147` by 8 or 16 channels, the first 3x3 convs). The
//! weights of a block of column pairs are expanded once per call, as
//! [`super::drive_row_pairs`] expands a row pair, so the inner loop
//! is only loads and `SMLAD`: per 4 bytes and `2 x 2` outputs 4 `LDRD` and
//! 8 `SMLAD` with 2 of loop (14 instructions, 0.875 per MAC, against 19).
//! A partial last word is zero padded on both sides, so `k % 4` needs no
//! scalar tail. The plain and residual output stages requantize each
//! column pair's four outputs from its sums ([`drive_plain`],
//! [`drive_residual`]). Same contract and results as `drive_row_pairs` (see
//! [`super::super::dsp`] for the arithmetic); host test builds run a Rust model of
//! the assembly loop.

// Host test builds compile the module only for its unit tests.
#![cfg_attr(not(panoloc_arm_dsp), allow(dead_code))]

use core::mem::MaybeUninit;

use super::expand_pair;
use super::fixed_k::{prepare_pairs, ChannelPair};
use super::output_stage::{ResidualChannel, ResidualTable};
#[cfg(not(panoloc_arm_dsp))]
use super::smlad;
use crate::kernels::requant::{OutputStage, Residual};

/// Expanded words of `b` per block: 16-byte slots, one per 4 bytes of `k`
/// and column pair (2.5 KB of stack).
const WQ_SLOTS: usize = 160;
/// Expanded words of a row pair: 16-byte slots, so `k <= 4 * XQ_SLOTS`
/// (640 B of stack; a deeper `k` leaves at most 3 column pairs per block,
/// which the expansion does not pay for anyway).
const XQ_SLOTS: usize = 40;
/// Columns per block at most (the accumulators, `2 * NBX` `i32`s).
const NBX: usize = 32;

/// The driver with both operands expanded, if it covers the GEMM and pays
/// for its weight expansion: then calls `emit(i, j0, acc)` as
/// [`super::drive_row_pairs`] does (`acc[jj]` = `bias[j0 + jj] +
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
    if bias.len() < n {
        return false;
    }
    let mut sink = Emit {
        bias,
        emit,
        acc: [[[0i32; 2]; NBX / 2]; 2],
    };
    let Some(fit) = plan(m, k, n, a, b) else {
        return false;
    };
    run(fit, m, k, n, a, b, &mut sink)
}

/// `c = stage(bias + a b^T)` (`[m][k]` `a`, `[n][k]` `b`, `[m][n]` `c`,
/// no residual) through the expanded driver with the fused output stage
/// of `super::fixed_k` (its constants per column pair, each pair's
/// four outputs requantized from its sums, no call per row), if both
/// cover the GEMM (`n` even, at most `NBX` columns: the constants' buffer
/// on the stack); `false`, `c` untouched, otherwise.
#[inline(never)]
pub fn drive_plain(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    stage: &OutputStage<'_>,
    c: &mut [i8],
) -> bool {
    let mut buf = [MaybeUninit::<ChannelPair>::uninit(); NBX / 2];
    let fit = match plan(m, k, n, a, b) {
        Some(fit) if m.checked_mul(n) == Some(c.len()) => fit,
        _ => return false,
    };
    let Some((pairs, clamp)) = prepare_pairs(n, stage, &mut buf) else {
        return false;
    };
    run(fit, m, k, n, a, b, &mut Plain { pairs, clamp, c, n })
}

/// `c = residual_stage(bias + a b^T)` (as [`drive_plain`], with the
/// residual `res`, `[m][n]`) through the expanded driver, each column
/// pair's four outputs requantized from its sums by
/// [`ResidualTable::quad`] (no call per row), if both cover the GEMM (`n`
/// even, at most `NBX` columns, upper clamp 127, no accumulator that may
/// overflow the table's shift); `false`, `c` untouched, otherwise.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
pub fn drive_residual(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    stage: &OutputStage<'_>,
    res: &Residual<'_>,
    c: &mut [i8],
) -> bool {
    let mut buf = [MaybeUninit::<ResidualChannel>::uninit(); NBX];
    let fit = match plan(m, k, n, a, b) {
        Some(fit) if n.is_multiple_of(2) && n <= NBX && stage.max == i8::MAX => fit,
        _ => return false,
    };
    if stage.bias.len() != n {
        return false;
    }
    let Some(table) = ResidualTable::new(
        stage.requant,
        stage.bias,
        k,
        res,
        stage.zero_point,
        &mut buf,
    ) else {
        return false;
    };
    let len = m.checked_mul(n);
    if table.checks() || len != Some(c.len()) || len != Some(res.values.len()) {
        return false;
    }
    let sink = &mut WithResidual {
        table,
        bias: stage.bias,
        min: stage.min,
        res: res.values,
        c,
        n,
    };
    run(fit, m, k, n, a, b, sink)
}

/// A quick test of the shapes [`drive_plain`] and [`drive_residual`] may
/// take (`k` within the row buffer, at most `NBX` columns), for their
/// callers to skip the call otherwise.
#[inline(always)]
pub fn may_take(k: usize, n: usize) -> bool {
    k <= 4 * XQ_SLOTS && n <= NBX
}

/// Where [`run`] puts the sums of each row pair and column pair of a block.
trait Sink {
    /// The biases of columns `j` and `j + 1` (`j` even; the second any
    /// value past `n`), which the sums start from.
    fn bias(&self, j: usize) -> [i32; 2];
    /// Column pair `q` of the block at column `j0` of rows `i0` and `i1`
    /// (the same row for an odd last row): sums `[i0 j, i0 j+1, i1 j, i1
    /// j+1]` for `j = j0 + 2 q`, the bias included.
    fn pair(&mut self, i0: usize, i1: usize, j0: usize, q: usize, c: [i32; 4]);
    /// The row pair `i0`, `i1` is done for the block of columns `j0 .. j1`.
    fn rows_done(&mut self, i0: usize, i1: usize, j0: usize, j1: usize);
}

/// `[bias[j], bias[j + 1]]`, 0 for a column past `bias`.
#[inline(always)]
fn bias_pair(bias: &[i32], j: usize) -> [i32; 2] {
    [
        bias.get(j).copied().unwrap_or(0),
        bias.get(j + 1).copied().unwrap_or(0),
    ]
}

/// [`drive`]'s sink: the sums of a row pair's block, emitted per row.
struct Emit<'e> {
    /// The GEMM biases.
    bias: &'e [i32],
    /// The caller's output stage.
    emit: &'e mut dyn FnMut(usize, usize, &[i32]),
    /// The block's sums of both rows, in column pairs.
    acc: [[[i32; 2]; NBX / 2]; 2],
}

impl Sink for Emit<'_> {
    #[inline(always)]
    fn bias(&self, j: usize) -> [i32; 2] {
        bias_pair(self.bias, j)
    }

    #[inline(always)]
    fn pair(&mut self, _: usize, _: usize, _: usize, q: usize, c: [i32; 4]) {
        let [acc0, acc1] = &mut self.acc;
        if let (Some(s0), Some(s1)) = (acc0.get_mut(q), acc1.get_mut(q)) {
            *s0 = [c[0], c[1]];
            *s1 = [c[2], c[3]];
        }
    }

    #[inline(always)]
    fn rows_done(&mut self, i0: usize, i1: usize, j0: usize, j1: usize) {
        let [acc0, acc1] = &self.acc;
        let (Some(acc0), Some(acc1)) = (
            acc0.as_flattened().get(..j1 - j0),
            acc1.as_flattened().get(..j1 - j0),
        ) else {
            return;
        };
        (self.emit)(i0, j0, acc0);
        if i1 != i0 {
            (self.emit)(i1, j0, acc1);
        }
    }
}

/// [`drive_plain`]'s sink: each column pair requantized into `c`.
struct Plain<'p, 'c> {
    /// The column pairs' constants.
    pairs: &'p [ChannelPair],
    /// Whether the lower clamp is above -128.
    clamp: bool,
    /// `[m][n]` outputs.
    c: &'c mut [i8],
    /// Columns.
    n: usize,
}

impl Sink for Plain<'_, '_> {
    #[inline(always)]
    fn bias(&self, j: usize) -> [i32; 2] {
        self.pairs.get(j / 2).map_or([0; 2], ChannelPair::bias)
    }

    #[inline(always)]
    fn pair(&mut self, i0: usize, i1: usize, j0: usize, q: usize, c: [i32; 4]) {
        let j = j0 + 2 * q;
        let Some(ch) = self.pairs.get(j / 2) else {
            return;
        };
        let [v00, v01, v10, v11] = ch.requant(c, self.clamp);
        // `c` in pairs of columns (`n` even): one bounds test per store.
        let (c, _) = self.c.as_chunks_mut::<2>();
        let half = self.n / 2;
        // Row 1 first: an odd last row (`i1 == i0`) keeps row 0's values,
        // which are the same.
        for (i, v) in [(i1, [v10, v11]), (i0, [v00, v01])] {
            if let Some(o) = c.get_mut(i * half + j / 2) {
                *o = v;
            }
        }
    }

    #[inline(always)]
    fn rows_done(&mut self, _: usize, _: usize, _: usize, _: usize) {}
}

/// [`drive_residual`]'s sink: each column pair requantized into `c` with
/// its residual values.
struct WithResidual<'t, 'c> {
    /// The requantizations' constants.
    table: ResidualTable<'t>,
    /// The GEMM biases.
    bias: &'t [i32],
    /// The lower clamp.
    min: i8,
    /// `[m][n]` residual values.
    res: &'t [i8],
    /// `[m][n]` outputs.
    c: &'c mut [i8],
    /// Columns.
    n: usize,
}

impl Sink for WithResidual<'_, '_> {
    #[inline(always)]
    fn bias(&self, j: usize) -> [i32; 2] {
        bias_pair(self.bias, j)
    }

    #[inline(always)]
    fn pair(&mut self, i0: usize, i1: usize, j0: usize, q: usize, c: [i32; 4]) {
        let j = j0 + 2 * q;
        let (at0, at1) = (i0 * self.n + j, i1 * self.n + j);
        let (Some(&r0), Some(&r1)) = (
            self.res
                .get(at0..at0 + 2)
                .and_then(|r| r.first_chunk::<2>()),
            self.res
                .get(at1..at1 + 2)
                .and_then(|r| r.first_chunk::<2>()),
        ) else {
            return;
        };
        let Some([v00, v01, v10, v11]) = self.table.quad(j, c, [r0, r1], self.min) else {
            return;
        };
        // Row 1 first: an odd last row (`i1 == i0`) keeps row 0's values,
        // which are the same.
        for (at, v) in [(at1, [v10, v11]), (at0, [v00, v01])] {
            if let Some(o) = self.c.get_mut(at..at + 2) {
                o.copy_from_slice(&v);
            }
        }
    }

    #[inline(always)]
    fn rows_done(&mut self, _: usize, _: usize, _: usize, _: usize) {}
}

/// Whether [`run`] can take the shapes: `m >= 2`, `k` within the row
/// buffer, the operands long enough.
#[inline(always)]
fn covers(m: usize, k: usize, n: usize, a: &[i8], b: &[i8]) -> bool {
    let steps = k.div_ceil(4);
    let (Some(a_len), Some(b_len)) = (m.checked_mul(k), n.checked_mul(k)) else {
        return false;
    };
    m >= 2 && steps != 0 && steps <= XQ_SLOTS && a.len() >= a_len && b.len() >= b_len
}

/// The column pairs per block if [`run`] takes the shapes: [`covers`]
/// them, and the saving of the expansion (5 instructions per step, row
/// pair and column pair) clearly beats its cost (about 10 per step to
/// expand a column pair once, and a row pair once more per extra block;
/// at 2 rather than 3 times the cost, a 3x3 conv with 16 input and 32
/// output channels over 8 columns took 3 % longer); `None` otherwise.
#[inline(always)]
fn plan(m: usize, k: usize, n: usize, a: &[i8], b: &[i8]) -> Option<usize> {
    let fit = fit(k);
    if !covers(m, k, n, a, b) || fit == 0 {
        return None;
    }
    let (pairs, row_pairs) = (n.div_ceil(2), m.div_ceil(2));
    let blocks = pairs.div_ceil(fit);
    (row_pairs * pairs > 3 * ((blocks - 1) * row_pairs + pairs)).then_some(fit)
}

/// Column pairs per block for depth `k`.
#[inline(always)]
fn fit(k: usize) -> usize {
    (WQ_SLOTS / k.div_ceil(4).max(1)).min(NBX / 2)
}

/// The shared loop of [`drive`], [`drive_plain`] and [`drive_residual`]:
/// blocks of `fit` column pairs (from [`plan`], which took the shapes;
/// their weights expanded once), row pairs (expanded once per block),
/// the sums of each column pair handed to `sink`. Returns `true`.
#[inline(always)]
fn run<S: Sink>(
    fit: usize,
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    sink: &mut S,
) -> bool {
    let steps = k.div_ceil(4);
    let pairs = n.div_ceil(2);
    let mut wq_buf = [MaybeUninit::<[u32; 4]>::uninit(); WQ_SLOTS];
    let mut xq_buf = [MaybeUninit::<[u32; 4]>::uninit(); XQ_SLOTS];
    let mut bias_buf = [[0i32; 2]; NBX / 2];
    let mut q0 = 0;
    while q0 < pairs {
        let q1 = pairs.min(q0 + fit);
        let (j0, j1) = (2 * q0, n.min(2 * q1));
        let Some(wq) = expand_columns(b, k, n, q0..q1, &mut wq_buf) else {
            return true;
        };
        // The block's biases in pairs.
        let pair_bias = bias_buf.get_mut(..q1 - q0).unwrap_or(&mut []);
        for (q, p) in pair_bias.iter_mut().enumerate() {
            *p = sink.bias(j0 + 2 * q);
        }
        let mut i0 = 0;
        while i0 < m {
            let i1 = if i0 + 1 < m { i0 + 1 } else { i0 };
            let (a0, a1) = (row(a, i0, k), row(a, i1, k));
            let xq = expand_pair(a0, a1, &mut xq_buf);
            block_dots(xq, wq, steps, pair_bias, |q, c| sink.pair(i0, i1, j0, q, c));
            sink.rows_done(i0, i1, j0, j1);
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
/// column pair `q` of the expanded block `wq`, the bias `bias[q]` added,
/// handed to `sums(q, [row 0 col 0, row 0 col 1, row 1 col 0, row 1 col
/// 1])`.
#[inline(always)]
fn block_dots(
    xq: &[u32],
    wq: &[u32],
    steps: usize,
    bias: &[[i32; 2]],
    mut sums: impl FnMut(usize, [i32; 4]),
) {
    let width = 4 * steps;
    let Some(xq) = xq.get(..width) else {
        return;
    };
    if steps == 0 {
        return;
    }
    // (`max`: a chunk size the compiler sees is not 0, as `4 * steps` may
    // wrap as far as it knows.)
    for (q, (w, &[b0, b1])) in wq.chunks_exact(width.max(1)).zip(bias).enumerate() {
        let mut c = [b0, b1, b0, b1];
        dots(xq, w, steps, &mut c);
        sums(q, c);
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
    use super::super::fixed_k::tests::{biases, requants};
    use super::*;
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    /// The fused output stage against the scalar reference GEMM: the
    /// stem's and the 3x3 convs' shapes (one and two blocks), odd `m`, every covered shift,
    /// extreme multipliers, biases and zero points, with and without a
    /// lower clamp; and the shapes it declines (odd `n`, too many columns,
    /// a shift it does not cover).
    #[test]
    fn dsp_expanded_plain_matches_reference() {
        use crate::kernels::qgemm::gemm_i8_reference;
        use crate::kernels::requant::Requant;
        let mut rng = Rng(0x0e8a_d5b2);
        for i in 0..120usize {
            let (m, k, n) = [
                (64, 147, 8),
                (32, 72, 8),
                (16, 72, 16),
                (9, 13, 4),
                (7, 40, 2),
                (32, 147, 16),
            ][i % 6];
            let a = match i % 11 {
                0 => std::vec![i8::MIN; m * k],
                _ => rng.i8s(m * k),
            };
            let b = match i % 13 {
                0 => std::vec![i8::MIN; n * k],
                _ => rng.i8s(n * k),
            };
            let bias = biases(&mut rng, n, i);
            let rq = requants(&mut rng, n, i);
            let zero_point = match i % 5 {
                0 => -128,
                1 => 127,
                _ => rng.range(-128, 127),
            };
            let min = match i % 4 {
                0 => zero_point as i8,
                1 => -100,
                _ => i8::MIN,
            };
            let stage = OutputStage {
                bias: &bias,
                requant: &rq,
                zero_point,
                min,
                max: i8::MAX,
            };
            let mut want = std::vec![0i8; m * n];
            gemm_i8_reference(m, k, n, &a, &b, &stage, None, &mut want).unwrap();
            let mut got = std::vec![0i8; m * n];
            assert!(
                drive_plain(m, k, n, &a, &b, &stage, &mut got),
                "{m} {k} {n}"
            );
            assert_eq!(got, want, "{m} {k} {n} {i}");
        }
        // Declined, `c` untouched.
        let (a, b) = (rng.i8s(64 * 147), rng.i8s(80 * 147));
        let bias = [0i32; 80];
        let rq = [Requant {
            multiplier: 1 << 30,
            shift: -5,
        }; 80];
        let stage = |n: usize, shift: i32| OutputStage {
            bias: &bias[..n],
            requant: if shift == -5 { &rq[..n] } else { &[] },
            zero_point: 0,
            min: i8::MIN,
            max: i8::MAX,
        };
        let mut c = std::vec![7i8; 64 * 80];
        assert!(!drive_plain(
            64,
            147,
            7,
            &a,
            &b,
            &stage(7, -5),
            &mut c[..64 * 7]
        ));
        assert!(!drive_plain(64, 147, 80, &a, &b, &stage(80, -5), &mut c));
        assert!(!drive_plain(
            64,
            147,
            8,
            &a,
            &b,
            &stage(8, 0),
            &mut c[..64 * 8]
        ));
        assert!(c.iter().all(|&v| v == 7));
    }

    /// The residual output stage against the scalar reference GEMM: the
    /// first 3x3 convs' shapes, odd `m`, residual shifts and zero points
    /// at their ends, with and without a lower clamp; and the shapes it
    /// declines (odd `n`, an accumulator that may overflow the shift).
    #[test]
    fn dsp_expanded_residual_matches_reference() {
        use crate::kernels::qgemm::gemm_i8_reference;
        use crate::kernels::requant::Requant;
        let mut rng = Rng(0x0e8a_d5b3);
        let mut covered = 0;
        for i in 0..120usize {
            let (m, k, n) = [(32, 72, 8), (16, 144, 16), (9, 13, 4), (7, 40, 2)][i % 4];
            let a = match i % 11 {
                0 => std::vec![i8::MIN; m * k],
                _ => rng.i8s(m * k),
            };
            let b = rng.i8s(n * k);
            let bias: Vec<i32> = (0..n).map(|_| rng.range(-(1 << 16), 1 << 16)).collect();
            let rq: Vec<Requant> = (0..n)
                .map(|j| Requant {
                    multiplier: match (i + j) % 4 {
                        0 => 0,
                        1 => i32::MAX,
                        _ => rng.range(1 << 30, i32::MAX),
                    },
                    shift: rng.range(-17, -6),
                })
                .collect();
            let res = Residual {
                values: &rng.i8s(m * n),
                zero_point: [-128, 127, 3][i % 3],
                requant: Requant {
                    multiplier: rng.range(1 << 30, i32::MAX),
                    shift: [-17, 3, -1][i % 3],
                },
            };
            let zero_point = rng.range(-128, 127);
            let min = if i % 2 == 0 {
                zero_point as i8
            } else {
                i8::MIN
            };
            let stage = OutputStage {
                bias: &bias,
                requant: &rq,
                zero_point,
                min,
                max: i8::MAX,
            };
            let mut want = std::vec![0i8; m * n];
            let r = || Residual { ..res };
            gemm_i8_reference(m, k, n, &a, &b, &stage, Some(r()), &mut want).unwrap();
            let mut got = std::vec![7i8; m * n];
            if drive_residual(m, k, n, &a, &b, &stage, &res, &mut got) {
                covered += 1;
                assert_eq!(got, want, "{m} {k} {n} {i}");
            } else {
                assert!(got.iter().all(|&v| v == 7), "{m} {k} {n} {i}");
            }
        }
        assert!(covered >= 60, "{covered}");
        // Declined: odd `n`; a bias that may overflow the shift.
        let (a, b) = (rng.i8s(32 * 72), rng.i8s(8 * 72));
        let values = rng.i8s(32 * 8);
        let res = Residual {
            values: &values,
            zero_point: 0,
            requant: Requant {
                multiplier: 1 << 30,
                shift: -1,
            },
        };
        let rq = [Requant {
            multiplier: 1 << 30,
            shift: -5,
        }; 8];
        let (bias, big) = ([0i32; 8], [0, 0, 0, i32::MAX, 0, 0, 0, 0]);
        let mut stage = OutputStage {
            bias: &bias[..7],
            requant: &rq[..7],
            zero_point: 0,
            min: i8::MIN,
            max: i8::MAX,
        };
        let mut c = std::vec![7i8; 32 * 8];
        let res7 = Residual {
            values: &values[..32 * 7],
            ..res
        };
        assert!(!drive_residual(
            32,
            72,
            7,
            &a,
            &b,
            &stage,
            &res7,
            &mut c[..32 * 7]
        ));
        stage.bias = &big;
        stage.requant = &rq;
        assert!(!drive_residual(32, 72, 8, &a, &b, &stage, &res, &mut c));
        assert!(c.iter().all(|&v| v == 7));
    }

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
            (8, 160, 4),
            (40, 41, 130),
            (2, 147, 8),
            (8, 161, 8),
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
        assert!(!drive(64, 161, 8, &a, &b, &bias, &mut none));
        assert!(!drive(64, 147, 8, &a[..100], &b, &bias, &mut none));
        assert!(!drive(64, 147, 8, &a, &b, &bias[..7], &mut none));
    }
}
