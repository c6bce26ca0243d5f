//! The fused small-`k` int8 GEMM of the DSP path (ARMv7E-M: Cortex-M4,
//! M7) for the plain output stage: `k` known at compile time (8, 16, 32 or
//! 64, the 1x1 convolutions), so a column pair's whole dot product is one
//! unrolled block of inline assembly with immediate offsets (no loop, no
//! bounds check per pair), the accumulators start at the biases and are
//! requantized straight from registers with the channel's constants, loaded
//! once for both rows.
//!
//! # Arithmetic
//!
//! Rows of `a` go in pairs, each pair sign-extended once into halfword
//! pairs as in [`super::dsp`] (`SXTB16`). Per 4 bytes and `2 x 2` outputs
//! the block is 2 `LDRD` (the expanded pair), 2 `LDR` (a word of each
//! weight row), 4 `SXTB16` and 8 `SMLAD`: 16 instructions for 16 MACs.
//!
//! The output stage is the one of [`super::dsp_requant::PlainTable`] (see
//! its proof) with the zero point folded in: TFLite's value plus the zero
//! point is `floor(V / 2^(31+e))` with `V = acc M + 2^30 + 2^(30+e) -
//! [acc < 0] 2^31 + z 2^(31+e)` (`e = -shift`). For `2 <= e <= 22` and
//! `|z| <= 128`, `|V| < 2^62 + 2^53 + 2^60 + 2^31 < 2^63`, and `V` is one
//! `SMLAL` of `acc * M` onto `(H + (acc >> 31)) 2^32 + 2^30 + (acc &
//! 2^31)` with the per-channel `H = 2^(e-2) + z 2^(e-1)` (the low word
//! `2^30 + 2^31` at most, no carry), exact modulo 2^64; its high word
//! shifted right by `e - 1` is the value, and `SSAT #8` the clamp to
//! `-128 ..= 127`: 6 instructions per output
//! (`AND`, `ORR`, `ADD`, `SMLAL`, `ASR`, `SSAT`), then the store.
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

use super::dsp::{expand_pair, fill_uninit};
use super::dsp_requant::TABLE_CHANNELS;
use crate::kernels::requant::{OutputStage, Requant};

/// Largest `k` the fused kernel takes (its expanded row pair is `4 *
/// K_MAX` bytes of stack).
const K_MAX: usize = 64;

/// The constants of a column pair, as [`block`] reads them (byte offsets
/// 0, 4: the biases; 8, 12, 16 and 20, 24, 28: `high`, `multiplier`,
/// `shift` of each channel; 32: the lower clamp in every byte).
#[derive(Clone, Copy, Debug)]
#[repr(C)]
struct ChannelPair {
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

/// `c = stage(bias + a b^T)` for `[m][k]` `a`, `[n][k]` `b` and `[m][n]`
/// `c` (shapes already checked by the caller, `stage.bias` and
/// `stage.requant` of length `n`), bit-identical to
/// [`super::gemm_i8_reference`] without residual, if the fused kernel
/// covers the GEMM (`k` in 8, 16, 32, 64, `n` even and at most
/// [`TABLE_CHANNELS`], every shift in `-22 ..= -2`, `stage.max = 127`);
/// otherwise returns `false` with `c` untouched.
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
    if !matches!(k, 8 | 16 | 32 | 64)
        || !n.is_multiple_of(2)
        || n > TABLE_CHANNELS
        || stage.max != i8::MAX
        || stage.requant.len() != n
        || stage.bias.len() != n
    {
        return false;
    }
    gemm_plain_covered(m, k, n, a, b, stage, c)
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
    let (z, lo) = (stage.zero_point, stage.min);
    if !(-128..=127).contains(&z) {
        return false;
    }
    let lo4 = u32::from_ne_bytes([lo as u8; 4]);
    let mut buf = [MaybeUninit::<ChannelPair>::uninit(); TABLE_CHANNELS / 2];
    let (rq, _) = stage.requant.as_chunks::<2>();
    let (bias, _) = stage.bias.as_chunks::<2>();
    // Stops at the first pair not covered.
    let pairs = fill_uninit(
        &mut buf,
        rq.iter()
            .zip(bias)
            .map_while(|(r, b)| ChannelPair::new(r, b, z, lo4)),
    );
    if pairs.len() != n / 2 {
        return false;
    }
    match (k, lo == i8::MIN) {
        (8, true) => rows::<8, false>(m, n, a, b, pairs, c),
        (8, false) => rows::<8, true>(m, n, a, b, pairs, c),
        (16, true) => rows::<16, false>(m, n, a, b, pairs, c),
        (16, false) => rows::<16, true>(m, n, a, b, pairs, c),
        (32, true) => rows::<32, false>(m, n, a, b, pairs, c),
        (32, false) => rows::<32, true>(m, n, a, b, pairs, c),
        (64, true) => rows::<64, false>(m, n, a, b, pairs, c),
        (64, false) => rows::<64, true>(m, n, a, b, pairs, c),
        _ => false,
    }
}

/// [`gemm_plain`] for `k = K` (a multiple of 4, at most [`K_MAX`]), with
/// the lower clamp when `CLAMP` (else the clamp is `SSAT`'s `-128 ..=
/// 127`). `pairs` has `n / 2` entries. Rows go in pairs, an odd last row
/// paired with itself and its second row of outputs written to a scratch
/// row. Returns `false`, writing nothing, if a length does not match.
#[inline(always)]
fn rows<const K: usize, const CLAMP: bool>(
    m: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    pairs: &[ChannelPair],
    c: &mut [i8],
) -> bool {
    let (a_rows, []) = a.as_chunks::<K>() else {
        return false;
    };
    let (b_rows, []) = b.as_chunks::<K>() else {
        return false;
    };
    let (b_pairs, []) = b_rows.as_chunks::<2>() else {
        return false;
    };
    if a_rows.len() != m || b_pairs.len() != pairs.len() || Some(c.len()) != m.checked_mul(n) {
        return false;
    }
    let mut xq_buf = [MaybeUninit::<[u32; 4]>::uninit(); K_MAX / 4];
    let mut scratch = [0i8; TABLE_CHANNELS];
    let mut rest = c;
    let mut i = 0;
    while let Some(a0) = a_rows.get(i) {
        let a1 = a_rows.get(i + 1);
        let xq = expand_pair(a0, a1.unwrap_or(a0), &mut xq_buf);
        let Some(xq) = xq.first_chunk::<K>() else {
            return false;
        };
        let Some((out0, tail)) = core::mem::take(&mut rest).split_at_mut_checked(n) else {
            return false;
        };
        let (out1, tail) = match a1 {
            Some(_) => match tail.split_at_mut_checked(n) {
                Some(split) => split,
                None => return false,
            },
            None => (scratch.get_mut(..n).unwrap_or(&mut []), tail),
        };
        let (o0, _) = out0.as_chunks_mut::<2>();
        let (o1, _) = out1.as_chunks_mut::<2>();
        let blocks = b_pairs.iter().zip(pairs);
        for ((w, ch), (p0, p1)) in blocks.zip(o0.iter_mut().zip(o1.iter_mut())) {
            let [r0, r1] = block::<K, CLAMP>(xq, w, ch);
            *p0 = (r0 as u16).to_le_bytes().map(|x| x as i8);
            *p1 = (r1 as u16).to_le_bytes().map(|x| x as i8);
        }
        rest = tail;
        i += 2;
    }
    true
}

/// One column pair against the expanded row pair `xq` (`K / 4` groups of 4
/// words, [`expand_pair`]) and the weight rows `w`: the sums `acc[r][c] =
/// bias[c] + a_r . w_c` (wrapping), each requantized (the module doc's
/// output stage, then the lower clamp when `CLAMP`), returned per row in
/// the low halfword of a word (`[col 0, col 1]` bytes; the upper halfword
/// is not specified). One block of inline assembly: per 4 bytes 2 `LDRD`,
/// 2 `LDR`, 4 `SXTB16` and 8 `SMLAD`; per output 6 instructions; 2 `BFI`
/// to pack, and per row `SSUB8` + `SEL` for the clamp.
#[cfg(panoloc_arm_dsp)]
#[inline(always)]
fn block<const K: usize, const CLAMP: bool>(
    xq: &[u32; K],
    w: &[[i8; K]; 2],
    ch: &ChannelPair,
) -> [u32; 2] {
    let (v0, v1): (u32, u32);
    /// One step of 4 bytes, the pointers post-incremented; `first` starts
    /// row 1's sums at row 0's (the biases).
    macro_rules! step {
        (first) => {
            concat!(
                "ldrd {xa}, {xb}, [{pa}], #8\n",
                "ldr {y}, [{pb}], #4\n",
                "ldr {u}, [{pb}, #{k}]\n",
                "sxtb16 {t}, {y}\n",
                "smlad {c10}, {xb}, {t}, {c00}\n",
                "smlad {c00}, {xa}, {t}, {c00}\n",
                "sxtb16 {t}, {u}\n",
                "smlad {c11}, {xb}, {t}, {c01}\n",
                "smlad {c01}, {xa}, {t}, {c01}\n",
                step!(odd),
            )
        };
        (next) => {
            concat!(
                "ldrd {xa}, {xb}, [{pa}], #8\n",
                "ldr {y}, [{pb}], #4\n",
                "ldr {u}, [{pb}, #{k}]\n",
                "sxtb16 {t}, {y}\n",
                "smlad {c00}, {xa}, {t}, {c00}\n",
                "smlad {c10}, {xb}, {t}, {c10}\n",
                "sxtb16 {t}, {u}\n",
                "smlad {c01}, {xa}, {t}, {c01}\n",
                "smlad {c11}, {xb}, {t}, {c11}\n",
                step!(odd),
            )
        };
        (odd) => {
            concat!(
                "ldrd {xa}, {xb}, [{pa}], #8\n",
                "sxtb16 {t}, {y}, ror #8\n",
                "smlad {c00}, {xa}, {t}, {c00}\n",
                "smlad {c10}, {xb}, {t}, {c10}\n",
                "sxtb16 {t}, {u}, ror #8\n",
                "smlad {c01}, {xa}, {t}, {c01}\n",
                "smlad {c11}, {xb}, {t}, {c11}\n",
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
    /// The four output stages and the packing into `c00`.
    macro_rules! tail {
        () => {
            concat!(
                "ldrd {xa}, {xb}, [{ch}, #8]\n",
                "ldr {y}, [{ch}, #16]\n",
                out!("c00"),
                out!("c10"),
                "ldrd {xa}, {xb}, [{ch}, #20]\n",
                "ldr {y}, [{ch}, #28]\n",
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
                "ldr {t}, [{ch}, #32]\n",
                "ssub8 {u}, {c00}, {t}\n",
                "sel {c00}, {c00}, {t}\n",
                "ssub8 {u}, {c10}, {t}\n",
                "sel {c10}, {c10}, {t}\n",
            )
        };
    }
    /// The block: the biases, `K / 4` steps, the output stage.
    macro_rules! run {
        ($($steps:tt)*) => {
            // SAFETY: step `s` reads the 16 bytes at `16 s` of `xq` (two
            // `LDRD`, word aligned as `xq` is `[u32]`; `16 s + 16 <= 4 K`
            // bytes) and the words at `4 s` and `K + 4 s` of `w` (`LDR`,
            // unaligned allowed on ARMv7-M; `K + 4 s + 4 <= 2 K` bytes, `w`
            // being two contiguous `[i8; K]`), `s < K / 4`; `k = K - 4`
            // addresses row 1 after the post-increment of `pb`. The
            // constants are read at byte offsets 0 to 35 of `ch`, a
            // `ChannelPair` (36 bytes, word aligned; `LDRD` needs only word
            // alignment on ARMv7-M). Only registers, the Q flag (`SMLAD`,
            // `SSAT`) and the GE flags (`SSUB8`) are written.
            unsafe {
                core::arch::asm!(
                    "ldrd {c00}, {c01}, [{ch}]\n",
                    $($steps)*
                    tail!(),
                    pa = inout(reg) xq.as_ptr() => _,
                    pb = inout(reg) w.as_ptr() => _,
                    ch = in(reg) core::ptr::from_ref(ch),
                    k = const K - 4,
                    c00 = out(reg) v0,
                    c01 = out(reg) _,
                    c10 = out(reg) v1,
                    c11 = out(reg) _,
                    xa = out(reg) _,
                    xb = out(reg) _,
                    y = out(reg) _,
                    u = out(reg) _,
                    t = out(reg) _,
                    options(nostack, readonly),
                );
            }
        };
    }
    /// [`run`] for `K` (`K / 4` steps), with the clamp when `CLAMP`.
    macro_rules! steps {
        ($($steps:tt)*) => {
            if CLAMP {
                run!($($steps)* clamp!(),)
            } else {
                run!($($steps)*)
            }
        };
    }
    match K {
        8 => steps!(step!(first), step!(next),),
        16 => steps!(step!(first), step!(next), step!(next), step!(next),),
        32 => steps!(
            step!(first),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
        ),
        64 => steps!(
            step!(first),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
            step!(next),
        ),
        _ => return [0; 2],
    }
    [v0, v1]
}

/// Host model of [`block`] (same reads, same instruction semantics).
#[cfg(not(panoloc_arm_dsp))]
fn block<const K: usize, const CLAMP: bool>(
    xq: &[u32; K],
    w: &[[i8; K]; 2],
    ch: &ChannelPair,
) -> [u32; 2] {
    use super::dsp::{smlad, sxtb16, sxtb16_ror8};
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
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::qgemm::gemm_i8_reference;
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    fn requants(rng: &mut Rng, n: usize, i: usize) -> Vec<Requant> {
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
            let bias: Vec<i32> = (0..n)
                .map(|j| match (i + j) % 6 {
                    0 => i32::MAX - rng.range(0, 1 << 20),
                    1 => i32::MIN + rng.range(0, 1 << 20),
                    _ => rng.range(-(1 << 22), 1 << 22),
                })
                .collect();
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
        }
    }
}
