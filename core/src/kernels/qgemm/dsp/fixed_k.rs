//! The fused small-`k` int8 GEMM of the DSP path (ARMv7E-M: Cortex-M4,
//! M7) for the plain output stage: `k` known at compile time (8, 16, 32 or
//! 64, the 1x1 convolutions), so a row pair's whole work is one block of
//! inline assembly with immediate offsets: the two rows expanded once, then
//! a loop over the column pairs (no bounds check per pair, no Rust loop
//! around the block), the accumulators starting at the biases and
//! requantized straight from registers with the channel's constants,
//! loaded once for both rows. The constants are worked out once per
//! output stage ([`Prepared`]): a convolution builds them once for all its
//! output rows (`super::super::FusedGemm`).
//!
//! # Arithmetic
//!
//! Rows of `a` go in pairs, each pair sign-extended once into halfword
//! pairs as in [`super::super::dsp`] (`SXTB16`), on the assembly block's own
//! stack frame. Per 4 bytes and `2 x 2` outputs the loop is 2 `LDRD` (the
//! expanded pair, at fixed offsets from `sp`), 2 `LDR` (a word of each
//! weight row), 4 `SXTB16` and 8 `SMLAD`: 16 instructions for 16 MACs.
//!
//! The output stage is the one of [`super::output_stage::PlainTable`] (see
//! its proof) with the zero point folded in: TFLite's value plus the zero
//! point is `floor(V / 2^(31+e))` with `V = acc M + 2^30 + 2^(30+e) -
//! [acc < 0] 2^31 + z 2^(31+e)` (`e = -shift`). For `2 <= e <= 22` and
//! `|z| <= 128`, `|V| < 2^62 + 2^53 + 2^60 + 2^31 < 2^63`, and `V` is one
//! `SMLAL` of `acc * M` onto `(H + (acc >> 31)) 2^32 + 2^30 + (acc &
//! 2^31)` with the per-channel `H = 2^(e-2) + z 2^(e-1)` (the low word
//! `2^30 + 2^31` at most, no carry), exact modulo 2^64; its high word
//! shifted right by `e - 1` is the value, and `SSAT #8` the clamp to
//! `-128 ..= 127`: 6 instructions per output
//! (`AND`, `ORR`, `ADD`, `SMLAL`, `ASR`, `SSAT`), then 2 `BFI` and one
//! halfword store per row of the column pair, and 4 of loop.
//!
//! A lower clamp above -128 (a fused ReLU) is one more compare. A GEMM
//! outside that (other `k`, odd `n`, more than [`TABLE_CHANNELS`] columns,
//! a shift outside `-22 ..= -2`, an upper clamp below 127) is left to
//! the general DSP path ([`gemm_plain`] returns `false`). Host test builds
//! compile this module with the Rust models of the instructions, so it is
//! unit-tested against the scalar reference on the host; the firmware test
//! runs the real instructions under QEMU.

// Host test builds compile the module only for its unit tests.
#![cfg_attr(not(panoloc_arm_dsp), allow(dead_code))]

use core::mem::MaybeUninit;

#[cfg(not(panoloc_arm_dsp))]
use super::expand_pair;
use super::fill_uninit;
use super::output_stage::TABLE_CHANNELS;
use crate::kernels::requant::{OutputStage, Requant};

/// Largest `k` the fused kernel takes (the host model's expanded row pair
/// is `4 * K_MAX` bytes of stack).
#[cfg(not(panoloc_arm_dsp))]
const K_MAX: usize = 64;

/// The constants of a column pair, as [`row_pair`] reads them (byte
/// offsets 0, 4: the biases; 8, 12, 16 and 20, 24, 28: `high`,
/// `multiplier`, `shift` of each channel; 32: the lower clamp in every
/// byte).
#[derive(Clone, Copy, Debug)]
#[repr(C)]
pub(in crate::kernels::qgemm) struct ChannelPair {
    /// The GEMM biases of both channels.
    bias: [i32; 2],
    /// `[high, multiplier, shift]` of each channel: `high = 2^(e-2) + z
    /// 2^(e-1)`, the high word added before the `SMLAL`; the Q31
    /// multiplier; `shift = e - 1` in `1 ..= 21`.
    stage: [[i32; 3]; 2],
    /// The lower clamp, in each of the 4 bytes.
    lo4: u32,
}

impl ChannelPair {
    /// The pair of channels with requantizations `r`, biases `bias`, output
    /// zero point `z` (in `-128 ..= 127`, checked by the caller) and the
    /// lower clamp in every byte of `lo4`, or `None` if a multiplier is
    /// negative or a shift outside `-22 ..= -2`.
    #[inline(always)]
    fn new(r: &[Requant; 2], bias: &[i32; 2], z: i32, lo4: u32) -> Option<Self> {
        let stage = |r: Requant| {
            // `e - 2` in `0 ..= 20`, `e = -shift`.
            let e2 = (-2i32).wrapping_sub(r.shift) as u32;
            (e2 <= 20 && r.multiplier >= 0)
                .then(|| [(1 + 2 * z) << e2, r.multiplier, e2 as i32 + 1])
        };
        Some(ChannelPair {
            bias: *bias,
            stage: [stage(r[0])?, stage(r[1])?],
            lo4,
        })
    }
}

/// The constants of up to [`TABLE_CHANNELS`] channels (2.3 KB), which
/// [`Prepared::new`] fills.
pub(in crate::kernels::qgemm) type PairBuf = [MaybeUninit<ChannelPair>; TABLE_CHANNELS / 2];

/// An empty [`PairBuf`] (not zeroed).
pub(in crate::kernels::qgemm) const fn pair_buf() -> PairBuf {
    [MaybeUninit::uninit(); TABLE_CHANNELS / 2]
}

/// An output stage the fused kernel covers, for one `k` and `n`, with its
/// constants worked out per column pair: made once, for instance per
/// convolution, and run for each of its GEMMs (one per output row).
#[derive(Clone, Copy, Debug)]
pub(in crate::kernels::qgemm) struct Prepared<'t> {
    /// The GEMM's `k`: 8, 16, 32 or 64.
    k: usize,
    /// Whether the lower clamp is above -128.
    clamp: bool,
    /// The `n / 2` column pairs' constants.
    pairs: &'t [ChannelPair],
}

impl<'t> Prepared<'t> {
    /// The constants of `stage` for `k` and `n`, written to `buf`, or
    /// `None` if the fused kernel does not cover them: `k` in 8, 16, 32,
    /// 64, `n` even, non-zero and at most [`TABLE_CHANNELS`], `stage.bias`
    /// and `stage.requant` of length `n`, the zero point in `-128 ..=
    /// 127`, every multiplier non-negative and every shift in `-22 ..= -2`,
    /// `stage.max = 127` (which covers the checks of
    /// [`super::super::gemm_i8`]'s output stage).
    #[inline(always)]
    pub(in crate::kernels::qgemm) fn new(
        k: usize,
        n: usize,
        stage: &OutputStage<'_>,
        buf: &'t mut PairBuf,
    ) -> Option<Self> {
        if !covers(k, n, stage) {
            return None;
        }
        let (pairs, clamp) = prepare_pairs(n, stage, buf)?;
        Some(Prepared { k, clamp, pairs })
    }

    /// `c = stage(bias + a b^T)` for `[m][k]` `a`, `[n][k]` `b` and
    /// `[m][n]` `c` with the prepared `k`, `n` and stage, bit-identical to
    /// [`super::super::gemm_i8_reference`] without residual. Returns `false`,
    /// writing nothing, if a length does not match. One copy of the eight
    /// kernels for every caller.
    #[inline(never)]
    pub(in crate::kernels::qgemm) fn run(
        &self,
        m: usize,
        a: &[i8],
        b: &[i8],
        c: &mut [i8],
    ) -> bool {
        let pairs = self.pairs;
        match (self.k, self.clamp) {
            (8, false) => rows::<8, false>(m, a, b, pairs, c),
            (8, true) => rows::<8, true>(m, a, b, pairs, c),
            (16, false) => rows::<16, false>(m, a, b, pairs, c),
            (16, true) => rows::<16, true>(m, a, b, pairs, c),
            (32, false) => rows::<32, false>(m, a, b, pairs, c),
            (32, true) => rows::<32, true>(m, a, b, pairs, c),
            (64, false) => rows::<64, false>(m, a, b, pairs, c),
            (64, true) => rows::<64, true>(m, a, b, pairs, c),
            _ => false,
        }
    }
}

/// The column pairs' constants of `stage` for `n` columns in `buf`, and
/// whether its lower clamp is above -128, for [`Prepared::new`] and the
/// other kernels that requantize as [`row_pair`] does
/// (`super::expanded_weights`); `None` if `n`
/// is odd, zero or above `2 buf.len()`, or the stage is not covered (as
/// for [`Prepared::new`]).
#[inline(always)]
pub(in crate::kernels::qgemm) fn prepare_pairs<'t>(
    n: usize,
    stage: &OutputStage<'_>,
    buf: &'t mut [MaybeUninit<ChannelPair>],
) -> Option<(&'t [ChannelPair], bool)> {
    let (z, lo) = (stage.zero_point, stage.min);
    if n == 0
        || !n.is_multiple_of(2)
        || n / 2 > buf.len()
        || stage.max != i8::MAX
        || stage.requant.len() != n
        || stage.bias.len() != n
        || !(-128..=127).contains(&z)
    {
        return None;
    }
    let lo4 = u32::from_ne_bytes([lo as u8; 4]);
    let (rq, _) = stage.requant.as_chunks::<2>();
    let (bias, _) = stage.bias.as_chunks::<2>();
    // Stops at the first pair not covered.
    let pairs = fill_uninit(
        buf,
        rq.iter()
            .zip(bias)
            .map_while(|(r, b)| ChannelPair::new(r, b, z, lo4)),
    );
    (pairs.len() == n / 2).then_some((pairs, lo != i8::MIN))
}

impl ChannelPair {
    /// The GEMM biases of both channels.
    #[inline(always)]
    pub(in crate::kernels::qgemm) fn bias(&self) -> [i32; 2] {
        self.bias
    }

    /// The outputs `[row 0 col 0, row 0 col 1, row 1 col 0, row 1 col 1]`
    /// of the sums `c` (in that order, the biases included), as
    /// [`row_pair`] requantizes them (see the module doc): 6 instructions
    /// per output, then the lower clamp when `clamp`.
    #[inline(always)]
    pub(in crate::kernels::qgemm) fn requant(&self, c: [i32; 4], clamp: bool) -> [i8; 4] {
        let [s0, s1] = self.stage;
        let v = [
            out_stage(c[0], s0),
            out_stage(c[1], s1),
            out_stage(c[2], s0),
            out_stage(c[3], s1),
        ];
        let lo = self.lo4 as u8 as i8;
        if clamp {
            v.map(|x| x.max(i32::from(lo)) as i8)
        } else {
            v.map(|x| x as i8)
        }
    }
}

/// The output stage of [`row_pair`] for accumulator `acc` and a channel's
/// `[high, multiplier, shift]`: a value in `-128 ..= 127` (`AND`, `ORR`,
/// `ADD`, `SMLAL`, `ASR`, `SSAT`).
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
fn out_stage(acc: i32, [high, multiplier, shift]: [i32; 3]) -> i32 {
    let v: i32;
    // SAFETY: register-only instructions of ARMv7E-M (`SMLAL`, `SSAT`);
    // they write only the named registers and the flags (`SSAT` may set
    // Q), no memory.
    unsafe {
        core::arch::asm!(
            "and {t}, {c}, #0x80000000",
            "orr {t}, {t}, #0x40000000",
            "add {u}, {h}, {c}, asr #31",
            "smlal {t}, {u}, {c}, {m}",
            "asr {u}, {u}, {s}",
            "ssat {u}, #8, {u}",
            c = in(reg) acc,
            h = in(reg) high,
            m = in(reg) multiplier,
            s = in(reg) shift,
            t = out(reg) _,
            u = out(reg) v,
            options(pure, nomem, nostack),
        );
    }
    v
}

/// Host model of [`out_stage`] (`SMLAL` modulo 2^64, `SSAT #8`).
#[cfg(not(panoloc_arm_dsp))]
fn out_stage(acc: i32, [high, multiplier, shift]: [i32; 3]) -> i32 {
    let lo = (acc as u32 & 0x8000_0000) | 0x4000_0000;
    let hi = high.wrapping_add(acc >> 31);
    let init = (i64::from(hi) << 32) | i64::from(lo);
    let sum = init.wrapping_add(i64::from(acc) * i64::from(multiplier));
    (((sum >> 32) as i32) >> (shift & 31)).clamp(-128, 127)
}

/// The cheap tests of [`Prepared::new`]: `k`, `n`, the upper clamp and the
/// lengths.
#[inline(always)]
fn covers(k: usize, n: usize, stage: &OutputStage<'_>) -> bool {
    matches!(k, 8 | 16 | 32 | 64)
        && n != 0
        && n.is_multiple_of(2)
        && n <= TABLE_CHANNELS
        && stage.max == i8::MAX
        && stage.requant.len() == n
        && stage.bias.len() == n
}

/// `c = stage(bias + a b^T)` for `[m][k]` `a`, `[n][k]` `b` and `[m][n]`
/// `c` (shapes already checked by the caller, `stage.bias` and
/// `stage.requant` of length `n`), bit-identical to
/// [`super::super::gemm_i8_reference`] without residual, if the fused kernel
/// covers the GEMM ([`Prepared::new`]); otherwise returns `false` with `c`
/// untouched.
#[inline(always)]
pub fn gemm_plain(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    stage: &OutputStage<'_>,
    c: &mut [i8],
) -> bool {
    // The cheap tests first: every other GEMM passes through here.
    covers(k, n, stage) && gemm_plain_covered(m, k, n, a, b, stage, c)
}

/// [`gemm_plain`] after its cheap tests.
#[inline(never)]
fn gemm_plain_covered(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    stage: &OutputStage<'_>,
    c: &mut [i8],
) -> bool {
    let mut buf = pair_buf();
    Prepared::new(k, n, stage, &mut buf).is_some_and(|p| p.run(m, a, b, c))
}

/// [`Prepared::run`] for `k = K` (8, 16, 32 or 64),
/// with the lower clamp when `CLAMP` (else the clamp is `SSAT`'s `-128 ..=
/// 127`); `n = 2 pairs.len()`. Rows go in pairs ([`row_pair`]), an odd
/// last row paired with itself, both rows of outputs written to the same
/// place. Returns `false`, writing nothing, if a length does not match.
#[inline(always)]
fn rows<const K: usize, const CLAMP: bool>(
    m: usize,
    a: &[i8],
    b: &[i8],
    pairs: &[ChannelPair],
    c: &mut [i8],
) -> bool {
    let n = 2 * pairs.len();
    let (a_rows, []) = a.as_chunks::<K>() else {
        return false;
    };
    let (b_rows, []) = b.as_chunks::<K>() else {
        return false;
    };
    let (b_pairs, []) = b_rows.as_chunks::<2>() else {
        return false;
    };
    if n == 0
        || a_rows.len() != m
        || b_pairs.len() != pairs.len()
        || Some(c.len()) != m.checked_mul(n)
    {
        return false;
    }
    let mut rest = c;
    for two in a_rows.chunks(2) {
        let (a0, a1, off) = match two {
            [a0, a1] => (a0, a1, n),
            [a0] => (a0, a0, 0),
            _ => return false,
        };
        // Never `None` (`c` holds `m n` bytes), and `row_pair` never false:
        // `out` holds `off + n` bytes.
        let Some((out, tail)) = core::mem::take(&mut rest).split_at_mut_checked(off + n) else {
            return false;
        };
        if !row_pair::<K, CLAMP>(a0, a1, b_pairs, pairs, out, off) {
            return false;
        }
        rest = tail;
    }
    true
}

/// Whether [`row_pair`]'s writes fit: `pairs` non-empty, `w` at least as
/// long, `out` at least `off + 2 pairs.len()` bytes.
#[inline(always)]
fn row_pair_fits<T>(w: &[T], pairs: &[ChannelPair], out: &[i8], off: usize) -> bool {
    let end = off
        .checked_add(pairs.len())
        .and_then(|x| x.checked_add(pairs.len()));
    !pairs.is_empty() && w.len() >= pairs.len() && end.is_some_and(|end| end <= out.len())
}

/// The row pair `a0`, `a1` against the first `pairs.len()` column pairs of
/// `w` with the constants `pairs`: for each pair `j` the sums `acc[r][c] =
/// bias[c] + a_r . w_c` (wrapping), each requantized (the module doc's
/// output stage, then the lower clamp when `CLAMP`), row 0's two outputs
/// stored at byte `2 j` of `out` and row 1's at `off + 2 j` (row 1's
/// first). Returns `false`, writing nothing, unless [`row_pair_fits`].
///
/// One block of inline assembly: the rows expanded once into halfword
/// pairs on the block's own stack ([`expand_pair`]'s layout; per word 2
/// `LDR`, 4 `SXTB16`, 2 `STRD`), then a loop over the column pairs: per 4
/// bytes 2 `LDRD`, 2 `LDR`, 4 `SXTB16` and 8 `SMLAD` at immediate offsets
/// (the weight pointer advanced by the last load's writeback), per output
/// 6 instructions, 2 `BFI` to pack, per row `SSUB8` + `SEL` for the clamp,
/// 2 `STRH`, and 4 of loop (2 `LDR` from the frame, `CMP`, `BNE`).
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
fn row_pair<const K: usize, const CLAMP: bool>(
    a0: &[i8; K],
    a1: &[i8; K],
    w: &[[[i8; K]; 2]],
    pairs: &[ChannelPair],
    out: &mut [i8],
    off: usize,
) -> bool {
    if !row_pair_fits(w, pairs, out, off) {
        return false;
    }
    let end = pairs.as_ptr_range().end;
    /// Word `$s` of both rows, expanded into the 16 bytes at `16 $s` of the
    /// frame: `[sxtb16(x0), sxtb16(x1), sxtb16_ror8(x0), sxtb16_ror8(x1)]`.
    macro_rules! expand {
        ($s:literal) => {
            concat!(
                "ldr {y}, [{xa}, #4*",
                $s,
                "]\n",
                "ldr {u}, [{xb}, #4*",
                $s,
                "]\n",
                "sxtb16 {t}, {y}\n",
                "sxtb16 {c00}, {u}\n",
                "strd {t}, {c00}, [sp, #16*",
                $s,
                "]\n",
                "sxtb16 {y}, {y}, ror #8\n",
                "sxtb16 {u}, {u}, ror #8\n",
                "strd {y}, {u}, [sp, #16*",
                $s,
                "+8]\n",
            )
        };
    }
    /// Step `$s` of 4 bytes (`pb` is the column pair's address minus 4);
    /// `first` starts row 1's sums at row 0's (the biases), `last` moves
    /// `pb` on to the next column pair (writeback of `2 K`).
    macro_rules! step {
        (@wb next) => {
            ""
        };
        (@wb last) => {
            "!"
        };
        (odd, $s:literal) => {
            concat!(
                "ldrd {xa}, {xb}, [sp, #16*",
                $s,
                "+8]\n",
                "sxtb16 {t}, {y}, ror #8\n",
                "smlad {c00}, {xa}, {t}, {c00}\n",
                "smlad {c10}, {xb}, {t}, {c10}\n",
                "sxtb16 {t}, {u}, ror #8\n",
                "smlad {c01}, {xa}, {t}, {c01}\n",
                "smlad {c11}, {xb}, {t}, {c11}\n",
            )
        };
        (first, $s:literal) => {
            concat!(
                "ldrd {xa}, {xb}, [sp, #16*",
                $s,
                "]\n",
                "ldr {y}, [{pb}, #4+4*",
                $s,
                "]\n",
                "ldr {u}, [{pb}, #{k}+4+4*",
                $s,
                "]\n",
                "sxtb16 {t}, {y}\n",
                "smlad {c10}, {xb}, {t}, {c00}\n",
                "smlad {c00}, {xa}, {t}, {c00}\n",
                "sxtb16 {t}, {u}\n",
                "smlad {c11}, {xb}, {t}, {c01}\n",
                "smlad {c01}, {xa}, {t}, {c01}\n",
                step!(odd, $s),
            )
        };
        ($wb:tt, $s:literal) => {
            concat!(
                "ldrd {xa}, {xb}, [sp, #16*",
                $s,
                "]\n",
                "ldr {y}, [{pb}, #4+4*",
                $s,
                "]\n",
                "ldr {u}, [{pb}, #{k}+4+4*",
                $s,
                "]",
                step!(@wb $wb),
                "\n",
                "sxtb16 {t}, {y}\n",
                "smlad {c00}, {xa}, {t}, {c00}\n",
                "smlad {c10}, {xb}, {t}, {c10}\n",
                "sxtb16 {t}, {u}\n",
                "smlad {c01}, {xa}, {t}, {c01}\n",
                "smlad {c11}, {xb}, {t}, {c11}\n",
                step!(odd, $s),
            )
        };
    }
    /// The output stage of accumulator `$c` with the channel constants
    /// `high` in `xa`, `multiplier` in `xb`, `shift` in `y`; the value
    /// replaces the accumulator.
    macro_rules! out {
        ($c:literal) => {
            concat!(
                "and {t}, {",
                $c,
                "}, #0x80000000\n",
                "orr {t}, {t}, #0x40000000\n",
                "add {u}, {xa}, {",
                $c,
                "}, asr #31\n",
                "smlal {t}, {u}, {",
                $c,
                "}, {xb}\n",
                "asr {",
                $c,
                "}, {u}, {y}\n",
                "ssat {",
                $c,
                "}, #8, {",
                $c,
                "}\n",
            )
        };
    }
    /// The four output stages and the packing into `c00` and `c10` (`ch`
    /// already past the column pair's 36 bytes of constants).
    macro_rules! tail {
        () => {
            concat!(
                "ldrd {xa}, {xb}, [{ch}, #-28]\n",
                "ldr {y}, [{ch}, #-20]\n",
                out!("c00"),
                out!("c10"),
                "ldrd {xa}, {xb}, [{ch}, #-16]\n",
                "ldr {y}, [{ch}, #-8]\n",
                out!("c01"),
                out!("c11"),
                "bfi {c00}, {c01}, #8, #8\n",
                "bfi {c10}, {c11}, #8, #8\n",
            )
        };
    }
    /// The bytewise lower clamp of the packed outputs: `SSUB8` sets a GE
    /// flag per byte where it is at least the clamp, `SEL` keeps those.
    macro_rules! clamp {
        () => {
            concat!(
                "ldr {t}, [{ch}, #-4]\n",
                "ssub8 {u}, {c00}, {t}\n",
                "sel {c00}, {c00}, {t}\n",
                "ssub8 {u}, {c10}, {t}\n",
                "sel {c10}, {c10}, {t}\n",
            )
        };
    }
    /// The block: the frame (the expanded rows, then `off` and `end`), the
    /// expansion, the loop over the column pairs (the biases, `K / 4`
    /// steps, the output stage, the clamp when `CLAMP`, the stores).
    macro_rules! run {
        ($expand:expr, $steps:expr, $clamp:expr) => {
            // SAFETY: the frame is the `4 K + 8` bytes below the incoming
            // `sp`, restored at the end (no `nostack`: the incoming `sp` is
            // aligned, and the block calls nothing); every `sp` access is
            // inside it (`STRD`/`LDRD` word aligned, `4 K + 8` a multiple
            // of 8). The expansion reads the words at `4 s`, `s < K / 4`,
            // of `a0` and `a1` (`[i8; K]`; `LDR`, unaligned allowed on
            // ARMv7-M). The loop runs once per entry of `pairs` (non-empty,
            // `row_pair_fits`): `ch` starts at `pairs`, steps 36 bytes (the
            // size of a `ChannelPair`, asserted below) and stops at its
            // end, and iteration `j` reads bytes 0 to 35 of `pairs[j]`
            // (word aligned: `repr(C)` of `i32`s; `LDRD` needs only word
            // alignment on ARMv7-M), the 2 `K` bytes of `w[j]` (`pb` starts
            // 4 below `w` and advances `2 K` per iteration; step `s` reads
            // at `4 + 4 s` and `K + 4 + 4 s` of `pb`, `s < K / 4`; `w` holds
            // at least `pairs.len()` pairs) and writes the halfwords at `2
            // j` and `off + 2 j` of `out` (`o0` advances 2 per iteration;
            // `off + 2 pairs.len() <= out.len()` by `row_pair_fits`). Only
            // registers, the flags (`CMP`, the Q flag of `SMLAD` and
            // `SSAT`, the GE flags of `SSUB8`), the frame and those
            // halfwords are written.
            unsafe {
                core::arch::asm!(
                    "sub sp, sp, #{frame}",
                    "strd {c01}, {c10}, [sp, #{xqb}]",
                    $expand,
                    "sub {pb}, {pb}, #4",
                    "2:",
                    "ldrd {c00}, {c01}, [{ch}], #36",
                    $steps,
                    tail!(),
                    $clamp,
                    "ldr {u}, [sp, #{xqb}]",
                    "strh {c10}, [{o0}, {u}]",
                    "strh {c00}, [{o0}], #2",
                    "ldr {u}, [sp, #{xqb}+4]",
                    "cmp {ch}, {u}",
                    "bne 2b",
                    "add sp, sp, #{frame}",
                    xa = inout(reg) a0.as_ptr() => _,
                    xb = inout(reg) a1.as_ptr() => _,
                    pb = inout(reg) w.as_ptr() => _,
                    ch = inout(reg) pairs.as_ptr() => _,
                    o0 = inout(reg) out.as_mut_ptr() => _,
                    c01 = inout(reg) off => _,
                    c10 = inout(reg) end => _,
                    c00 = out(reg) _,
                    c11 = out(reg) _,
                    y = out(reg) _,
                    u = out(reg) _,
                    t = out(reg) _,
                    k = const K,
                    xqb = const 4 * K,
                    frame = const 4 * K + 8,
                );
            }
        };
    }
    /// [`run`] for `K = 4 (last + 1)`: the words `0 ..= last`, the first
    /// and last steps named; with the clamp when `CLAMP`.
    macro_rules! kernel {
        ($first:literal $($mid:literal)* ; $last:literal) => {
            if CLAMP {
                run!(
                    concat!(expand!($first), $(expand!($mid),)* expand!($last)),
                    concat!(step!(first, $first), $(step!(next, $mid),)* step!(last, $last)),
                    clamp!()
                )
            } else {
                run!(
                    concat!(expand!($first), $(expand!($mid),)* expand!($last)),
                    concat!(step!(first, $first), $(step!(next, $mid),)* step!(last, $last)),
                    ""
                )
            }
        };
    }
    match K {
        8 => kernel!(0 ; 1),
        16 => kernel!(0 1 2 ; 3),
        32 => kernel!(0 1 2 3 4 5 6 ; 7),
        64 => kernel!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 ; 15),
        _ => return false,
    }
    true
}

/// Host model of [`row_pair`] (same reads and writes, same instruction
/// semantics).
#[cfg(not(panoloc_arm_dsp))]
fn row_pair<const K: usize, const CLAMP: bool>(
    a0: &[i8; K],
    a1: &[i8; K],
    w: &[[[i8; K]; 2]],
    pairs: &[ChannelPair],
    out: &mut [i8],
    off: usize,
) -> bool {
    if !row_pair_fits(w, pairs, out, off) {
        return false;
    }
    let mut xq_buf = [MaybeUninit::<[u32; 4]>::uninit(); K_MAX / 4];
    let xq = expand_pair(a0, a1, &mut xq_buf);
    let Some(xq) = xq.first_chunk::<K>() else {
        return false;
    };
    for (j, (w, ch)) in w.iter().zip(pairs).enumerate() {
        let [r0, r1] = block::<K, CLAMP>(xq, w, ch);
        // `STRH`: the low halfwords, row 1's first.
        for (at, r) in [(off + 2 * j, r1), (2 * j, r0)] {
            if let Some(o) = out.get_mut(at..at + 2) {
                o.copy_from_slice(&(r as u16).to_le_bytes().map(|x| x as i8));
            }
        }
    }
    true
}

// `row_pair`'s loop steps `ch` by 36 bytes.
const _: () = assert!(core::mem::size_of::<ChannelPair>() == 36);

/// Host model of one column pair of [`row_pair`] against the expanded row
/// pair `xq` (`K / 4` groups of 4 words, [`expand_pair`]) and the weight
/// rows `w`: the sums, the output stage, the clamp when `CLAMP`, returned
/// per row in the low halfword of a word (`[col 0, col 1]` bytes; the upper
/// halfword is that of the `BFI` into a sign-extended value).
#[cfg(not(panoloc_arm_dsp))]
fn block<const K: usize, const CLAMP: bool>(
    xq: &[u32; K],
    w: &[[i8; K]; 2],
    ch: &ChannelPair,
) -> [u32; 2] {
    use super::{smlad, sxtb16, sxtb16_ror8};
    let word = |r: &[i8; K], s: usize| {
        let b = |p: usize| r.get(p).copied().unwrap_or(0) as u8;
        u32::from_le_bytes([b(4 * s), b(4 * s + 1), b(4 * s + 2), b(4 * s + 3)])
    };
    let [b0, b1] = ch.bias;
    let mut c = [b0, b1, b0, b1];
    for (s, x) in xq.chunks_exact(4).enumerate() {
        let (y, u) = (word(&w[0], s), word(&w[1], s));
        c[0] = smlad(x[2], sxtb16_ror8(y), smlad(x[0], sxtb16(y), c[0]));
        c[2] = smlad(x[3], sxtb16_ror8(y), smlad(x[1], sxtb16(y), c[2]));
        c[1] = smlad(x[2], sxtb16_ror8(u), smlad(x[0], sxtb16(u), c[1]));
        c[3] = smlad(x[3], sxtb16_ror8(u), smlad(x[1], sxtb16(u), c[3]));
    }
    // The output stage (`SMLAL` modulo 2^64, `SSAT #8`).
    let out = |acc: i32, [high, multiplier, shift]: [i32; 3]| {
        let lo = (acc as u32 & 0x8000_0000) | 0x4000_0000;
        let hi = high.wrapping_add(acc >> 31);
        let init = (i64::from(hi) << 32) | i64::from(lo);
        let sum = init.wrapping_add(i64::from(acc) * i64::from(multiplier));
        (((sum >> 32) as i32) >> (shift & 31)).clamp(-128, 127) as i8
    };
    let [s0, s1] = ch.stage;
    let v = [out(c[0], s0), out(c[1], s1), out(c[2], s0), out(c[3], s1)];
    // `SSUB8` + `SEL`: the bytewise signed max with the clamp.
    let lo = ch.lo4.to_ne_bytes()[0] as i8;
    let v = v.map(|x| if CLAMP { x.max(lo) } else { x } as u8 as u32);
    // The low halfwords hold the outputs (`BFI` into sign-extended values).
    let ext = |x: u32| if x & 0x80 != 0 { x | 0xffff_ff00 } else { x };
    [
        ext(v[0]) & 0xffff_00ff | v[1] << 8,
        ext(v[2]) & 0xffff_00ff | v[3] << 8,
    ]
}

#[cfg(test)]
pub(in crate::kernels::qgemm) mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::qgemm::gemm_i8_reference;
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    /// Biases of `n` columns for case `i`: near `i32::MAX` and `i32::MIN`
    /// (accumulators that wrap) in turn, else within 2^22.
    pub(in crate::kernels::qgemm) fn biases(rng: &mut Rng, n: usize, i: usize) -> Vec<i32> {
        (0..n)
            .map(|j| match (i + j) % 6 {
                0 => i32::MAX - rng.range(0, 1 << 20),
                1 => i32::MIN + rng.range(0, 1 << 20),
                _ => rng.range(-(1 << 22), 1 << 22),
            })
            .collect()
    }

    /// Requantizations of `n` columns for case `i`: zero, `i32::MAX` and
    /// `2^30` multipliers and the shifts -2 and -22 in turn, else random
    /// within the fused kernels' range.
    pub(in crate::kernels::qgemm) fn requants(rng: &mut Rng, n: usize, i: usize) -> Vec<Requant> {
        (0..n)
            .map(|j| Requant {
                multiplier: match (i + j) % 7 {
                    0 => 0,
                    1 => i32::MAX,
                    2 => 1 << 30,
                    _ => rng.range(1 << 30, i32::MAX),
                },
                shift: match (i + j) % 5 {
                    0 => -2,
                    1 => -22,
                    _ => rng.range(-22, -2),
                },
            })
            .collect()
    }

    /// The fused kernel against the scalar reference: every `k` it takes,
    /// odd and even `m`, every covered shift, extreme multipliers, biases
    /// (accumulators that wrap) and zero points, with and without a clamp.
    #[test]
    fn fused_small_k_matches_reference() {
        let mut rng = Rng(0x5a11_c0de);
        let mut runs = 0;
        for i in 0..400usize {
            let k = [8, 16, 32, 64][i % 4];
            let m = 1 + rng.below(9);
            let n = 2 * (1 + rng.below(TABLE_CHANNELS / 2));
            let a: Vec<i8> = match i % 11 {
                0 => std::vec![i8::MIN; m * k],
                _ => rng.i8s(m * k),
            };
            let b: Vec<i8> = match i % 13 {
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
            let max = i8::MAX;
            let stage = OutputStage {
                bias: &bias,
                requant: &rq,
                zero_point,
                min,
                max,
            };
            let mut want = std::vec![0i8; m * n];
            gemm_i8_reference(m, k, n, &a, &b, &stage, None, &mut want).unwrap();
            let mut got = std::vec![0i8; m * n];
            assert!(gemm_plain(m, k, n, &a, &b, &stage, &mut got), "{m} {k} {n}");
            assert_eq!(got, want, "{m} {k} {n}");
            runs += 1;
        }
        assert_eq!(runs, 400);
    }

    /// One [`Prepared`] stage (the constants of a convolution, worked out
    /// once) run on many `a` of odd and even `m`, with and without the
    /// lower clamp, against the scalar reference; a run with a length that
    /// does not match returns `false` and writes nothing.
    #[test]
    fn prepared_once_serves_every_row() {
        let mut rng = Rng(0x0bce_5eed);
        for i in 0..48usize {
            let k = [8, 16, 32, 64][i % 4];
            let n = 2 * (1 + rng.below(TABLE_CHANNELS / 2));
            let b = rng.i8s(n * k);
            let bias: Vec<i32> = (0..n).map(|_| rng.range(-(1 << 20), 1 << 20)).collect();
            let rq = requants(&mut rng, n, i);
            let zero_point = rng.range(-128, 127);
            let min = match i % 3 {
                0 => zero_point as i8,
                1 => rng.range(-127, 100) as i8,
                _ => i8::MIN,
            };
            let stage = OutputStage {
                bias: &bias,
                requant: &rq,
                zero_point,
                min,
                max: i8::MAX,
            };
            let mut buf = pair_buf();
            let prepared = Prepared::new(k, n, &stage, &mut buf).expect("covered");
            for m in [1, 2, 3, 16, 7, 0, 5] {
                let a = rng.i8s(m * k);
                let mut want = std::vec![0i8; m * n];
                gemm_i8_reference(m, k, n, &a, &b, &stage, None, &mut want).unwrap();
                let mut got = std::vec![0i8; m * n];
                assert!(prepared.run(m, &a, &b, &mut got), "{m} {k} {n}");
                assert_eq!(got, want, "{m} {k} {n} {min}");
            }
            let a = rng.i8s(3 * k);
            let mut c = std::vec![7i8; 3 * n];
            assert!(!prepared.run(3, &a[k..], &b, &mut c));
            assert!(!prepared.run(3, &a, &b[2 * k..], &mut c));
            assert!(!prepared.run(3, &a, &b, &mut c[1..]));
            assert!(!prepared.run(2, &a, &b, &mut c));
            assert!(c.iter().all(|&v| v == 7));
        }
    }

    /// The GEMMs the fused kernel leaves to the general path: `c` stays
    /// untouched.
    #[test]
    fn fused_small_k_declines_what_it_does_not_cover() {
        let mut rng = Rng(0xdec1_1ed0);
        let (m, n) = (3, 4);
        for (k, n, shift, max) in [
            (12, n, -5, 127),
            (16, 3, -5, 127),
            (16, n, -1, 127),
            (32, n, -23, 127),
            (16, n, 1, 127),
            (16, n, -5, 100),
        ] {
            let a = rng.i8s(m * k);
            let b = rng.i8s(n * k);
            let bias = std::vec![0i32; n];
            let rq = std::vec![Requant { multiplier: 1 << 30, shift }; n];
            let stage = OutputStage {
                bias: &bias,
                requant: &rq,
                zero_point: 0,
                min: i8::MIN,
                max,
            };
            let mut c = std::vec![7i8; m * n];
            assert!(
                !gemm_plain(m, k, n, &a, &b, &stage, &mut c),
                "{k} {n} {shift}"
            );
            assert!(c.iter().all(|&v| v == 7));
            assert!(Prepared::new(k, n, &stage, &mut pair_buf()).is_none());
        }
    }
}
