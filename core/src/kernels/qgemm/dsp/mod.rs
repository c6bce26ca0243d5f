//! Int8 GEMM micro-kernels for Cortex-M cores with the DSP extension
//! (ARMv7E-M: Cortex-M4, M7), the base kernel of [`super`]'s blocked
//! driver on those targets. Same interface as its portable kernel
//! (`MR`, `NR`, `NR1`, `NAME`, `column_offset`, `tile`).
//!
//! # Arithmetic
//!
//! A step takes 4 bytes (one word) of each row. `SXTB16` sign-extends bytes
//! 0 and 2 of a word into its two halfwords and `SXTB16 .., ROR #8` bytes 1
//! and 3; `SMLAD` adds both halfword products of two such words to an
//! accumulator. Applying the same split to a row of `a` and a row of `b`,
//!
//! ```text
//! acc += a0*b0 + a2*b2   (SMLAD of the two SXTB16)
//! acc += a1*b1 + a3*b3   (SMLAD of the two SXTB16 ROR #8)
//! ```
//!
//! Every product is exact (`|a * b| <= 2^14`) and `SMLAD`'s sum is taken
//! modulo 2^32 (it only sets the sticky Q flag on overflow), so the result is
//! the wrapping dot product, bit-identical to the scalar reference whatever
//! the order. The last `k % 4` bytes are a scalar loop.
//!
//! The `2 x 2` tile keeps 4 accumulators, 4 row pointers and 6 halfword-pair
//! temporaries in registers: per 4 bytes, 4 loads, 8 `SXTB16` and 8 `SMLAD`
//! for 16 MACs. The instructions are one-line `asm!` wrappers
//! (`core::arch::arm`'s DSP intrinsics are unstable); the loops are Rust, so
//! LLVM allocates the registers.
//!
//! # Selection
//!
//! `target_feature = "dsp"` is unstable on ARM, so stable Rust never sets
//! that cfg; `core/build.rs` sets `panoloc_arm_dsp` for the ARMv7E-M
//! targets (`thumbv7em-*`), which always have the extension. Host test
//! builds compile this module with a Rust model of the three instructions
//! (bit for bit as the Architecture Reference Manual defines them), so the
//! loops are unit-tested against the scalar reference on the host too; the
//! firmware test (`host-tests/tests/firmware.rs`) runs the real instructions
//! under QEMU, bit-exact against the host.

// Host test builds compile the module only for its unit tests.
#![cfg_attr(not(panoloc_arm_dsp), allow(dead_code))]

pub(super) mod expanded_weights;
pub(super) mod fixed_k;
pub(super) mod output_stage;

use core::mem::MaybeUninit;

use crate::kernels::requant::Requant;

/// Rows of `a` per tile.
pub const MR: usize = 2;
/// Columns of `c` per tile.
pub const NR: usize = 2;
/// Columns per single-row tile.
pub const NR1: usize = 4;

/// Kernel name.
pub const NAME: &str = "arm-dsp";

/// The kernel needs no offset correction.
#[inline(always)]
pub fn column_offset(_b_row: &[i8]) -> i32 {
    0
}

/// The output stage without residual over a row, `out[j] =
/// clamp(zero_point + MultiplyByQuantizedMultiplier(acc[j], rq[j]), min,
/// max)`, bit-identical to [`crate::kernels::requant`]'s (TFLite's) for valid
/// requantizations (`multiplier >= 0`, `shift` in `-31 ..= 30`, as the GEMMs
/// check) in 32-bit arithmetic: `SaturatingRoundingDoublingHighMul` is one
/// `SMULL` with a constant 64-bit shift (it cannot saturate for
/// `multiplier >= 0`, and `|result| < 2^31`), `RoundingDivideByPOT` is
/// gemmlowp's mask-and-threshold form, the zero point a saturating add
/// (`QADD`). No 64-bit variable shifts, which cost a dozen instructions
/// each on Cortex-M.
pub fn requant_row(out: &mut [i8], acc: &[i32], rq: &[Requant], zero_point: i32, min: i8, max: i8) {
    for ((o, &x), &r) in out.iter_mut().zip(acc).zip(rq) {
        *o = requant32(x, r, zero_point, min, max);
    }
}

/// One output of [`requant_row`].
#[inline(always)]
fn requant32(acc: i32, r: Requant, zero_point: i32, min: i8, max: i8) -> i8 {
    let left = r.shift.max(0) as u32 & 31;
    let right = (-r.shift).max(0) as u32 & 31;
    let y = acc.wrapping_shl(left);
    let h = ((i64::from(y) * i64::from(r.multiplier) + (1 << 30)) >> 31) as i32;
    let mask = (1u32 << right).wrapping_sub(1) as i32;
    let threshold = (mask >> 1) + i32::from(h < 0);
    let v = (h >> right) + i32::from(h & mask > threshold);
    let v = v.saturating_add(zero_point);
    v.max(i32::from(min)).min(i32::from(max)) as i8
}

/// Bytes of `k` per chunk of the expanded row pair (its buffer, `xq` in
/// [`drive_row_pairs`], is `4 * KC` bytes of stack).
const KC: usize = 512;
/// Columns per block of [`drive_row_pairs`] (its accumulators are
/// `2 * NB` `i32`s of stack).
const NB: usize = 128;

/// The driver of this kernel for `m >= 2` (same contract as the generic
/// [`super`] driver: calls `emit(i, j0, acc)` with `acc[jj]` =
/// `bias[j0 + jj] + sum_p a[i][p] * b[j0 + jj][p]`, wrapping, for every row
/// `i` and column block `j0`; shapes already checked).
///
/// Rows go in pairs (the odd last row paired with itself). The whole words
/// of a pair, `KC` bytes at a time, are sign-extended once into `xq` as
/// halfword pairs (per 4 bytes: `[a0 even, a1 even, a0 odd, a1 odd]`, see
/// the module doc); then [`pair_dots`] runs over every pair of columns,
/// whose weight rows are contiguous in `b`. Per 4 bytes and `2 x 2` outputs
/// that is 2 `LDRD`, 3 `LDR`, 4 `SXTB16` and 8 `SMLAD` (1.16 instructions
/// per MAC with the loop, over pairs of steps), plus the expansion, shared
/// by all columns. The
/// `k % 4` tail bytes are a scalar loop.
///
/// Compiled once (`emit` is a trait object, called once per row and column
/// block): one copy of the driver whatever the output stage.
#[inline(never)]
pub fn drive_row_pairs(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    emit: &mut dyn FnMut(usize, usize, &[i32]),
) {
    let full = k / 4 * 4;
    let padded = k.div_ceil(4) * 4;
    // Not zeroed (2 KB and 1 KB per call would cost more than a small
    // GEMM): each use writes the prefix it reads (`fill_uninit`).
    let mut xq_buf = [MaybeUninit::<[u32; 4]>::uninit(); KC / 4];
    let mut acc_buf = [[MaybeUninit::<i32>::uninit(); NB]; 2];
    let mut i0 = 0;
    while i0 < m {
        let i1 = if i0 + 1 < m { i0 + 1 } else { i0 };
        let (a0, a1) = (row(a, i0, k), row(a, i1, k));
        let mut j0 = 0;
        while j0 < n {
            let nb = NB.min(n - j0);
            let Some(col_bias) = bias.get(j0..j0 + nb) else {
                return;
            };
            let [acc0, acc1] = &mut acc_buf;
            let acc0 = fill_uninit(acc0, col_bias.iter().copied());
            let acc1 = fill_uninit(acc1, col_bias.iter().copied());
            // Chunks of the rows padded with zeros to whole words: a zero
            // byte of `a` adds nothing whatever the weight byte it meets, so
            // the last partial word needs no scalar tail, except for the
            // columns whose padded read would pass the end of `b`.
            let mut p0 = 0;
            while p0 < padded {
                let len = KC.min(padded - p0);
                let end = k.min(p0 + len);
                // `len / 4` groups of 4 words (the rows' bytes `p0 .. end`
                // in `len / 4` words, the last zero padded).
                let xq = expand_pair(
                    a0.get(p0..end).unwrap_or(&[]),
                    a1.get(p0..end).unwrap_or(&[]),
                    &mut xq_buf,
                );
                // Bytes of whole words in this chunk.
                let whole = full.saturating_sub(p0).min(len);
                // The column pairs whose padded reads stay inside `b` (all
                // but perhaps the last pair of `b`), in one checked run.
                let pairs = nb / 2;
                let start = j0 * k + p0;
                let steps = xq.len() / 4;
                let fast = if block_fits(b.len(), start, k, steps, pairs) {
                    pairs
                } else {
                    pairs.saturating_sub(1)
                };
                pair_block(xq, b.get(start..).unwrap_or(&[]), k, fast, acc0, acc1);
                // `as_chunks_mut`, not `chunks_exact_mut`: no run-time chunk
                // size, so no division (and no panic path) at opt-level s.
                let sums = acc0.as_chunks_mut::<2>().0.iter_mut();
                let sums = sums.zip(acc1.as_chunks_mut::<2>().0.iter_mut());
                for (q, ([s00, s01], [s10, s11])) in sums.enumerate().take(pairs).skip(fast) {
                    let t = column_pair_dots(xq, b, (j0 + 2 * q) * k, p0, k, whole, [a0, a1]);
                    *s00 = s00.wrapping_add(t[0]);
                    *s01 = s01.wrapping_add(t[1]);
                    *s10 = s10.wrapping_add(t[2]);
                    *s11 = s11.wrapping_add(t[3]);
                }
                if let (true, Some(s0), Some(s1)) = (nb % 2 == 1, acc0.last_mut(), acc1.last_mut())
                {
                    // The odd last column, paired with itself.
                    let t = column_pair_dots(xq, b, (j0 + nb - 1) * k, p0, 0, whole, [a0, a1]);
                    *s0 = s0.wrapping_add(t[0]);
                    *s1 = s1.wrapping_add(t[2]);
                }
                p0 += len;
            }
            emit(i0, j0, acc0);
            if i1 != i0 {
                emit(i1, j0, acc1);
            }
            j0 += nb;
        }
        i0 += 2;
    }
}

/// Whether `pairs >= 1` column pairs from byte `start` of `b` (`b_len`
/// bytes; columns `stride` bytes apart) can each read `4 * steps` bytes of
/// both columns: the last one ends at `start + (2 pairs - 1) stride + 4
/// steps`.
#[inline(always)]
fn block_fits(b_len: usize, start: usize, stride: usize, steps: usize, pairs: usize) -> bool {
    let end = (2 * pairs)
        .checked_sub(1)
        .and_then(|c| c.checked_mul(stride))
        .and_then(|c| c.checked_add(start))
        .and_then(|c| c.checked_add(4 * steps));
    end.is_some_and(|end| end <= b_len)
}

/// Adds [`pair_dots`] of the expanded chunk `xq` against `pairs` column
/// pairs to the accumulators: pair `q` is the columns at `2 q stride` and
/// `(2 q + 1) stride` of `y`, its sums go to `acc0[2 q ..][..2]` (row 0)
/// and `acc1[2 q ..][..2]` (row 1). One bounds check for the run (nothing
/// is done unless every read fits), then the assembly loop per pair with
/// the accumulators as its initial sums.
#[inline(always)]
fn pair_block(
    xq: &[u32],
    y: &[i8],
    stride: usize,
    pairs: usize,
    acc0: &mut [i32],
    acc1: &mut [i32],
) {
    let steps = xq.len() / 4;
    if steps == 0 || pairs == 0 || !block_fits(y.len(), 0, stride, steps, pairs) {
        return;
    }
    let (s0, _) = acc0.as_chunks_mut::<2>();
    let (s1, _) = acc1.as_chunks_mut::<2>();
    let mut at = 0;
    for (s0, s1) in s0.iter_mut().zip(s1.iter_mut()).take(pairs) {
        let mut c = [s0[0], s0[1], s1[0], s1[1]];
        // `at + stride + 4 * steps <= y.len()` for every pair taken
        // (`block_fits`), `xq.len() >= 4 * steps`.
        pair_dots_at(xq, y, at, stride, steps, &mut c);
        *s0 = [c[0], c[1]];
        *s1 = [c[2], c[3]];
        at += 2 * stride;
    }
}

/// [`pair_dots`] of the expanded chunk `xq` (bytes `p0 .. p0 + xq.len()` of
/// the padded rows, of which the first `whole` are whole words) against the
/// column whose row starts at `col` in `b` (`k` bytes) and the one `stride`
/// bytes after it. Over the padded chunk when `b` holds the bytes that reads
/// (the padding meets zero bytes of `a`), else over its whole words plus a
/// scalar tail of `rows`.
#[inline(always)]
fn column_pair_dots(
    xq: &[u32],
    b: &[i8],
    col: usize,
    p0: usize,
    stride: usize,
    whole: usize,
    rows: [&[i8]; 2],
) -> [i32; 4] {
    let y = b.get(col + p0..).unwrap_or(&[]);
    let steps = xq.len() / 4;
    if steps > 0 && y.len().saturating_sub(stride) >= 4 * steps {
        let mut c = [0i32; 4];
        pair_dots_unchecked(xq, y, stride, steps, &mut c);
        return c;
    }
    column_pair_dots_near_end(xq, b, col, p0, stride, whole, rows)
}

/// [`column_pair_dots`] where the padded read would pass the end of `b`:
/// the whole words, then the scalar tail.
#[cold]
#[inline(never)]
fn column_pair_dots_near_end(
    xq: &[u32],
    b: &[i8],
    col: usize,
    p0: usize,
    stride: usize,
    whole: usize,
    rows: [&[i8]; 2],
) -> [i32; 4] {
    let y = b.get(col + p0..).unwrap_or(&[]);
    let mut t = pair_dots(xq.get(..whole).unwrap_or(&[]), y, stride);
    let full = p0 + whole;
    let tail = rows[0].len().saturating_sub(full);
    for (c, at) in [col, col + stride].into_iter().enumerate() {
        let w = b.get(at + full..at + full + tail).unwrap_or(&[]);
        for (r, a) in rows.iter().enumerate() {
            if let Some(s) = t.get_mut(2 * r + c) {
                *s = s.wrapping_add(dot_bytes(a.get(full..).unwrap_or(&[]), w));
            }
        }
    }
    t
}

/// Row `i` (`len` long) of a row-major matrix, or empty if out of range.
#[inline(always)]
fn row(x: &[i8], i: usize, len: usize) -> &[i8] {
    sub(x, i * len, len)
}

/// `x[at .. at + len]`, or empty if out of range.
#[inline(always)]
fn sub(x: &[i8], at: usize, len: usize) -> &[i8] {
    x.get(at..at + len).unwrap_or(&[])
}

/// Sign-extends the row pair `a0`, `a1` (equally long, the last partial
/// word zero padded) into `xq`, as many words as fit, and returns what it
/// wrote: per word `[SXTB16(a0), SXTB16(a1), SXTB16(a0, ROR 8), SXTB16(a1,
/// ROR 8)]`.
#[inline(always)]
pub(super) fn expand_pair<'x>(
    a0: &[i8],
    a1: &[i8],
    xq: &'x mut [MaybeUninit<[u32; 4]>],
) -> &'x [u32] {
    let (_, t0) = a0.as_chunks::<4>();
    let (_, t1) = a1.as_chunks::<4>();
    let mut written = expand_words(a0, a1, xq);
    if let (false, Some(slot)) = (t0.is_empty(), xq.get_mut(written)) {
        let (x0, x1) = (padded_word(t0), padded_word(t1));
        slot.write([sxtb16(x0), sxtb16(x1), sxtb16_ror8(x0), sxtb16_ror8(x1)]);
        written += 1;
    }
    let done = xq.get(..written).unwrap_or(&[]);
    // SAFETY: `expand_words` and the tail wrote the first `written` slots,
    // and `MaybeUninit<T>` has the layout of `T`.
    let done: &[[u32; 4]] =
        unsafe { core::slice::from_raw_parts(done.as_ptr().cast(), done.len()) };
    done.as_flattened()
}

/// The whole words of [`expand_pair`]: writes the first `w = min(a0.len()
/// / 4, a1.len() / 4, dst.len())` slots of `dst` and returns `w`. One loop
/// of inline assembly, 10 instructions per word pair (2 `LDR`, 4
/// `SXTB16`, 2 `STRD`, `SUBS`, `BNE`).
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
fn expand_words(a0: &[i8], a1: &[i8], dst: &mut [MaybeUninit<[u32; 4]>]) -> usize {
    let words = (a0.len() / 4).min(a1.len() / 4).min(dst.len());
    if words == 0 {
        return 0;
    }
    // SAFETY: the loop runs `words >= 1` times; step `s` reads the words at
    // `4 s` of `a0` and `a1` (`LDR`, unaligned allowed on ARMv7-M; `4 s + 4
    // <= a.len()`) and writes the 16 bytes of `dst[s]` (`s < dst.len()`;
    // `[u32; 4]` is word aligned, as `STRD` needs). Only registers, the
    // flags and those slots are written.
    unsafe {
        core::arch::asm!(
            "2:",
            "ldr {x0}, [{p0}], #4",
            "ldr {x1}, [{p1}], #4",
            "sxtb16 {e0}, {x0}",
            "sxtb16 {e1}, {x1}",
            "sxtb16 {x0}, {x0}, ror #8",
            "sxtb16 {x1}, {x1}, ror #8",
            "strd {e0}, {e1}, [{d}], #16",
            "strd {x0}, {x1}, [{d}, #-8]",
            "subs {n}, {n}, #1",
            "bne 2b",
            p0 = inout(reg) a0.as_ptr() => _,
            p1 = inout(reg) a1.as_ptr() => _,
            d = inout(reg) dst.as_mut_ptr() => _,
            n = inout(reg) words => _,
            x0 = out(reg) _,
            x1 = out(reg) _,
            e0 = out(reg) _,
            e1 = out(reg) _,
            options(nostack),
        );
    }
    words
}

/// Host model of the assembly loop of [`expand_words`].
#[cfg(not(panoloc_arm_dsp))]
fn expand_words(a0: &[i8], a1: &[i8], dst: &mut [MaybeUninit<[u32; 4]>]) -> usize {
    let (w0, _) = a0.as_chunks::<4>();
    let (w1, _) = a1.as_chunks::<4>();
    let words = fill_uninit(
        dst,
        w0.iter().zip(w1).map(|(x0, x1)| {
            let (x0, x1) = (word(x0), word(x1));
            [sxtb16(x0), sxtb16(x1), sxtb16_ror8(x0), sxtb16_ror8(x1)]
        }),
    );
    words.len()
}

/// Writes `items` into the first slots of `buf` (as many as both have) and
/// returns those slots, now initialized.
#[inline(always)]
pub(super) fn fill_uninit<T: Copy>(
    buf: &mut [MaybeUninit<T>],
    items: impl IntoIterator<Item = T>,
) -> &mut [T] {
    let mut n = 0;
    for (slot, v) in buf.iter_mut().zip(items) {
        slot.write(v);
        n += 1;
    }
    // SAFETY: the first `n <= buf.len()` slots were just written, and
    // `MaybeUninit<T>` has the layout of `T`.
    unsafe { core::slice::from_raw_parts_mut(buf.as_mut_ptr().cast::<T>(), n) }
}

/// Up to 4 bytes as a little-endian word, zero padded (byte loads: the
/// copy into a zeroed array became two `memcpy` calls).
#[inline(always)]
fn padded_word(x: &[i8]) -> u32 {
    let byte = |i: usize| x.get(i).map_or(0, |&b| u32::from(b as u8));
    byte(0) | byte(1) << 8 | byte(2) << 16 | byte(3) << 24
}

/// The `2 x 2` dot products `[a0.y0, a0.y1, a1.y0, a1.y1]` (wrapping) over
/// `xq.len() / 4` words: `xq` is an expanded row pair ([`expand_pair`]),
/// `y` holds column 0's bytes from 0 and column 1's from `stride` (each
/// `xq.len()` bytes). Zeros if `y` is too short.
#[inline(always)]
fn pair_dots(xq: &[u32], y: &[i8], stride: usize) -> [i32; 4] {
    let steps = xq.len() / 4;
    let mut c = [0i32; 4];
    let need = stride.checked_add(4 * steps);
    if steps == 0 || need.is_none_or(|need| y.len() < need) {
        return c;
    }
    pair_dots_unchecked(xq, y, stride, steps, &mut c);
    c
}

/// [`pair_dots`] after its checks (`steps >= 1` words, `xq.len() >= 4 *
/// steps`, `y.len() >= stride + 4 * steps`).
#[inline(always)]
fn pair_dots_unchecked(xq: &[u32], y: &[i8], stride: usize, steps: usize, c: &mut [i32; 4]) {
    pair_dots_at(xq, y, 0, stride, steps, c);
}

/// The `2 x 2` sums of [`pair_dots`] over `y[at..]`, added to `c`
/// (`steps >= 1` words, `xq.len() >= 4 * steps`, `y.len() >= at + stride +
/// 4 * steps`, which the callers check): one loop of inline assembly over
/// pairs of steps (an odd step first), 18.5 instructions per 4 bytes.
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
fn pair_dots_at(xq: &[u32], y: &[i8], at: usize, stride: usize, steps: usize, c: &mut [i32; 4]) {
    let [mut c00, mut c01, mut c10, mut c11] = *c;
    // SAFETY: per step the loop reads 16 bytes of `xq` (two `LDRD`, word
    // aligned as `xq` is `[u32]`), `steps` steps: `4 * steps <= xq.len()`
    // words; and the words at `at + 4 s` and `at + stride + 4 s` of `y`
    // (`LDR`, unaligned allowed on ARMv7-M), the last ending at `at +
    // stride + 4 * steps <= y.len()` (so `y.as_ptr() + at` is in bounds).
    // `off = stride - 4` (wrapping) addresses column 1 after the
    // post-increment of `pb`. `LSRS` sets C to the odd step and Z for no
    // pair of steps (`steps / 2` pairs follow it); `LDR`, `LDRD`, `SXTB16`
    // and `SMLAD` leave both flags alone (`SMLAD` sets only Q), so the `BEQ`
    // tests the `LSRS`, and the count-down of a non-zero count ends. Only
    // registers and the flags are written.
    unsafe {
        core::arch::asm!(
            "lsrs {n}, {n}, #1",
            "bcc 3f",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldr {y}, [{pb}], #4",
            "sxtb16 {t}, {y}",
            "smlad {c00}, {xa}, {t}, {c00}",
            "smlad {c10}, {xb}, {t}, {c10}",
            "ldr {t}, [{pb}, {off}]",
            "sxtb16 {y}, {y}, ror #8",
            "sxtb16 {t}, {t}",
            "smlad {c01}, {xa}, {t}, {c01}",
            "smlad {c11}, {xb}, {t}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "smlad {c00}, {xa}, {y}, {c00}",
            "smlad {c10}, {xb}, {y}, {c10}",
            "ldr {t}, [{pb}, {off}]",
            "sxtb16 {t}, {t}, ror #8",
            "smlad {c01}, {xa}, {t}, {c01}",
            "smlad {c11}, {xb}, {t}, {c11}",
            "3:",
            "beq 4f",
            "2:",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldr {y}, [{pb}], #4",
            "sxtb16 {t}, {y}",
            "smlad {c00}, {xa}, {t}, {c00}",
            "smlad {c10}, {xb}, {t}, {c10}",
            "ldr {t}, [{pb}, {off}]",
            "sxtb16 {y}, {y}, ror #8",
            "sxtb16 {t}, {t}",
            "smlad {c01}, {xa}, {t}, {c01}",
            "smlad {c11}, {xb}, {t}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "smlad {c00}, {xa}, {y}, {c00}",
            "smlad {c10}, {xb}, {y}, {c10}",
            "ldr {t}, [{pb}, {off}]",
            "sxtb16 {t}, {t}, ror #8",
            "smlad {c01}, {xa}, {t}, {c01}",
            "smlad {c11}, {xb}, {t}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "ldr {y}, [{pb}], #4",
            "sxtb16 {t}, {y}",
            "smlad {c00}, {xa}, {t}, {c00}",
            "smlad {c10}, {xb}, {t}, {c10}",
            "ldr {t}, [{pb}, {off}]",
            "sxtb16 {y}, {y}, ror #8",
            "sxtb16 {t}, {t}",
            "smlad {c01}, {xa}, {t}, {c01}",
            "smlad {c11}, {xb}, {t}, {c11}",
            "ldrd {xa}, {xb}, [{pa}], #8",
            "smlad {c00}, {xa}, {y}, {c00}",
            "smlad {c10}, {xb}, {y}, {c10}",
            "ldr {t}, [{pb}, {off}]",
            "sxtb16 {t}, {t}, ror #8",
            "smlad {c01}, {xa}, {t}, {c01}",
            "smlad {c11}, {xb}, {t}, {c11}",
            "subs {n}, {n}, #1",
            "bne 2b",
            "4:",
            pa = inout(reg) xq.as_ptr() => _,
            pb = inout(reg) y.as_ptr().wrapping_add(at) => _,
            off = in(reg) stride.wrapping_sub(4),
            n = inout(reg) steps => _,
            c00 = inout(reg) c00,
            c01 = inout(reg) c01,
            c10 = inout(reg) c10,
            c11 = inout(reg) c11,
            xa = out(reg) _,
            xb = out(reg) _,
            y = out(reg) _,
            t = out(reg) _,
            options(nostack, readonly),
        );
    }
    *c = [c00, c01, c10, c11];
}

/// Host model of the assembly loop of [`pair_dots_at`] (same reads, same
/// instruction semantics).
#[cfg(not(panoloc_arm_dsp))]
fn pair_dots_at(xq: &[u32], y: &[i8], at: usize, stride: usize, steps: usize, c: &mut [i32; 4]) {
    let y = y.get(at..).unwrap_or(&[]);
    let at = |p: usize| {
        y.get(p..p + 4).map_or(0, |w| {
            u32::from_le_bytes([w[0] as u8, w[1] as u8, w[2] as u8, w[3] as u8])
        })
    };
    for (s, x) in xq.chunks_exact(4).take(steps).enumerate() {
        let (y0, y1) = (at(4 * s), at(stride + 4 * s));
        c[0] = smlad(x[2], sxtb16_ror8(y0), smlad(x[0], sxtb16(y0), c[0]));
        c[2] = smlad(x[3], sxtb16_ror8(y0), smlad(x[1], sxtb16(y0), c[2]));
        c[1] = smlad(x[2], sxtb16_ror8(y1), smlad(x[0], sxtb16(y1), c[1]));
        c[3] = smlad(x[3], sxtb16_ror8(y1), smlad(x[1], sxtb16(y1), c[3]));
    }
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
    match (a.as_slice(), b.as_slice()) {
        ([a0, a1], [b0, b1]) => {
            let t = tile_2x2(a0, a1, b0, b1);
            for (o, t) in out.iter_mut().flatten().zip(t) {
                *o = t;
            }
        }
        ([a0], [b0, b1, b2, b3]) => {
            let t = tile_1x4(a0, [b0, b1, b2, b3]);
            for (o, t) in out.iter_mut().flatten().zip(t) {
                *o = t;
            }
        }
        _ => {
            for (out_r, ar) in out.iter_mut().zip(&a) {
                for (o, bc) in out_r.iter_mut().zip(&b) {
                    *o = dot(ar, bc);
                }
            }
        }
    }
    out
}

/// The `2 x 2` tile of rows of length `k` (all four equally long):
/// `[a0.b0, a0.b1, a1.b0, a1.b1]`.
#[inline(always)]
fn tile_2x2(a0: &[i8], a1: &[i8], b0: &[i8], b1: &[i8]) -> [i32; 4] {
    let (w_a0, t_a0) = a0.as_chunks::<4>();
    let (w_a1, t_a1) = a1.as_chunks::<4>();
    let (w_b0, t_b0) = b0.as_chunks::<4>();
    let (w_b1, t_b1) = b1.as_chunks::<4>();
    let mut acc = [0i32; 4];
    for (((x0, x1), y0), y1) in w_a0.iter().zip(w_a1).zip(w_b0).zip(w_b1) {
        let (x0, x1, y0, y1) = (word(x0), word(x1), word(y0), word(y1));
        let (x0e, x0o) = (sxtb16(x0), sxtb16_ror8(x0));
        let (x1e, x1o) = (sxtb16(x1), sxtb16_ror8(x1));
        let (y0e, y0o) = (sxtb16(y0), sxtb16_ror8(y0));
        acc[0] = smlad(x0o, y0o, smlad(x0e, y0e, acc[0]));
        acc[2] = smlad(x1o, y0o, smlad(x1e, y0e, acc[2]));
        let (y1e, y1o) = (sxtb16(y1), sxtb16_ror8(y1));
        acc[1] = smlad(x0o, y1o, smlad(x0e, y1e, acc[1]));
        acc[3] = smlad(x1o, y1o, smlad(x1e, y1e, acc[3]));
    }
    let pairs = [(t_a0, t_b0), (t_a0, t_b1), (t_a1, t_b0), (t_a1, t_b1)];
    for (s, (x, y)) in acc.iter_mut().zip(pairs) {
        *s = s.wrapping_add(dot_bytes(x, y));
    }
    acc
}

/// The `1 x 4` tile of rows of length `k`: `[a.b0, a.b1, a.b2, a.b3]`.
#[inline(always)]
fn tile_1x4(a: &[i8], b: [&[i8]; 4]) -> [i32; 4] {
    let (w_a, t_a) = a.as_chunks::<4>();
    let [(w0, t0), (w1, t1), (w2, t2), (w3, t3)] = b.map(<[i8]>::as_chunks::<4>);
    let mut acc = [0i32; 4];
    for ((((x, y0), y1), y2), y3) in w_a.iter().zip(w0).zip(w1).zip(w2).zip(w3) {
        let x = word(x);
        let (xe, xo) = (sxtb16(x), sxtb16_ror8(x));
        for (s, y) in acc.iter_mut().zip([y0, y1, y2, y3]) {
            let y = word(y);
            *s = smlad(xo, sxtb16_ror8(y), smlad(xe, sxtb16(y), *s));
        }
    }
    for (s, y) in acc.iter_mut().zip([t0, t1, t2, t3]) {
        *s = s.wrapping_add(dot_bytes(t_a, y));
    }
    acc
}

/// `sum_p x[p] * y[p]` (wrapping) over equally long rows, a word at a time.
#[inline(always)]
fn dot(x: &[i8], y: &[i8]) -> i32 {
    let (wx, tx) = x.as_chunks::<4>();
    let (wy, ty) = y.as_chunks::<4>();
    let mut s = 0i32;
    for (x, y) in wx.iter().zip(wy) {
        let (x, y) = (word(x), word(y));
        s = smlad(
            sxtb16_ror8(x),
            sxtb16_ror8(y),
            smlad(sxtb16(x), sxtb16(y), s),
        );
    }
    s.wrapping_add(dot_bytes(tx, ty))
}

/// `sum_p x[p] * y[p]` (wrapping), a byte at a time (the `k % 4` tails).
#[inline(always)]
fn dot_bytes(x: &[i8], y: &[i8]) -> i32 {
    x.iter().zip(y).fold(0i32, |s, (&x, &w)| {
        s.wrapping_add(i32::from(x) * i32::from(w))
    })
}

/// Four bytes as a little-endian word (one unaligned `LDR`; ARMv7-M allows
/// unaligned word loads).
#[inline(always)]
fn word(x: &[i8; 4]) -> u32 {
    u32::from_le_bytes(x.map(|b| b as u8))
}

/// `SXTB16 rd, rm`: bytes 0 and 2 of `x`, sign-extended to the low and high
/// halfwords.
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
pub(super) fn sxtb16(x: u32) -> u32 {
    let r: u32;
    // SAFETY: a register-only DSP instruction of ARMv7E-M (the targets
    // `panoloc_arm_dsp` is set for); it reads `x`, writes `r` and nothing
    // else, flags included.
    unsafe {
        core::arch::asm!(
            "sxtb16 {r}, {x}",
            r = lateout(reg) r,
            x = in(reg) x,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    r
}

/// `SXTB16 rd, rm, ROR #8`: bytes 1 and 3 of `x`, sign-extended to the low
/// and high halfwords.
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
pub(super) fn sxtb16_ror8(x: u32) -> u32 {
    let r: u32;
    // SAFETY: as in `sxtb16`.
    unsafe {
        core::arch::asm!(
            "sxtb16 {r}, {x}, ror #8",
            r = lateout(reg) r,
            x = in(reg) x,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    r
}

/// `SMLAD rd, rn, rm, ra`: `acc + lo(x) * lo(y) + hi(x) * hi(y)` with the
/// halfwords signed, modulo 2^32.
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
pub(super) fn smlad(x: u32, y: u32, acc: i32) -> i32 {
    let r: i32;
    // SAFETY: a register-only DSP instruction of ARMv7E-M; it reads `x`,
    // `y`, `acc`, writes `r` and may set the sticky Q flag (so no
    // `preserves_flags`), nothing else.
    unsafe {
        core::arch::asm!(
            "smlad {r}, {x}, {y}, {acc}",
            r = lateout(reg) r,
            x = in(reg) x,
            y = in(reg) y,
            acc = in(reg) acc,
            options(pure, nomem, nostack),
        );
    }
    r
}

/// Host model of `SXTB16` (for the unit tests).
#[cfg(not(panoloc_arm_dsp))]
pub(super) fn sxtb16(x: u32) -> u32 {
    let lo = x as u8 as i8 as i16 as u16;
    let hi = (x >> 16) as u8 as i8 as i16 as u16;
    u32::from(lo) | (u32::from(hi) << 16)
}

/// Host model of `SXTB16 .., ROR #8`.
#[cfg(not(panoloc_arm_dsp))]
pub(super) fn sxtb16_ror8(x: u32) -> u32 {
    sxtb16(x.rotate_right(8))
}

/// Host model of `SMLAD`.
#[cfg(not(panoloc_arm_dsp))]
pub(super) fn smlad(x: u32, y: u32, acc: i32) -> i32 {
    let (xl, xh) = (i32::from(x as i16), i32::from((x >> 16) as i16));
    let (yl, yh) = (i32::from(y as i16), i32::from((y >> 16) as i16));
    acc.wrapping_add(xl * yl).wrapping_add(xh * yh)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    fn reference(x: &[i8], y: &[i8]) -> i32 {
        x.iter()
            .zip(y)
            .fold(0, |s, (&a, &b)| s.wrapping_add(i32::from(a) * i32::from(b)))
    }

    /// The 32-bit output stage against TFLite's form
    /// (`multiply_by_quantized_multiplier`, saturating zero point, clamp).
    #[test]
    fn requant32_equals_tflite_form() {
        use crate::kernels::requant::multiply_by_quantized_multiplier;
        let mut rng = Rng(0x2468_ace1);
        for i in 0..300_000u32 {
            let x = match i % 5 {
                0 => rng.next() as i32,
                1 => [i32::MIN, i32::MAX, 0, -1, 1][(i / 5 % 5) as usize],
                _ => rng.next() as i32 >> (rng.next() % 32),
            };
            let r = Requant {
                multiplier: match i % 7 {
                    0 => 0,
                    1 => i32::MAX,
                    _ => rng.range(1 << 30, i32::MAX),
                },
                shift: rng.range(-31, 30),
            };
            let z = rng.range(-128, 127);
            let (lo, hi) = if i % 3 == 0 {
                (z as i8, 127)
            } else {
                (-128, 127)
            };
            let want = multiply_by_quantized_multiplier(x, r)
                .saturating_add(z)
                .clamp(i32::from(lo), i32::from(hi)) as i8;
            assert_eq!(requant32(x, r, z, lo, hi), want, "{x} {r:?} {z}");
        }
    }

    /// The row-pair driver (expansion, assembly loop model, column pairs,
    /// chunks of `k`, tails) against the scalar reference, on odd and even
    /// `m` and `n`, `n` over a block and `k` over a chunk.
    #[test]
    fn dsp_row_pair_driver_matches_reference() {
        let mut rng = Rng(0x7e57_0d5b);
        for (m, k, n) in [
            (2, 4, 2),
            (3, 147, 16),
            (5, 9, 3),
            (4, 1152, 7),
            (2, 1, 1),
            (6, 36, NB + 5),
            (2, 2 * KC + 12, 2),
            (3, KC + 3, 5),
            (2, KC - 2, 3),
            (1, 7, 1),
        ] {
            let a = rng.i8s(m * k);
            let b = rng.i8s(n * k);
            let bias: Vec<i32> = (0..n).map(|_| rng.next() as i32).collect();
            let mut got = std::vec![0i32; m * n];
            let mut seen = std::vec![0u32; m * n];
            drive_row_pairs(m, k, n, &a, &b, &bias, &mut |i, j0, acc| {
                for (jj, &v) in acc.iter().enumerate() {
                    got[i * n + j0 + jj] = v;
                    seen[i * n + j0 + jj] += 1;
                }
            });
            assert!(seen.iter().all(|&s| s == 1), "{m} {k} {n}");
            for i in 0..m {
                for j in 0..n {
                    let want = bias[j].wrapping_add(reference(&a[i * k..][..k], &b[j * k..][..k]));
                    assert_eq!(got[i * n + j], want, "{m} {k} {n}: ({i}, {j})");
                }
            }
        }
    }

    #[test]
    fn dsp_instruction_models() {
        assert_eq!(sxtb16(0x80_7f_ff_01), 0x007f_0001);
        assert_eq!(sxtb16_ror8(0x80_7f_ff_01), 0xff80_ffff);
        // (-1 * 3) + (2 * -4) + 10
        assert_eq!(smlad(0x0002_ffff, 0xfffc_0003, 10), -1);
        // Two products of 2^30 on top of i32::MAX: 2^32 - 1, modulo 2^32.
        assert_eq!(smlad(0x8000_8000, 0x8000_8000, i32::MAX), -1);
    }

    /// Every tile shape the driver uses, and a generic one, against the
    /// scalar dot product, with every `k % 4` and extreme bytes.
    #[test]
    fn dsp_tiles_match_reference() {
        let mut rng = Rng(0x5eed_d5b0);
        for k in (0..40).chain([147, 255, 576, 1153]) {
            let rows: Vec<Vec<i8>> = (0..6)
                .map(|i| match i {
                    0 => std::vec![i8::MIN; k],
                    _ => rng.i8s(k),
                })
                .collect();
            let r = |i: usize| rows[i].as_slice();
            let t = tile::<2, 2>(&[r(0), r(1)], &[r(0), r(2)], k);
            assert_eq!(t[0][0], reference(r(0), r(0)), "k {k}");
            assert_eq!(t[0][1], reference(r(0), r(2)), "k {k}");
            assert_eq!(t[1][0], reference(r(1), r(0)), "k {k}");
            assert_eq!(t[1][1], reference(r(1), r(2)), "k {k}");
            let [t] = tile::<1, 4>(&[r(3)], &[r(0), r(1), r(4), r(5)], k);
            for (c, j) in [0, 1, 4, 5].into_iter().enumerate() {
                assert_eq!(t[c], reference(r(3), r(j)), "k {k}");
            }
            let t = tile::<3, 1>(&[r(1), r(2), r(3)], &[r(5)], k);
            for (i, row) in t.iter().enumerate() {
                assert_eq!(row[0], reference(r(i + 1), r(5)), "k {k}");
            }
            // A row shorter than `k` gives zeros.
            if k > 0 {
                let short = &rows[1][..k - 1];
                assert_eq!(tile::<2, 2>(&[r(0), short], &[r(0), r(2)], k), [[0; 2]; 2]);
            }
        }
    }
}
