//! Int8 kernels (TFLite-style quantization): GEMM with a requantizing
//! epilogue, im2col gather, max pools and (de)quantization.
//!
//! # Scheme
//!
//! * Activations: int8 per tensor, `x = s * (q - z)`, `q` and `z` in
//!   `-128 ..= 127`.
//! * Weights: int8, symmetric per output channel (zero point 0).
//! * Biases: int32 with scale `s_in * s_w[o]`; the GEMM bias must already hold
//!   `-z_in * sum_p w[o][p]`, so that `bias[o] + sum_p q_in[p] * w[o][p]` is the
//!   exact accumulator of `sum_p (q_in[p] - z_in) * w[o][p]` plus the real bias.
//! * Requantization: `z_out + MultiplyByQuantizedMultiplier(acc, M, shift)`,
//!   exactly as TFLite / gemmlowp ([`multiply_by_quantized_multiplier`]).
//!
//! # Determinism
//!
//! Every accumulator is a sum of `i32` products taken modulo 2^32 (wrapping),
//! so the result does not depend on the summation order: the optimised
//! [`gemm_i8`] / [`gemm_i8_i32`] and their scalar references agree bit for
//! bit on every target and input, overflow included (with `k <= 131071` and
//! real accumulators, overflow cannot happen at all). The AVX-512 VNNI path
//! (`vpdpbusd`, unsigned x signed bytes) adds 128 to every activation byte and
//! subtracts `128 * sum_p b[j][p]` per column, which is the same value modulo
//! 2^32.
//!
//! # Paths
//!
//! Both GEMMs share one blocked driver: columns of `c` in blocks of at most
//! 128 (that block of `b`, `block * k` bytes, stays in L2), rows in groups of
//! `MR`, and an `MR x NR` micro-kernel computing `MR * NR` dot products of
//! contiguous `k`-long rows (no packing, so no large buffer). The kernel is
//! the one of the variant the caller's [`Kernels`] value names (chosen at
//! run time, see [`crate::kernels::isa`]):
//!
//! * [`Isa::Avx512Vnni`]: AVX-512 VNNI intrinsics; with `k <= 256` a
//!   packed-panel broadcast kernel instead (no horizontal reductions, which
//!   dominate at small `k`);
//! * [`Isa::Sse2`], [`Isa::Avx2Fma`], [`Isa::Avx512`]: SSE2 intrinsics
//!   (`pmaddwd` on sign-extended bytes, about 20-24 GMAC/s at large `k`),
//!   the output stage's clamp done by saturating packs under SSE2 and by
//!   LLVM-vectorised scalar code compiled for AVX2 above it;
//! * [`Isa::Portable`]: portable Rust (lanes of exact 16-bit products that
//!   LLVM vectorises); on Cortex-M a plain 2 x 2 loop over pairs of bytes
//!   (the build selects a DSP kernel there at compile time, if any).
//!
//! Every variant is bit-identical to the scalar references.
//!
//! No function here allocates or panics: lengths are checked up front and a
//! mismatch is [`Error::BadGraph`].

use crate::error::{Error, Result};
#[cfg(target_arch = "x86_64")]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;
use crate::kernels::rows::rows_mut;
use crate::sphere::{BilinearTap, OUTSIDE};

/// A per-channel requantization: the real multiplier is
/// `multiplier * 2^(shift - 31)`, with `multiplier` in `[2^30, 2^31)` (or 0)
/// and `shift` in `-31 ..= 30`, as TFLite's `QuantizeMultiplier` produces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(C)]
pub struct Requant {
    /// Q31 fixed-point multiplier.
    pub multiplier: i32,
    /// Power-of-two exponent: left shift if positive, rounding right shift if
    /// negative.
    pub shift: i32,
}

impl Requant {
    /// Whether the GEMMs accept this requantization: `multiplier >= 0` and
    /// `shift` in `-31 ..= 30` (the range TFLite allows).
    pub const fn is_valid(self) -> bool {
        self.multiplier >= 0 && self.shift >= -31 && self.shift <= 30
    }
}

/// gemmlowp's `SaturatingRoundingDoublingHighMul` (ARM `SQRDMULH`):
/// `(a * b + 2^30) / 2^31` for `a * b >= 0`, `(a * b + 1 - 2^30) / 2^31`
/// otherwise, with C's division truncating toward zero (so ties round toward
/// plus infinity), and `i32::MAX` for the one overflowing case
/// `a == b == i32::MIN`.
#[inline(always)]
pub fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    let overflow = a == b && a == i32::MIN;
    let ab = i64::from(a) * i64::from(b);
    let nudge: i64 = if ab >= 0 { 1 << 30 } else { 1 - (1 << 30) };
    // |ab| <= 2^62, so neither the sum nor the quotient overflows i64; the
    // quotient fits i32 except in the overflow case (2^31), handled below.
    let high = ((ab + nudge) / (1i64 << 31)) as i32;
    if overflow {
        i32::MAX
    } else {
        high
    }
}

/// gemmlowp's `RoundingDivideByPOT`: `x / 2^exponent` rounded to nearest,
/// ties away from zero (`-5 / 2 -> -3`, `5 / 2 -> 3`). gemmlowp requires
/// `exponent` in `0 ..= 31`; other values are clamped to that range here.
#[inline(always)]
pub fn rounding_divide_by_pot(x: i32, exponent: i32) -> i32 {
    let e = exponent.clamp(0, 31) as u32;
    let mask = ((1i64 << e) - 1) as i32;
    let remainder = x & mask;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> e) + i32::from(remainder > threshold)
}

/// TFLite's `MultiplyByQuantizedMultiplier(x, multiplier, shift)`:
/// `RoundingDivideByPOT(SaturatingRoundingDoublingHighMul(x * 2^max(shift, 0),
/// multiplier), max(-shift, 0))`. `shift` is clamped to `-31 ..= 30`; the
/// left shift wraps on overflow (undefined behaviour in TFLite's C++, which
/// TFLite's valid models never reach).
#[inline(always)]
pub fn multiply_by_quantized_multiplier(x: i32, r: Requant) -> i32 {
    let shift = r.shift.clamp(-31, 30);
    let left = shift.max(0) as u32;
    let right = (-shift).max(0);
    rounding_divide_by_pot(
        saturating_rounding_doubling_high_mul(x.wrapping_shl(left), r.multiplier),
        right,
    )
}

/// Output stage of an int8 layer: `out = clamp(zero_point +
/// multiply_by_quantized_multiplier(acc, requant[j]), min, max)` with
/// `acc = bias[j] + sum_p a[i][p] * b[j][p]` (modulo 2^32).
#[derive(Clone, Copy, Debug)]
pub struct OutputStage<'a> {
    /// `[n]` int32 biases, already including `-z_in * sum_p b[j][p]`.
    pub bias: &'a [i32],
    /// `[n]` per-output-channel requantizations (each [`Requant::is_valid`]).
    pub requant: &'a [Requant],
    /// Output zero point, in `-128 ..= 127`.
    pub zero_point: i32,
    /// Lower clamp (`zero_point` for a fused ReLU, -128 for none).
    pub min: i8,
    /// Upper clamp (`min <= max`).
    pub max: i8,
}

/// Fractional bits kept by each term of the residual epilogue (see
/// [`Residual`]).
pub const RESIDUAL_FRAC_BITS: u32 = 16;

/// A residual tensor added after the GEMM (the skip connection of a residual
/// block, fused into its second convolution).
///
/// With a residual, [`gemm_i8`] computes, for `acc` as in [`OutputStage`]:
///
/// ```text
/// t1  = round_up(acc * M1 * 2^(S1 - 31 + F))              M1, S1 = requant[j]
/// t2  = round_up((res[i][j] - zero_point) * M2 * 2^(S2 - 31 + F))   M2, S2 = requant
/// out = clamp(z_out + round_up((t1 + t2) / 2^F), min, max)
/// ```
///
/// with `F` = [`RESIDUAL_FRAC_BITS`] = 16 and `round_up(x)` = `floor(x + 1/2)`
/// (nearest, ties toward plus infinity), all in `i64` (products exact; a term
/// whose left shift would overflow is clamped beyond `2^45` output units
/// first, which cannot change the clamped output). Each term thus carries 16 fractional bits and the sum is
/// rounded once to an integer: the result is within `0.5 + 2^-16` output LSB
/// of the exact real value, where adding two separately requantized int8
/// values would be off by up to 1 LSB. The multipliers mean the real ratios
/// `s_in * s_w[j] / s_out` and `s_res / s_out`; this epilogue is not
/// TFLite's (TFLite has no fused conv + add), but it is exactly specified and
/// identical on every target.
#[derive(Clone, Copy, Debug)]
pub struct Residual<'a> {
    /// `[m][n]` int8 residual values.
    pub values: &'a [i8],
    /// Zero point of the residual tensor, in `-128 ..= 127`.
    pub zero_point: i32,
    /// Requantization of the residual to the output scale (`s_res / s_out`).
    pub requant: Requant,
}

/// The requantization of one output without residual, structured exactly as
/// TFLite's (the reference path).
#[inline(always)]
fn requant_one(acc: i32, r: Requant, zero_point: i32, min: i8, max: i8) -> i8 {
    let v = multiply_by_quantized_multiplier(acc, r).saturating_add(zero_point);
    v.max(i32::from(min)).min(i32::from(max)) as i8
}

/// The same as [`requant_one`] for a valid `r` (`multiplier >= 0`, `shift`
/// in `-31 ..= 30`) and a zero point in `-128 ..= 127`, in a branch-free
/// form that vectorises: with `multiplier != i32::MIN` SRDHM never saturates
/// and equals `floor((y * M + 2^30) / 2^31)`, and RoundingDivideByPOT by
/// `e > 0` equals `(h + 2^(e-1) - [h < 0]) >> e`.
#[inline(always)]
fn requant_fast(acc: i32, r: Requant, zero_point: i32, min: i8, max: i8) -> i8 {
    let left = r.shift.max(0) as u32 & 31;
    let right = (-r.shift).max(0) as u32 & 63;
    let y = i64::from(acc.wrapping_shl(left));
    let h = (y * i64::from(r.multiplier) + (1 << 30)) >> 31;
    let half = (1i64 << right) >> 1;
    let neg = i64::from(h < 0 && right > 0);
    let v = ((h + half - neg) >> right) + i64::from(zero_point);
    v.max(i64::from(min)).min(i64::from(max)) as i8
}

/// [`requant_fast`] over a row: `out[j] = requant_fast(acc[j], rq[j], ..)`,
/// clamped with SSE2 packs when `SSE2` (see `clamp_rows_sse2`).
#[inline(always)]
fn requant_row<const SSE2: bool>(
    out: &mut [i8],
    acc: &[i32],
    rq: &[Requant],
    zero_point: i32,
    min: i8,
    max: i8,
) {
    #[cfg(target_arch = "x86_64")]
    let (out, acc, rq) = if SSE2 {
        let len = out.len().min(acc.len()).min(rq.len());
        let (out, _) = out.split_at_mut(len);
        let done = clamp_rows_sse2(out, min, max, |j| match (acc.get(j), rq.get(j)) {
            (Some(&x), Some(&r)) => requant_unclamped(x, r, zero_point),
            _ => 0,
        });
        (
            out.get_mut(done..).unwrap_or(&mut []),
            acc.get(done..).unwrap_or(&[]),
            rq.get(done..).unwrap_or(&[]),
        )
    } else {
        (out, acc, rq)
    };
    for ((o, &x), &r) in out.iter_mut().zip(acc).zip(rq) {
        *o = requant_fast(x, r, zero_point, min, max);
    }
}

/// [`requant_fast`] without the final clamp, as `i32`: `|h| < 2^31` and the
/// rounding shift does not increase it, so only the zero point can leave
/// the `i32` range, and saturating there does not change the clamped value.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn requant_unclamped(acc: i32, r: Requant, zero_point: i32) -> i32 {
    let left = r.shift.max(0) as u32 & 31;
    let right = (-r.shift).max(0) as u32 & 63;
    let y = i64::from(acc.wrapping_shl(left));
    let h = (y * i64::from(r.multiplier) + (1 << 30)) >> 31;
    let half = (1i64 << right) >> 1;
    let neg = i64::from(h < 0 && right > 0);
    let v = (h + half - neg) >> right;
    (v as i32).saturating_add(zero_point)
}

/// The SSE2 part of the output stages: `out[j] = clamp(f(j), min, max)` for
/// `j < out.len() / 8 * 8` (returned), 8 at a time, the values from scalar
/// code and the clamp with saturating packs and `i16` min / max (LLVM
/// compiles a scalar clamp to branches, which mispredict on real data).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn clamp_rows_sse2(out: &mut [i8], min: i8, max: i8, f: impl Fn(usize) -> i32) -> usize {
    use core::arch::x86_64::{
        _mm_loadu_si128, _mm_max_epi16, _mm_min_epi16, _mm_packs_epi16, _mm_packs_epi32,
        _mm_set1_epi16, _mm_storel_epi64,
    };
    let full = out.len() / 8 * 8;
    for (c, o) in out.chunks_exact_mut(8).enumerate() {
        let v: [i32; 8] = core::array::from_fn(|l| f(8 * c + l));
        // SAFETY: SSE2 is part of x86-64; the loads read
        // the 32 bytes of `v` (16 at offsets 0 and 16, no alignment
        // needed), the store writes 8 bytes to the 8-byte chunk `o`.
        unsafe {
            let lo = _mm_loadu_si128(v.as_ptr().cast());
            let hi = _mm_loadu_si128(v.as_ptr().add(4).cast());
            // Saturating to i16 keeps every value's clamp to i8 bounds.
            let w = _mm_packs_epi32(lo, hi);
            let w = _mm_min_epi16(
                _mm_max_epi16(w, _mm_set1_epi16(i16::from(min))),
                _mm_set1_epi16(i16::from(max)),
            );
            _mm_storel_epi64(o.as_mut_ptr().cast(), _mm_packs_epi16(w, w));
        }
    }
    full
}

/// `round_up(p * 2^-s)` in `i64` for `s = 31 - shift - F` (`shift` clamped
/// to `-31 ..= 30`): a right shift with rounding for `s > 0`; for `s <= 0` a
/// left shift by `-s` of `p` clamped to `+-2^62 >> -s` (a clamped term is
/// beyond `2^45` output units, larger than anything it is added to, so the
/// final clamp is unaffected). `|p| < 2^62`.
#[inline(always)]
fn scale_residual_term(p: i64, shift: i32) -> i64 {
    const F: i32 = RESIDUAL_FRAC_BITS as i32;
    let s = 31 - shift.clamp(-31, 30) - F;
    let l = (-s).max(0) as u32 & 63;
    let r = s.max(0) as u32 & 63;
    let bound = (1i64 << 62) >> l;
    let half = (1i64 << r) >> 1;
    ((p.max(-bound).min(bound) << l) + half) >> r
}

/// The requantization of one output with a residual (see [`Residual`]).
/// No overflow: `|t1| <= 2^62 + 2^45`, `|t2| < 2^55`.
#[inline(always)]
fn requant_residual(
    acc: i32,
    r: Requant,
    res: i8,
    res_zero_point: i32,
    res_requant: Requant,
    stage: &OutputStage,
) -> i8 {
    let v = requant_residual_value(acc, r, res, res_zero_point, res_requant, stage.zero_point);
    v.max(i64::from(stage.min)).min(i64::from(stage.max)) as i8
}

/// [`requant_residual`] before the clamp (`|v| < 2^48`).
#[inline(always)]
fn requant_residual_value(
    acc: i32,
    r: Requant,
    res: i8,
    res_zero_point: i32,
    res_requant: Requant,
    zero_point: i32,
) -> i64 {
    const F: i32 = RESIDUAL_FRAC_BITS as i32;
    let t1 = scale_residual_term(i64::from(acc) * i64::from(r.multiplier), r.shift);
    let d = i64::from(res) - i64::from(res_zero_point.clamp(-128, 127));
    let t2 = scale_residual_term(d * i64::from(res_requant.multiplier), res_requant.shift);
    ((t1 + t2 + (1 << (F - 1))) >> F) + i64::from(zero_point.clamp(-128, 127))
}

/// Checks the shapes of a GEMM (overflow-safe).
fn check_shapes(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    c_len: usize,
) -> Result<()> {
    let mk = m.checked_mul(k).ok_or(Error::BadGraph)?;
    let nk = n.checked_mul(k).ok_or(Error::BadGraph)?;
    let mn = m.checked_mul(n).ok_or(Error::BadGraph)?;
    if a.len() == mk && b.len() == nk && c_len == mn && bias.len() == n {
        Ok(())
    } else {
        Err(Error::BadGraph)
    }
}

/// Checks an output stage and optional residual against `m x n`.
fn check_stage(
    m: usize,
    n: usize,
    stage: &OutputStage<'_>,
    res: Option<&Residual<'_>>,
) -> Result<()> {
    let zp_ok = |z: i32| (-128..=127).contains(&z);
    let ok = stage.requant.len() == n
        && stage.requant.iter().all(|r| r.is_valid())
        && zp_ok(stage.zero_point)
        && stage.min <= stage.max
        && res.is_none_or(|r| {
            Some(r.values.len()) == m.checked_mul(n) && zp_ok(r.zero_point) && r.requant.is_valid()
        });
    if ok {
        Ok(())
    } else {
        Err(Error::BadGraph)
    }
}

/// `c[i][j] = stage(bias[j] + sum_p a[i][p] * b[j][p])` for `i < m`, `j < n`,
/// in the variant `kernels` names.
///
/// `a` is `[m][k]` int8 activations (row-major; an im2col patch matrix or a
/// pixel-major feature map), `b` is `[n][k]` int8 weights (output-channel
/// major, `k` contiguous), `c` is `[m][n]` int8. The accumulator is taken
/// modulo 2^32 and requantized as documented on [`OutputStage`], or on
/// [`Residual`] when `residual` is given. The result is bit-identical to
/// [`gemm_i8_reference`] in every variant.
///
/// Returns [`Error::BadGraph`] (with `c` untouched) if a slice length does not
/// match the shape, a product of dimensions overflows, a [`Requant`] is not
/// valid, a zero point is outside `-128 ..= 127` or `stage.min > stage.max`.
#[allow(clippy::too_many_arguments)]
pub fn gemm_i8(
    kernels: Kernels,
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    stage: &OutputStage<'_>,
    residual: Option<Residual<'_>>,
    c: &mut [i8],
) -> Result<()> {
    check_shapes(m, k, n, a, b, stage.bias, c.len())?;
    check_stage(m, n, stage, residual.as_ref())?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    let out = Out::I8 { stage, residual, c };
    dispatch(kernels, Gemm { m, k, n, a, b }, stage.bias, out);
    Ok(())
}

/// `c[i][j] = bias[j] + sum_p a[i][p] * b[j][p]` (modulo 2^32), without
/// requantization: for layers whose output goes to the float tail. Shapes as
/// in [`gemm_i8`] (`bias` is `[n]`, `c` is `[m][n]`); bit-identical to
/// [`gemm_i8_i32_reference`] in every variant. Bad lengths or overflowing
/// products are [`Error::BadGraph`].
#[allow(clippy::too_many_arguments)]
pub fn gemm_i8_i32(
    kernels: Kernels,
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    c: &mut [i32],
) -> Result<()> {
    check_shapes(m, k, n, a, b, bias, c.len())?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    dispatch(kernels, Gemm { m, k, n, a, b }, bias, Out::I32(c));
    Ok(())
}

/// The checked operands of a GEMM (`m, n > 0`).
#[derive(Clone, Copy)]
struct Gemm<'a> {
    m: usize,
    k: usize,
    n: usize,
    a: &'a [i8],
    b: &'a [i8],
}

/// What a GEMM writes: requantized int8 or raw `i32` sums.
enum Out<'a, 'b> {
    /// [`gemm_i8`]'s output stage.
    I8 {
        stage: &'b OutputStage<'a>,
        residual: Option<Residual<'a>>,
        c: &'b mut [i8],
    },
    /// [`gemm_i8_i32`]'s raw sums.
    I32(&'b mut [i32]),
}

/// Runs the variant `kernels` names.
fn dispatch(kernels: Kernels, g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 => run_sse2(g, bias, out),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 => {
            // SAFETY: `kernels` proves that the CPU supports AVX2 and FMA.
            unsafe { run_avx2(g, bias, out) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Vnni => {
            // SAFETY: `kernels` proves that the CPU supports AVX-512 F, BW
            // and VNNI (and AVX2, FMA).
            unsafe { run_vnni(g, bias, out) }
        }
        _ => run_portable(g, bias, out),
    }
}

/// The portable variant (the build's base kernel: portable Rust, or the
/// Cortex-M one the build selects).
fn run_portable(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: the base kernel needs no target feature beyond the build's.
    unsafe {
        run::<Base, { base_kernel::MR }, { base_kernel::NR }, { base_kernel::NR1 }, false>(
            g, bias, out,
        )
    }
}

/// The SSE2 variant (every x86-64): `pmaddwd` kernel, packs for the clamp.
#[cfg(target_arch = "x86_64")]
fn run_sse2(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: SSE2 is part of x86-64.
    unsafe { run::<Sse2, { sse2::MR }, { sse2::NR }, { sse2::NR1 }, true>(g, bias, out) }
}

/// The AVX2 variant: the `pmaddwd` kernel, the output stage compiled for
/// AVX2 (LLVM vectorises its scalar clamp).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma")]
fn run_avx2(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: the SSE2 kernel needs nothing beyond x86-64.
    unsafe { run::<Sse2, { sse2::MR }, { sse2::NR }, { sse2::NR1 }, false>(g, bias, out) }
}

/// The AVX-512 VNNI variant.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl,avx512vnni")]
fn run_vnni(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: this function's features are the VNNI kernel's.
    unsafe { run::<Vnni, { vnni::MR }, { vnni::NR }, { vnni::NR1 }, false>(g, bias, out) }
}

/// The shared body of both GEMMs for micro-kernel `K` (`MR`, `NR`, `NR1`
/// its tile shape), the int8 clamp with SSE2 packs when `SSE2`: inlined
/// into each variant's entry point, so it is compiled with its features.
///
/// # Safety
/// The CPU must support `K`'s target features.
#[inline(always)]
unsafe fn run<
    K: MicroKernel,
    const MR: usize,
    const NR: usize,
    const NR1: usize,
    const SSE2: bool,
>(
    g: Gemm<'_>,
    bias: &[i32],
    out: Out<'_, '_>,
) {
    let Gemm { m, k, n, a, b } = g;
    match out {
        Out::I32(c) => {
            // SAFETY: the caller guarantees `K`'s features.
            unsafe {
                drive::<K, MR, NR, NR1>(m, k, n, a, b, bias, |i, j0, acc| {
                    let at = i * n + j0;
                    if let Some(out) = c.get_mut(at..at + acc.len()) {
                        out.copy_from_slice(acc);
                    }
                })
            }
        }
        Out::I8 {
            stage,
            residual: None,
            c,
        } => {
            let (z, lo, hi) = (stage.zero_point, stage.min, stage.max);
            // SAFETY: the caller guarantees `K`'s features.
            unsafe {
                drive::<K, MR, NR, NR1>(m, k, n, a, b, bias, |i, j0, acc| {
                    let at = i * n + j0;
                    let (Some(out), Some(rq)) = (
                        c.get_mut(at..at + acc.len()),
                        stage.requant.get(j0..j0 + acc.len()),
                    ) else {
                        return;
                    };
                    requant_row::<SSE2>(out, acc, rq, z, lo, hi);
                })
            }
        }
        Out::I8 {
            stage,
            residual: Some(res),
            c,
        } => {
            // SAFETY: the caller guarantees `K`'s features.
            unsafe {
                drive::<K, MR, NR, NR1>(m, k, n, a, b, bias, |i, j0, acc| {
                    let at = i * n + j0;
                    let (Some(out), Some(rq), Some(rv)) = (
                        c.get_mut(at..at + acc.len()),
                        stage.requant.get(j0..j0 + acc.len()),
                        res.values.get(at..at + acc.len()),
                    ) else {
                        return;
                    };
                    requant_residual_row::<SSE2>(out, acc, rq, rv, &res, stage);
                })
            }
        }
    }
}

/// [`requant_residual`] over a row, clamped with SSE2 packs when `SSE2`.
#[inline(always)]
fn requant_residual_row<const SSE2: bool>(
    out: &mut [i8],
    acc: &[i32],
    rq: &[Requant],
    rv: &[i8],
    res: &Residual<'_>,
    stage: &OutputStage<'_>,
) {
    let (rz, rr) = (res.zero_point, res.requant);
    #[cfg(target_arch = "x86_64")]
    let (out, acc, rq, rv) = if SSE2 {
        let z = stage.zero_point;
        let done = clamp_rows_sse2(out, stage.min, stage.max, |j| {
            let (x, r, v) = (
                acc.get(j).copied().unwrap_or(0),
                rq.get(j).copied().unwrap_or(Requant {
                    multiplier: 0,
                    shift: 0,
                }),
                rv.get(j).copied().unwrap_or(0),
            );
            let v = requant_residual_value(x, r, v, rz, rr, z);
            // Saturating to i32 does not change the i8 clamp.
            v.clamp(-(1 << 20), 1 << 20) as i32
        });
        (
            out.get_mut(done..).unwrap_or(&mut []),
            acc.get(done..).unwrap_or(&[]),
            rq.get(done..).unwrap_or(&[]),
            rv.get(done..).unwrap_or(&[]),
        )
    } else {
        (out, acc, rq, rv)
    };
    for (((o, &x), &r), &v) in out.iter_mut().zip(acc).zip(rq).zip(rv) {
        *o = requant_residual(x, r, v, rz, rr, stage);
    }
}

/// Scalar reference of [`gemm_i8`]: a plain triple loop (wrapping `i32`
/// sums in order of `p`), then the same per-element output stage. Same
/// arguments, checks and errors; meant for tests.
#[allow(clippy::too_many_arguments)]
pub fn gemm_i8_reference(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    stage: &OutputStage<'_>,
    residual: Option<Residual<'_>>,
    c: &mut [i8],
) -> Result<()> {
    check_shapes(m, k, n, a, b, stage.bias, c.len())?;
    check_stage(m, n, stage, residual.as_ref())?;
    if n == 0 {
        return Ok(());
    }
    for (i, row) in c.chunks_exact_mut(n).enumerate() {
        for (j, out) in row.iter_mut().enumerate() {
            let acc = dot_reference(a, b, k, i, j, stage.bias);
            let r = stage.requant.get(j).copied().unwrap_or(Requant {
                multiplier: 0,
                shift: 0,
            });
            *out = match &residual {
                None => requant_one(acc, r, stage.zero_point, stage.min, stage.max),
                Some(res) => {
                    let v = res.values.get(i * n + j).copied().unwrap_or(0);
                    requant_residual(acc, r, v, res.zero_point, res.requant, stage)
                }
            };
        }
    }
    Ok(())
}

/// Scalar reference of [`gemm_i8_i32`]: a plain triple loop. Same arguments,
/// checks and errors; meant for tests.
pub fn gemm_i8_i32_reference(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    c: &mut [i32],
) -> Result<()> {
    check_shapes(m, k, n, a, b, bias, c.len())?;
    if n == 0 {
        return Ok(());
    }
    for (i, row) in c.chunks_exact_mut(n).enumerate() {
        for (j, out) in row.iter_mut().enumerate() {
            *out = dot_reference(a, b, k, i, j, bias);
        }
    }
    Ok(())
}

/// `bias[j] + sum_p a[i][p] * b[j][p]`, wrapping, in order.
fn dot_reference(a: &[i8], b: &[i8], k: usize, i: usize, j: usize, bias: &[i32]) -> i32 {
    let ar = a.get(i * k..(i + 1) * k).unwrap_or(&[]);
    let br = b.get(j * k..(j + 1) * k).unwrap_or(&[]);
    let mut acc = bias.get(j).copied().unwrap_or(0);
    for (&x, &w) in ar.iter().zip(br) {
        acc = acc.wrapping_add(i32::from(x) * i32::from(w));
    }
    acc
}

// ---------------------------------------------------------------------------
// Blocked driver and micro-kernels.

/// Most columns of `c` per block (the driver's buffers are `MR x NB_MAX`).
const NB_MAX: usize = 128;
/// Bytes of `b` per column block, at most (kept in L2).
const B_BLOCK_BYTES: usize = 384 * 1024;

/// The interface of an int8 GEMM micro-kernel, as a type. Each variant is a
/// module defining `MR`, `NR` (the tile: `MR` rows of `a` x `NR` columns of
/// `c`), `NR1` (columns of a one-row tile), `NAME`, `column_offset(b_row)`
/// (the per-column term the kernel's sums must be corrected by) and
/// `tile::<R, C>(a_rows, b_rows, k)` (`out[r][c] = sum_p a[r][p] *
/// b[c][p] + column_offset(b[c])`, wrapping; rows shorter than `k` give
/// zeros); [`micro_kernel!`] wraps such a module in a type implementing this
/// trait, and the tile shape is passed to the driver as const parameters.
trait MicroKernel {
    /// The kernel's name, for benchmarks and logs.
    const NAME: &'static str;
    /// Largest `k` of the kernel's own small-`k` driver (0: none).
    const SMALL_K_MAX: usize = 0;

    /// The module's `column_offset`.
    fn column_offset(b_row: &[i8]) -> i32;

    /// The module's `tile`.
    ///
    /// # Safety
    /// The CPU must support the kernel's target features.
    unsafe fn tile<const R: usize, const C: usize>(
        a: &[&[i8]; R],
        b: &[&[i8]; C],
        k: usize,
    ) -> [[i32; C]; R];

    /// The small-`k` driver (`k <= SMALL_K_MAX`), same contract as
    /// [`drive`]; the default does nothing.
    ///
    /// # Safety
    /// The CPU must support the kernel's target features.
    #[inline(always)]
    unsafe fn drive_small_k(
        m: usize,
        k: usize,
        n: usize,
        a: &[i8],
        b: &[i8],
        bias: &[i32],
        emit: impl FnMut(usize, usize, &[i32]),
    ) {
        let _ = (m, k, n, a, b, bias, emit);
    }
}

/// `micro_kernel!(Type = module)`: the type `Type` implementing
/// [`MicroKernel`] with `module`'s items.
macro_rules! micro_kernel {
    ($(#[$meta:meta])* $ty:ident = $module:ident) => {
        $(#[$meta])*
        struct $ty;

        impl MicroKernel for $ty {
            const NAME: &'static str = $module::NAME;

            #[inline(always)]
            fn column_offset(b_row: &[i8]) -> i32 {
                $module::column_offset(b_row)
            }

            #[inline(always)]
            unsafe fn tile<const R: usize, const C: usize>(
                a: &[&[i8]; R],
                b: &[&[i8]; C],
                k: usize,
            ) -> [[i32; C]; R] {
                $module::tile::<R, C>(a, b, k)
            }
        }
    };
}

// The base kernel, the portable variant's: portable Rust. (A Cortex-M DSP
// kernel slots in here, selected with
// `#[cfg(all(target_arch = "arm", target_feature = "dsp"))]`.)
use portable as base_kernel;
micro_kernel!(
    /// The base kernel (see `base_kernel`).
    Base = base_kernel
);
#[cfg(target_arch = "x86_64")]
micro_kernel!(
    /// The SSE2 `pmaddwd` kernel.
    Sse2 = sse2
);

/// The AVX-512 VNNI kernel, with its small-`k` driver.
#[cfg(target_arch = "x86_64")]
struct Vnni;

#[cfg(target_arch = "x86_64")]
impl MicroKernel for Vnni {
    const NAME: &'static str = vnni::NAME;
    const SMALL_K_MAX: usize = vnni::SMALL_K_MAX;

    #[inline(always)]
    fn column_offset(b_row: &[i8]) -> i32 {
        vnni::column_offset(b_row)
    }

    #[inline(always)]
    unsafe fn tile<const R: usize, const C: usize>(
        a: &[&[i8]; R],
        b: &[&[i8]; C],
        k: usize,
    ) -> [[i32; C]; R] {
        // SAFETY: the caller guarantees the VNNI kernel's features.
        unsafe { vnni::tile::<R, C>(a, b, k) }
    }

    #[inline(always)]
    unsafe fn drive_small_k(
        m: usize,
        k: usize,
        n: usize,
        a: &[i8],
        b: &[i8],
        bias: &[i32],
        emit: impl FnMut(usize, usize, &[i32]),
    ) {
        // SAFETY: the caller guarantees the VNNI kernel's features.
        unsafe { vnni::drive_small_k(m, k, n, a, b, bias, emit) }
    }
}

/// Name of the GEMM micro-kernel the variant `kernels` runs (`"portable"`,
/// `"sse2"` or `"avx512vnni"`), for benchmarks and logs.
pub fn gemm_kernel_name(kernels: Kernels) -> &'static str {
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 | Isa::Avx2Fma | Isa::Avx512 => Sse2::NAME,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Vnni => Vnni::NAME,
        _ => Base::NAME,
    }
}

/// Row `i` (`len` long) of a row-major matrix, or empty if out of range.
#[inline(always)]
fn row(x: &[i8], i: usize, len: usize) -> &[i8] {
    x.get(i * len..(i + 1) * len).unwrap_or(&[])
}

/// The shared blocked loop over micro-kernel `K` (tile shape `MR x NR`,
/// one-row tiles `1 x NR1`): calls `emit(i, j0, acc)` with `acc[jj]` =
/// `bias[j0 + jj] + sum_p a[i][p] * b[j0 + jj][p]` (wrapping) for every row
/// `i` and every column block starting at `j0`. Shapes already checked,
/// `m, n > 0`.
///
/// # Safety
/// The CPU must support `K`'s target features.
#[inline(always)]
unsafe fn drive<K: MicroKernel, const MR: usize, const NR: usize, const NR1: usize>(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    mut emit: impl FnMut(usize, usize, &[i32]),
) {
    if K::SMALL_K_MAX > 0 && k <= K::SMALL_K_MAX {
        // SAFETY: the caller guarantees `K`'s features.
        unsafe { K::drive_small_k(m, k, n, a, b, bias, emit) };
        return;
    }
    let nb_max = (B_BLOCK_BYTES / k.max(1)).clamp(16, NB_MAX) / 16 * 16;
    let mut col_add = [0i32; NB_MAX];
    let mut buf = [[0i32; NB_MAX]; MR];
    let mut j0 = 0;
    while j0 < n {
        let nb = nb_max.min(n - j0);
        // Per-column additive term: the bias, minus the kernel's offset
        // correction (`128 * sum_p b[j][p]` for VNNI).
        for (jj, d) in col_add.iter_mut().enumerate().take(nb) {
            let j = j0 + jj;
            let bj = bias.get(j).copied().unwrap_or(0);
            *d = bj.wrapping_sub(K::column_offset(row(b, j, k)));
        }
        let col_add = col_add.get(..nb).unwrap_or(&[]);
        let b_rows = |jj: usize, cols: usize, c: usize| row(b, j0 + jj + c.min(cols - 1), k);
        let mut i0 = 0;
        while i0 + MR <= m {
            let a_rows: [&[i8]; MR] = core::array::from_fn(|r| row(a, i0 + r, k));
            let mut jj = 0;
            while jj < nb {
                let cols = NR.min(nb - jj);
                let br: [&[i8]; NR] = core::array::from_fn(|c| b_rows(jj, cols, c));
                // SAFETY: the caller guarantees `K`'s features.
                let t = unsafe { K::tile::<MR, NR>(&a_rows, &br, k) };
                for (dst, t) in buf.iter_mut().zip(&t) {
                    let dst = dst.get_mut(jj..jj + cols).unwrap_or(&mut []);
                    let add = col_add.get(jj..jj + cols).unwrap_or(&[]);
                    for ((d, &s), &o) in dst.iter_mut().zip(t).zip(add) {
                        *d = s.wrapping_add(o);
                    }
                }
                jj += cols;
            }
            for (r, acc) in buf.iter().enumerate() {
                emit(i0 + r, j0, acc.get(..nb).unwrap_or(&[]));
            }
            i0 += MR;
        }
        // Leftover rows, one at a time.
        while i0 < m {
            let a_rows = [row(a, i0, k)];
            let mut jj = 0;
            while jj < nb {
                let cols = NR1.min(nb - jj);
                let br: [&[i8]; NR1] = core::array::from_fn(|c| b_rows(jj, cols, c));
                // SAFETY: the caller guarantees `K`'s features.
                let [t] = unsafe { K::tile::<1, NR1>(&a_rows, &br, k) };
                let dst = buf[0].get_mut(jj..jj + cols).unwrap_or(&mut []);
                let add = col_add.get(jj..jj + cols).unwrap_or(&[]);
                for ((d, &s), &o) in dst.iter_mut().zip(&t).zip(add) {
                    *d = s.wrapping_add(o);
                }
                jj += cols;
            }
            emit(i0, j0, buf[0].get(..nb).unwrap_or(&[]));
            i0 += 1;
        }
        j0 += nb;
    }
}

/// Portable micro-kernels: `R x C` dot products, each with `2 * L` `i32`
/// lanes of exact `i16` products (`2 * L` bytes per step).
mod portable {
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
}

/// SSE2 micro-kernels (every x86-64): each dot product is a 4-lane `i32`
/// accumulator fed by `pmaddwd` (8 bytes of each row sign-extended to `i16`,
/// multiplied lane-wise and summed in adjacent pairs, exactly), reduced
/// horizontally at the end; the last `k % 8` bytes are a scalar loop.
#[cfg(target_arch = "x86_64")]
mod sse2 {
    use core::arch::x86_64::{
        __m128i, _mm_add_epi32, _mm_loadl_epi64, _mm_madd_epi16, _mm_setzero_si128, _mm_srai_epi16,
        _mm_storeu_si128, _mm_unpacklo_epi8,
    };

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

    /// 8 bytes at `p`, sign-extended to 8 `i16` lanes.
    ///
    /// # Safety
    /// `p .. p + 8` must be readable.
    #[inline(always)]
    unsafe fn load8(p: *const i8) -> __m128i {
        // SAFETY: the caller guarantees 8 readable bytes at `p`;
        // `_mm_loadl_epi64` has no alignment requirement; the rest is
        // register-only SSE2, part of x86-64.
        unsafe {
            let x = _mm_loadl_epi64(p.cast());
            // Each byte into the high half of its i16 lane, then an
            // arithmetic shift back down: the sign extension.
            _mm_srai_epi16::<8>(_mm_unpacklo_epi8(x, x))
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
}

/// AVX-512 VNNI micro-kernels: each dot product is a 16-lane `vpdpbusd`
/// accumulator over 64-byte chunks of the two rows (the last chunk a masked
/// load), and the `R * C = 16` accumulators are reduced together by a
/// shuffle tree into one vector.
// The AVX-512 intrinsics are stable since Rust 1.89, the MSRV.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::incompatible_msrv)]
mod vnni {
    use core::arch::x86_64::{
        __m512i, _mm512_add_epi32, _mm512_castps_si512, _mm512_castsi512_ps, _mm512_dpbusd_epi32,
        _mm512_loadu_si512, _mm512_maskz_loadu_epi8, _mm512_set1_epi32, _mm512_set1_epi8,
        _mm512_setzero_si512, _mm512_shuffle_i32x4, _mm512_shuffle_ps, _mm512_storeu_si512,
        _mm512_sub_epi32, _mm512_unpackhi_epi64, _mm512_unpacklo_epi64, _mm512_xor_si512,
    };

    /// Rows of `a` per tile.
    pub const MR: usize = 4;
    /// Columns of `c` per tile (`MR * NR == 16`).
    pub const NR: usize = 4;
    /// Columns per single-row tile.
    pub const NR1: usize = 16;

    /// Kernel name.
    pub const NAME: &str = "avx512vnni";

    /// Largest `k` of the packed small-`k` path.
    pub const SMALL_K_MAX: usize = 256;
    /// Columns per packed panel (two vectors).
    const PW: usize = 32;
    /// Rows per small-`k` tile.
    const PR: usize = 8;

    /// The small-`k` driver (`k <= SMALL_K_MAX`): a `[k / 4][32][4]` panel of
    /// `b + 128` (as `u8`, zero padded: 8 KB) is packed per 32 columns, and
    /// an `8 x 32` kernel broadcasts 4 bytes of each row of `a` against it,
    /// so no horizontal reduction is needed. The offset correction is
    /// `128 * sum_p a[i][p]` per row. Same contract as `super::drive`.
    ///
    /// # Safety
    /// The CPU must support AVX-512 F, BW and VNNI.
    #[inline(always)]
    pub unsafe fn drive_small_k(
        m: usize,
        k: usize,
        n: usize,
        a: &[i8],
        b: &[i8],
        bias: &[i32],
        mut emit: impl FnMut(usize, usize, &[i32]),
    ) {
        if k > SMALL_K_MAX {
            return;
        }
        let quads = k.div_ceil(4);
        let mut panel = [[[0u8; 4]; PW]; SMALL_K_MAX / 4];
        let mut out = [[0i32; PW]; PR];
        let mut j0 = 0;
        while j0 < n {
            let cols = PW.min(n - j0);
            for (q, pq) in panel.iter_mut().enumerate().take(quads) {
                for (c, pc) in pq.iter_mut().enumerate() {
                    *pc = [0; 4];
                    if c < cols {
                        let br = super::row(b, j0 + c, k);
                        for (e, d) in pc.iter_mut().enumerate() {
                            if let Some(&x) = br.get(4 * q + e) {
                                *d = (x as u8) ^ 0x80;
                            }
                        }
                    }
                }
            }
            let mut add = [0i32; PW];
            for (c, d) in add.iter_mut().enumerate().take(cols) {
                *d = bias.get(j0 + c).copied().unwrap_or(0);
            }
            let panel = panel.get(..quads).unwrap_or(&[]);
            let mut i0 = 0;
            while i0 < m {
                if i0 + PR <= m {
                    let rows: [&[i8]; PR] = core::array::from_fn(|r| super::row(a, i0 + r, k));
                    // SAFETY: the caller guarantees the features.
                    unsafe { panel_tile::<PR>(&rows, k, panel, &add, &mut out) };
                    for (r, o) in out.iter().enumerate() {
                        emit(i0 + r, j0, o.get(..cols).unwrap_or(&[]));
                    }
                    i0 += PR;
                } else {
                    let rows = [super::row(a, i0, k)];
                    let (o, _) = out.split_at_mut(1);
                    let Ok(o) = <&mut [[i32; PW]; 1]>::try_from(o) else {
                        return;
                    };
                    // SAFETY: the caller guarantees the features.
                    unsafe { panel_tile::<1>(&rows, k, panel, &add, o) };
                    emit(i0, j0, o[0].get(..cols).unwrap_or(&[]));
                    i0 += 1;
                }
            }
            j0 += cols;
        }
    }

    /// `out[r][c] = add[c] + sum_p a[r][p] * b[c][p]` (wrapping) for the
    /// packed panel (`panel.len() == ceil(k / 4)`); rows shorter than `k`
    /// give nothing.
    #[inline(never)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    fn panel_tile<const R: usize>(
        a: &[&[i8]; R],
        k: usize,
        panel: &[[[u8; 4]; PW]],
        add: &[i32; PW],
        out: &mut [[i32; PW]; R],
    ) {
        if a.iter().any(|x| x.len() < k) || panel.len() != k.div_ceil(4) {
            return;
        }
        let full = k / 4;
        // The last partial quad of each row, zero padded.
        let tail: [i32; R] = core::array::from_fn(|r| {
            let mut t = [0u8; 4];
            for (d, s) in t.iter_mut().zip(a[r].iter().take(k).skip(4 * full)) {
                *d = *s as u8;
            }
            i32::from_le_bytes(t)
        });
        // SAFETY: the `avx512f`, `avx512bw` and `avx512vnni` target features
        // are enabled on this function (its callers prove them). Each
        // `panel[q]` is 128 bytes (two unaligned 64-byte loads at offsets 0
        // and 64); the 4-byte unaligned reads of row `r` at `4 * q` have
        // `4 * q + 4 <= 4 * full <= k <= a[r].len()` (checked above); the
        // stores write 16 `i32`s at offsets 0 and 16 of a `[i32; 32]`.
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); 2]; R];
            for (q, pq) in panel.iter().enumerate() {
                let b0 = _mm512_loadu_si512(pq.as_ptr().cast());
                let b1 = _mm512_loadu_si512(pq.as_ptr().add(16).cast());
                for (acc_r, (ar, t)) in acc.iter_mut().zip(a.iter().zip(&tail)) {
                    let x = if q < full {
                        ar.as_ptr().add(4 * q).cast::<i32>().read_unaligned()
                    } else {
                        *t
                    };
                    let x = _mm512_set1_epi32(x);
                    acc_r[0] = _mm512_dpbusd_epi32(acc_r[0], b0, x);
                    acc_r[1] = _mm512_dpbusd_epi32(acc_r[1], b1, x);
                }
            }
            let add0 = _mm512_loadu_si512(add.as_ptr().cast());
            let add1 = _mm512_loadu_si512(add.as_ptr().add(16).cast());
            for ((o, acc_r), ar) in out.iter_mut().zip(&acc).zip(a) {
                let sum = ar
                    .iter()
                    .take(k)
                    .fold(0i32, |s, &x| s.wrapping_add(i32::from(x)));
                let corr = _mm512_set1_epi32(sum.wrapping_mul(128));
                let v0 = _mm512_sub_epi32(_mm512_add_epi32(acc_r[0], add0), corr);
                let v1 = _mm512_sub_epi32(_mm512_add_epi32(acc_r[1], add1), corr);
                _mm512_storeu_si512(o.as_mut_ptr().cast(), v0);
                _mm512_storeu_si512(o.as_mut_ptr().add(16).cast(), v1);
            }
        }
    }

    /// `128 * sum_p b[p]` (wrapping): the kernel computes
    /// `sum_p (a[p] + 128) * b[p]`.
    #[inline(always)]
    pub fn column_offset(b_row: &[i8]) -> i32 {
        b_row
            .iter()
            .fold(0i32, |s, &x| s.wrapping_add(i32::from(x)))
            .wrapping_mul(128)
    }

    /// `out[r][c] = sum_p (a[r][p] + 128) * b[c][p]` (wrapping) over `p < k`
    /// for `R * C == 16` (otherwise, or if a row is shorter than `k`, zeros).
    #[inline(never)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub fn tile<const R: usize, const C: usize>(
        a: &[&[i8]; R],
        b: &[&[i8]; C],
        k: usize,
    ) -> [[i32; C]; R] {
        let mut out = [[0i32; C]; R];
        if R * C != 16 || a.iter().chain(b.iter()).any(|x| x.len() < k) {
            return out;
        }
        let mut lanes = [0i32; 16];
        // SAFETY: the `avx512f`, `avx512bw` and `avx512vnni` target features
        // are enabled on this function (its callers prove them), so every
        // intrinsic is supported. Every row holds at least `k` bytes (checked
        // above); full loads read bytes `p .. p + 64` with `p + 64 <= k`, the
        // masked load reads (and may fault on) only the `k - p < 64` bytes
        // its mask selects, all in bounds; unaligned loads and the store to
        // the 64-byte `lanes` array have no alignment requirement.
        unsafe {
            let flip = _mm512_set1_epi8(-128);
            let mut acc = [_mm512_setzero_si512(); 16];
            let mut p = 0;
            while p + 64 <= k {
                let av: [__m512i; R] = core::array::from_fn(|r| {
                    _mm512_xor_si512(_mm512_loadu_si512(a[r].as_ptr().add(p).cast()), flip)
                });
                for c in 0..C {
                    let bv = _mm512_loadu_si512(b[c].as_ptr().add(p).cast());
                    for r in 0..R {
                        acc[r * C + c] = _mm512_dpbusd_epi32(acc[r * C + c], av[r], bv);
                    }
                }
                p += 64;
            }
            if p < k {
                let mask = u64::MAX >> (64 - (k - p));
                // Masked-off bytes load as 0: `0 ^ 0x80` times a zero weight
                // byte adds nothing.
                let av: [__m512i; R] = core::array::from_fn(|r| {
                    _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, a[r].as_ptr().add(p)), flip)
                });
                for c in 0..C {
                    let bv = _mm512_maskz_loadu_epi8(mask, b[c].as_ptr().add(p));
                    for r in 0..R {
                        acc[r * C + c] = _mm512_dpbusd_epi32(acc[r * C + c], av[r], bv);
                    }
                }
            }
            _mm512_storeu_si512(lanes.as_mut_ptr().cast(), reduce16(&acc));
        }
        // reduce16 puts the sum of accumulator s in lane 4 * (s % 4) + s / 4.
        for (r, out_r) in out.iter_mut().enumerate() {
            for (c, o) in out_r.iter_mut().enumerate() {
                let s = r * C + c;
                *o = lanes.get(4 * (s % 4) + s / 4).copied().unwrap_or(0);
            }
        }
        out
    }

    /// Horizontal sums of 16 vectors at once: lane `4 * (s % 4) + s / 4` of
    /// the result is the (wrapping) sum of the 16 lanes of `v[s]`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    fn reduce16(v: &[__m512i; 16]) -> __m512i {
        {
            // Level 1: pair (x, y) -> 128-bit quarters [x0+x2, x1+x3, y0+y2, y1+y3].
            let l1: [__m512i; 8] = core::array::from_fn(|i| {
                let (x, y) = (v[2 * i], v[2 * i + 1]);
                _mm512_add_epi32(
                    _mm512_shuffle_i32x4::<0x44>(x, y),
                    _mm512_shuffle_i32x4::<0xEE>(x, y),
                )
            });
            // Level 2: quarter q of l2[i] holds 4 partial sums of v[4i + q].
            let l2: [__m512i; 4] = core::array::from_fn(|i| {
                let (s, t) = (l1[2 * i], l1[2 * i + 1]);
                _mm512_add_epi32(
                    _mm512_shuffle_i32x4::<0x88>(s, t),
                    _mm512_shuffle_i32x4::<0xDD>(s, t),
                )
            });
            // Level 3: quarter q of l3[i] = [2 partials of v[8i + q],
            // 2 partials of v[8i + 4 + q]].
            let l3: [__m512i; 2] = core::array::from_fn(|i| {
                let (u, w) = (l2[2 * i], l2[2 * i + 1]);
                _mm512_add_epi32(_mm512_unpacklo_epi64(u, w), _mm512_unpackhi_epi64(u, w))
            });
            // Level 4: quarter q = [v[q], v[4 + q], v[8 + q], v[12 + q]].
            let (x, y) = (_mm512_castsi512_ps(l3[0]), _mm512_castsi512_ps(l3[1]));
            _mm512_add_epi32(
                _mm512_castps_si512(_mm512_shuffle_ps::<0x88>(x, y)),
                _mm512_castps_si512(_mm512_shuffle_ps::<0xDD>(x, y)),
            )
        }
    }
}

// ---------------------------------------------------------------------------
// Gather, pools, (de)quantization.

/// Builds the int8 patch matrix of one output row, like
/// [`super::gather::gather_patches`]: `patch[wo][t * c + ch]` =
/// `src[idx[t * out_w + wo] * c + ch]`, or `fill` (the input zero point, real
/// 0) where the index is [`OUTSIDE`]. `src` is `[pixels][c]`, `idx` is
/// `[taps][out_w]`, `patch` is `[out_w][taps * c]`. Inconsistent lengths or an
/// index past `src` are [`Error::BadGraph`].
pub fn gather_patches_i8(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let (width, c_nz) = super::gather::patch_widths(taps, c)?;
    if Some(patch.len()) != out_w.checked_mul(width.get()) {
        return Err(Error::BadGraph);
    }
    for (wo, dst_row) in rows_mut(patch, width).enumerate() {
        for (t, dst) in rows_mut(dst_row, c_nz).enumerate() {
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                dst.fill(fill);
            } else {
                dst.copy_from_slice(pixel(src, index, c)?);
            }
        }
    }
    Ok(())
}

/// The `c` channels of pixel `index`, or [`Error::BadGraph`].
#[inline(always)]
fn pixel(src: &[i8], index: u32, c: usize) -> Result<&[i8]> {
    let start = (index as usize).checked_mul(c).ok_or(Error::BadGraph)?;
    let end = start.checked_add(c).ok_or(Error::BadGraph)?;
    src.get(start..end).ok_or(Error::BadGraph)
}

/// One output row of a plain int8 max-pool, same contract as
/// [`super::pool::max_pool_row`]: `idx` `[taps][out_w]`, `src` `[pixels][c]`,
/// `out` `[out_w][c]`; padding taps are skipped (an output whose taps are all
/// padding is -128). Max-pooling commutes with the (monotone) quantization,
/// so input and output share scale and zero point.
pub fn max_pool_row_i8(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    out: &mut [i8],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    if Some(out.len()) != out_w.checked_mul(c) {
        return Err(Error::BadGraph);
    }
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(i8::MIN);
        for t in 0..taps {
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                continue;
            }
            let px = pixel(src, index, c)?;
            dst.iter_mut().zip(px).for_each(|(o, &x)| *o = (*o).max(x));
        }
    }
    Ok(())
}

/// A bilinear weight in Q15: `floor(w * 2^15 + 1/2)` (nearest, ties up),
/// clamped to `-2^15 ..= 2^15`; NaN gives 0. `w * 2^15` and the `+ 1/2` are
/// exact in `f32` for `|w| <= 128`, so this is identical on every target.
#[inline]
pub fn q15_weight(w: f32) -> i32 {
    let x = libm::floorf(w * 32768.0 + 0.5);
    // `as` saturates and maps NaN to 0.
    (x as i32).clamp(-32768, 32768)
}

/// One output row of the spherical bilinear max-pool on int8, with the same
/// scale and zero point in and out (`taps_row` and shapes as in
/// [`super::pool::bilinear_max_pool_row`]).
///
/// Each tap's weights are converted to Q15 by [`q15_weight`]; the tap value is
/// `clamp(z + floor((sum_n w_n * (q_n - z) + 2^14) / 2^15), -128, 127)`
/// (nearest, ties toward plus infinity), where [`OUTSIDE`] neighbours
/// contribute 0 (real zero); the output is the max over the taps. `zero_point`
/// must be in `-128 ..= 127`; bad lengths or indices are
/// [`Error::BadGraph`].
pub fn bilinear_max_pool_row_i8(
    src: &[i8],
    c: usize,
    zero_point: i32,
    taps_row: &[BilinearTap],
    taps: usize,
    out: &mut [i8],
) -> Result<()> {
    if taps == 0
        || c == 0
        || !taps_row.len().is_multiple_of(taps)
        || !(-128..=127).contains(&zero_point)
    {
        return Err(Error::BadGraph);
    }
    let out_w = taps_row.len() / taps;
    if Some(out.len()) != out_w.checked_mul(c) {
        return Err(Error::BadGraph);
    }
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(i8::MIN);
        for t in 0..taps {
            let tap = taps_row.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            let mut corner: [&[i8]; 4] = [&[]; 4];
            let mut weight = [0i32; 4];
            for (nb, (cn, wq)) in corner.iter_mut().zip(weight.iter_mut()).enumerate() {
                if tap.idx[nb] != OUTSIDE {
                    *cn = pixel(src, tap.idx[nb], c)?;
                    *wq = q15_weight(tap.weight[nb]);
                }
            }
            for (ch, o) in dst.iter_mut().enumerate() {
                let mut s = 0i32;
                for (cn, &wq) in corner.iter().zip(&weight) {
                    if let Some(&q) = cn.get(ch) {
                        // |wq| <= 2^15, |q - z| <= 255: |s| < 2^26.
                        s += wq * (i32::from(q) - zero_point);
                    }
                }
                let v = (zero_point + ((s + (1 << 14)) >> 15)).clamp(-128, 127) as i8;
                *o = (*o).max(v);
            }
        }
    }
    Ok(())
}

/// Quantizes `out[i] = clamp(round(x[i] / scale) + zero_point, -128, 127)`
/// as TFLite does (`f32` division, `round` half away from zero); NaN maps to
/// `zero_point`, infinities saturate. `scale` must be finite and positive and
/// `zero_point` in `-128 ..= 127`; lengths must match, else
/// [`Error::BadGraph`].
pub fn quantize(x: &[f32], scale: f32, zero_point: i32, out: &mut [i8]) -> Result<()> {
    if x.len() != out.len()
        || !(scale.is_finite() && scale > 0.0)
        || !(-128..=127).contains(&zero_point)
    {
        return Err(Error::BadGraph);
    }
    for (o, &v) in out.iter_mut().zip(x) {
        let q = round_half_away(v / scale).saturating_add(zero_point);
        *o = q.clamp(-128, 127) as i8;
    }
    Ok(())
}

/// `libm::roundf(y) as i32` (half away from zero, saturating, NaN to 0)
/// without a call, so that loops over it vectorise: `as` truncates toward
/// zero, the remainder `y - t` is exact, and a remainder of at least one half
/// moves one step away from zero.
pub(crate) fn round_half_away(y: f32) -> i32 {
    let t = y as i32;
    let frac = y - t as f32;
    t.saturating_add(i32::from(frac >= 0.5) - i32::from(frac <= -0.5))
}

/// Dequantizes `out[i] = scale * (q[i] - zero_point)` (one `f32` rounding).
/// Lengths must match, else [`Error::BadGraph`].
pub fn dequantize(q: &[i8], scale: f32, zero_point: i32, out: &mut [f32]) -> Result<()> {
    if q.len() != out.len() {
        return Err(Error::BadGraph);
    }
    for (o, &v) in out.iter_mut().zip(q) {
        *o = scale * (i32::from(v).wrapping_sub(zero_point)) as f32;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::isa::per_isa;
    use std::vec;
    use std::vec::Vec;

    use crate::kernels::test_rng::Rng;

    const fn rq(multiplier: i32, shift: i32) -> Requant {
        Requant { multiplier, shift }
    }

    /// Exact models: SRDHM = round(a * b / 2^31) ties up (i128), RDBP =
    /// round(x / 2^e) ties away from zero.
    fn srdhm_model(a: i32, b: i32) -> i32 {
        if a == i32::MIN && b == i32::MIN {
            return i32::MAX;
        }
        let p = i128::from(a) * i128::from(b);
        ((p + (1i128 << 30)).div_euclid(1i128 << 31)) as i32
    }
    fn rdbp_model(x: i32, e: i32) -> i32 {
        let d = 1i128 << e;
        let x = i128::from(x);
        let q = (2 * x.abs() + d).div_euclid(2 * d);
        (if x < 0 { -q } else { q }) as i32
    }

    #[test]
    fn int8_fixed_point_known_values() {
        let f = saturating_rounding_doubling_high_mul;
        assert_eq!(f(i32::MIN, i32::MIN), i32::MAX);
        assert_eq!(f(i32::MIN, i32::MAX), -i32::MAX);
        assert_eq!(f(i32::MAX, i32::MAX), 2_147_483_646);
        assert_eq!(f(1 << 30, 1 << 30), 1 << 29);
        assert_eq!(f(1, 1 << 30), 1); // +0.5 -> 1
        assert_eq!(f(-1, 1 << 30), 0); // -0.5 -> 0 (ties up)
        assert_eq!(f(-3, 1 << 30), -1); // -1.5 -> -1
        assert_eq!(f(3, 1 << 30), 2); // 1.5 -> 2
        assert_eq!(f(-5, 1 << 30), -2);
        assert_eq!(f(0, i32::MIN), 0);
        assert_eq!(f(i32::MIN, 1 << 30), -(1 << 30));
        assert_eq!(f(1000, 1_518_500_250), 707); // 1000 / sqrt(2)

        let g = rounding_divide_by_pot;
        assert_eq!(g(5, 1), 3);
        assert_eq!(g(-5, 1), -3);
        assert_eq!(g(-4, 1), -2);
        assert_eq!(g(-6, 2), -2); // -1.5
        assert_eq!(g(-5, 2), -1); // -1.25
        assert_eq!(g(7, 2), 2);
        assert_eq!(g(-7, 2), -2);
        assert_eq!(g(6, 2), 2); // 1.5
        assert_eq!(g(12345, 0), 12345);
        assert_eq!(g(i32::MIN, 31), -1);
        assert_eq!(g(i32::MAX, 31), 1);
        assert_eq!(g(1 << 30, 31), 1);
        assert_eq!(g(-(1 << 30), 31), -1);
        assert_eq!(g((1 << 30) - 1, 31), 0);
        assert_eq!(g(-(1 << 30) + 1, 31), 0);
        assert_eq!(g(i32::MIN, 0), i32::MIN);
        // Out-of-range exponents are clamped.
        assert_eq!(g(5, -3), 5);
        assert_eq!(g(i32::MAX, 40), 1);

        let h = multiply_by_quantized_multiplier;
        assert_eq!(h(3, rq(1 << 30, 0)), 2); // 1.5 -> 2
        assert_eq!(h(-3, rq(1 << 30, 0)), -1); // SRDHM ties up
        assert_eq!(h(10, rq(1 << 30, -1)), 3); // 2.5 -> 3
        assert_eq!(h(-10, rq(1 << 30, -1)), -3);
        assert_eq!(h(100, rq(1 << 30, -1)), 25);
        assert_eq!(h(1, rq(1 << 30, 30)), 1 << 29);
        assert_eq!(h(2, rq(1 << 30, 30)), -(1 << 30)); // wrapping left shift
        assert_eq!(h(1, rq(1 << 30, -31)), 0);
        assert_eq!(h(i32::MAX, rq(i32::MAX, -31)), 1);
        assert_eq!(h(i32::MIN, rq(1 << 30, -31)), -1);
        assert_eq!(h(i32::MIN, rq(i32::MIN, 0)), i32::MAX);
        assert_eq!(h(7, rq(1 << 30, 1)), 7);
        assert_eq!(h(1 << 20, rq(1_518_500_250, -10)), 724); // 2^20 / sqrt2 / 2^10
        assert_eq!(h(5, rq(0, 3)), 0);
        // Clamped shifts.
        assert_eq!(h(1, rq(1 << 30, 99)), h(1, rq(1 << 30, 30)));
        assert_eq!(h(i32::MAX, rq(i32::MAX, -99)), 1);
    }

    #[test]
    fn int8_fast_requant_equals_tflite_form() {
        let mut rng = Rng(0x1357_9bdf);
        for i in 0..300_000u32 {
            let x = match i % 5 {
                0 => rng.next() as i32,
                1 => [i32::MIN, i32::MAX, 0, -1, 1][(i / 5 % 5) as usize],
                _ => rng.next() as i32 >> (rng.next() % 32),
            };
            let r = rq(
                match i % 7 {
                    0 => 0,
                    1 => i32::MAX,
                    _ => rng.range(1 << 30, i32::MAX),
                },
                rng.range(-31, 30),
            );
            let z = rng.range(-128, 127);
            assert_eq!(
                requant_fast(x, r, z, -128, 127),
                requant_one(x, r, z, -128, 127),
                "{x} {r:?} {z}"
            );
        }
    }

    #[test]
    fn int8_fixed_point_matches_exact_models() {
        let mut rng = Rng(0xdead_beef);
        let specials = [
            0,
            1,
            -1,
            2,
            -2,
            i32::MIN,
            i32::MIN + 1,
            i32::MAX,
            i32::MAX - 1,
            1 << 30,
            -(1 << 30),
        ];
        for i in 0..200_000u32 {
            let pick = |rng: &mut Rng| {
                if rng.next().is_multiple_of(4) {
                    specials[(rng.next() % specials.len() as u32) as usize]
                } else {
                    rng.next() as i32 >> (rng.next() % 32)
                }
            };
            let (a, b) = (pick(&mut rng), pick(&mut rng));
            assert_eq!(
                saturating_rounding_doubling_high_mul(a, b),
                srdhm_model(a, b),
                "{a} {b}"
            );
            let e = (i % 32) as i32;
            assert_eq!(rounding_divide_by_pot(a, e), rdbp_model(a, e), "{a} {e}");
            let shift = (i % 62) as i32 - 31;
            let r = rq(rng.range(1 << 30, i32::MAX), shift);
            let x = if shift > 0 { a >> shift } else { a };
            let want = rdbp_model(
                srdhm_model(x << shift.max(0), r.multiplier),
                (-shift).max(0),
            );
            assert_eq!(multiply_by_quantized_multiplier(x, r), want, "{x} {r:?}");
        }
    }

    /// Random stage (requants, biases, zero points, clamps) and residual for
    /// `m x n`, then `gemm_i8` vs the reference and `gemm_i8_i32` vs its
    /// reference: identical results.
    fn check_case(kernels: Kernels, m: usize, k: usize, n: usize, rng: &mut Rng) {
        let a = rng.i8s(m * k);
        let mut b = rng.i8s(n * k);
        if rng.next().is_multiple_of(2) {
            // Symmetric weights as the scheme produces.
            b.iter_mut().for_each(|w| *w = (*w).max(-127));
        }
        let bias: Vec<i32> = (0..n)
            .map(|_| match rng.next() % 4 {
                0 => 0,
                1 => rng.next() as i32,
                _ => rng.range(-1 << 20, 1 << 20),
            })
            .collect();
        // Real-ish multipliers around 1 / (sqrt(k) * 128) plus extremes.
        let requant: Vec<Requant> = (0..n)
            .map(|_| {
                let shift = match rng.next() % 8 {
                    0 => rng.range(-31, 30),
                    1 => 0,
                    _ => rng.range(-14, -4),
                };
                let mult = if rng.next().is_multiple_of(16) {
                    0
                } else {
                    rng.range(1 << 30, i32::MAX)
                };
                rq(mult, shift)
            })
            .collect();
        let mut i32_out = vec![0x5a5a_5a5ai32; m * n];
        let mut i32_ref = vec![0x1234_5678i32; m * n];
        gemm_i8_i32(kernels, m, k, n, &a, &b, &bias, &mut i32_out).unwrap();
        gemm_i8_i32_reference(m, k, n, &a, &b, &bias, &mut i32_ref).unwrap();
        assert_eq!(i32_out, i32_ref, "i32 m={m} k={k} n={n}");
        let res_values = rng.i8s(m * n);
        for round in 0..3 {
            let zero_point = rng.range(-128, 127);
            let (min, max) = match round {
                0 => (i8::MIN, i8::MAX),
                1 => (zero_point as i8, i8::MAX),
                _ => {
                    let x = rng.range(-128, 127) as i8;
                    let y = rng.range(-128, 127) as i8;
                    (x.min(y), x.max(y))
                }
            };
            let stage = OutputStage {
                bias: &bias,
                requant: &requant,
                zero_point,
                min,
                max,
            };
            for with_res in [false, true] {
                let residual = with_res.then(|| Residual {
                    values: &res_values,
                    zero_point: rng.range(-128, 127),
                    requant: rq(
                        rng.range(1 << 30, i32::MAX),
                        if round == 2 {
                            rng.range(-31, 30)
                        } else {
                            rng.range(-2, 1)
                        },
                    ),
                });
                let mut c = vec![0x55i8; m * n];
                let mut r = vec![-0x33i8; m * n];
                gemm_i8(kernels, m, k, n, &a, &b, &stage, residual, &mut c).unwrap();
                gemm_i8_reference(m, k, n, &a, &b, &stage, residual, &mut r).unwrap();
                assert_eq!(c, r, "i8 m={m} k={k} n={n} round={round} res={with_res}");
            }
        }
    }

    per_isa! {
    fn int8_gemm_matches_reference_exactly(kernels) {
        let mut rng = Rng(0x9e37_79b9);
        let shapes: &[(usize, usize, usize)] = &[
            (1, 1, 1),
            (3, 5, 7),
            (17, 33, 65),
            (1, 5000, 3),
            (1, 4608, 17),
            (2, 3, 4),
            (4, 64, 16),
            (5, 63, 17),
            (8, 65, 33),
            (7, 127, 129),
            (13, 147, 64),
            (9, 576, 20),
            (6, 1151, 5),
            (33, 200, 130),
            (300, 27, 24),
            (40, 3, 1),
            (4, 1, 300),
            (3, 4608, 150),
            (0, 3, 4),
            (3, 0, 4),
            (3, 4, 0),
            (0, 0, 0),
        ];
        for &(m, k, n) in shapes {
            check_case(kernels, m, k, n, &mut rng);
        }
        for _ in 0..150 {
            let m = rng.range(1, 24) as usize;
            let k = rng.range(1, 300) as usize;
            let n = rng.range(1, 40) as usize;
            check_case(kernels, m, k, n, &mut rng);
        }
    }
    }

    per_isa! {
    fn int8_gemm_extreme_values_wrap_identically(kernels) {
        // All -128: the largest products; k large enough to overflow i32.
        for &(m, k, n, x) in &[
            (5usize, 4096usize, 6usize, -128i8),
            (4, 140_000, 4, -128),
            (3, 99, 5, 127),
        ] {
            let a = vec![x; m * k];
            let b = vec![x; n * k];
            let bias = vec![i32::MAX; n];
            let mut c = vec![0; m * n];
            let mut r = vec![1; m * n];
            gemm_i8_i32(kernels, m, k, n, &a, &b, &bias, &mut c).unwrap();
            gemm_i8_i32_reference(m, k, n, &a, &b, &bias, &mut r).unwrap();
            assert_eq!(c, r);
            let want = ((k as i64 * i64::from(x) * i64::from(x) + i64::from(i32::MAX)) as u64
                as u32) as i32;
            assert!(c.iter().all(|&v| v == want));
        }
    }
    }

    per_isa! {
    fn int8_gemm_output_stage_by_hand(kernels) {
        // 1 x 2 x 2: acc = [bias0 + 1*2 + 3*4, bias1 + 1*-1 + 3*-2]
        let a = [1i8, 3];
        let b = [2i8, 4, -1, -2];
        let bias = [6i32, -3];
        let requant = [rq(1 << 30, 0), rq(1 << 30, -1)]; // x 0.5, x 0.25
        let stage = OutputStage {
            bias: &bias,
            requant: &requant,
            zero_point: 10,
            min: -128,
            max: 127,
        };
        let mut c = [0i8; 2];
        gemm_i8(kernels, 1, 2, 2, &a, &b, &stage, None, &mut c).unwrap();
        // 20 * 0.5 = 10 -> 20; -10 * 0.25 = -2.5 -> -3 -> 7.
        assert_eq!(c, [20, 7]);
        let relu = OutputStage { min: 10, ..stage };
        gemm_i8(kernels, 1, 2, 2, &a, &b, &relu, None, &mut c).unwrap();
        assert_eq!(c, [20, 10]);
        // Saturation at both ends.
        let big = [rq(i32::MAX, 10), rq(i32::MAX, 10)];
        let sat = OutputStage {
            requant: &big,
            ..stage
        };
        gemm_i8(kernels, 1, 2, 2, &a, &b, &sat, None, &mut c).unwrap();
        assert_eq!(c, [127, -128]);
        // Residual: 20 * 0.5 + (res - 3) * 0.5 = 10 + 2.5 -> 12.5 -> 13 (+10).
        let res_v = [8i8, -128];
        let res = Residual {
            values: &res_v,
            zero_point: 3,
            requant: rq(1 << 30, 0),
        };
        gemm_i8(kernels, 1, 2, 2, &a, &b, &stage, Some(res), &mut c).unwrap();
        // Second: -10 * 0.25 + (-131) * 0.5 = -68 -> -58.
        assert_eq!(c, [23, -58]);
    }
    }

    #[test]
    fn int8_gemm_rejects_bad_arguments() {
        let a = [1i8; 12];
        let b = [1i8; 20];
        let bias = [0i32; 5];
        let requant = [rq(1 << 30, -3); 5];
        let res_v = [0i8; 15];
        let stage = OutputStage {
            bias: &bias,
            requant: &requant,
            zero_point: 0,
            min: -128,
            max: 127,
        };
        let res = Residual {
            values: &res_v,
            zero_point: 0,
            requant: rq(1 << 30, 0),
        };
        let mut c = [0i8; 15];
        let mut c32 = [0i32; 15];
        let bad = Err(Error::BadGraph);
        type F = fn(
            usize,
            usize,
            usize,
            &[i8],
            &[i8],
            &OutputStage<'_>,
            Option<Residual<'_>>,
            &mut [i8],
        ) -> Result<()>;
        type G = fn(usize, usize, usize, &[i8], &[i8], &[i32], &mut [i32]) -> Result<()>;
        let fast: F = |m, k, n, a, b, s, r, c| gemm_i8(Kernels::detect(), m, k, n, a, b, s, r, c);
        for f in [fast, gemm_i8_reference as F] {
            assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(res), &mut c), Ok(()));
            assert_eq!(f(3, 4, 5, &a[..11], &b, &stage, None, &mut c), bad);
            assert_eq!(f(3, 4, 5, &a, &b[..19], &stage, None, &mut c), bad);
            assert_eq!(f(3, 4, 5, &a, &b, &stage, None, &mut c[..14]), bad);
            assert_eq!(f(4, 3, 5, &a, &b, &stage, None, &mut c), bad);
            let s = OutputStage {
                bias: &bias[..4],
                ..stage
            };
            assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
            let s = OutputStage {
                requant: &requant[..4],
                ..stage
            };
            assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
            let s = OutputStage {
                zero_point: 128,
                ..stage
            };
            assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
            let s = OutputStage {
                min: 5,
                max: 4,
                ..stage
            };
            assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
            let bad_rq = [rq(1 << 30, 31); 5];
            let s = OutputStage {
                requant: &bad_rq,
                ..stage
            };
            assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
            let neg_rq = [rq(-1, 0); 5];
            let s = OutputStage {
                requant: &neg_rq,
                ..stage
            };
            assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
            let r = Residual {
                values: &res_v[..14],
                ..res
            };
            assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(r), &mut c), bad);
            let r = Residual {
                zero_point: -129,
                ..res
            };
            assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(r), &mut c), bad);
            let r = Residual {
                requant: rq(1 << 30, -32),
                ..res
            };
            assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(r), &mut c), bad);
            // Overflowing products.
            assert_eq!(f(usize::MAX, 2, 5, &a, &b, &stage, None, &mut c), bad);
            assert_eq!(f(1, usize::MAX, 5, &a, &b, &stage, None, &mut c), bad);
            assert_eq!(
                f(usize::MAX / 2 + 1, 0, 5, &[], &[], &stage, None, &mut []),
                bad
            );
        }
        let fast: G =
            |m, k, n, a, b, bias, c| gemm_i8_i32(Kernels::detect(), m, k, n, a, b, bias, c);
        for g in [fast, gemm_i8_i32_reference as G] {
            assert_eq!(g(3, 4, 5, &a, &b, &bias, &mut c32), Ok(()));
            assert_eq!(g(3, 4, 5, &a, &b, &bias[..4], &mut c32), bad);
            assert_eq!(g(3, 4, 5, &a[..11], &b, &bias, &mut c32), bad);
            assert_eq!(g(3, 4, 5, &a, &b, &bias, &mut c32[..14]), bad);
            assert_eq!(g(usize::MAX, 2, 5, &a, &b, &bias, &mut c32), bad);
            assert_eq!(g(2, usize::MAX, 5, &a, &b, &bias, &mut c32), bad);
            assert_eq!(g(usize::MAX / 2 + 1, 0, 5, &[], &[], &bias, &mut []), bad);
            assert_eq!(g(0, 0, 0, &[], &[], &[], &mut []), Ok(()));
        }
    }

    per_isa! {
    fn int8_gemm_k_zero_is_bias_only(kernels) {
        let bias = [100i32, -7];
        let requant = [rq(1 << 30, 0); 2];
        let stage = OutputStage {
            bias: &bias,
            requant: &requant,
            zero_point: -5,
            min: -128,
            max: 127,
        };
        let mut c = [9i8; 4];
        gemm_i8(kernels, 2, 0, 2, &[], &[], &stage, None, &mut c).unwrap();
        assert_eq!(c, [45, -8, 45, -8]);
        let mut c32 = [0i32; 4];
        gemm_i8_i32(kernels, 2, 0, 2, &[], &[], &bias, &mut c32).unwrap();
        assert_eq!(c32, [100, -7, 100, -7]);
    }
    }

    #[test]
    fn int8_gather_fills_outside_with_zero_point() {
        let src = [1i8, 2, -128, 127]; // 2 pixels x 2 channels
        let idx = [1, OUTSIDE, 0, 1]; // 2 taps x 2 columns
        let mut patch = [9i8; 8];
        gather_patches_i8(&src, 2, &idx, 2, -3, &mut patch).unwrap();
        assert_eq!(patch, [-128, 127, 1, 2, -3, -3, -128, 127]);
        let bad = Err(Error::BadGraph);
        assert_eq!(
            gather_patches_i8(&src, 2, &[7, 0], 1, 0, &mut patch[..4]),
            bad
        );
        assert_eq!(gather_patches_i8(&src, 2, &idx, 2, 0, &mut patch[..7]), bad);
        assert_eq!(gather_patches_i8(&src, 2, &idx, 3, 0, &mut patch), bad);
        assert_eq!(gather_patches_i8(&src, 0, &idx, 2, 0, &mut patch), bad);
        assert_eq!(gather_patches_i8(&src, 2, &idx, 0, 0, &mut patch), bad);
        assert_eq!(
            gather_patches_i8(&src, usize::MAX, &idx, 2, 0, &mut patch),
            bad
        );
        assert_eq!(
            gather_patches_i8(&src, 2, &[u32::MAX - 1, 0], 1, 0, &mut patch[..4]),
            bad
        );
    }

    #[test]
    fn int8_max_pool_skips_padding() {
        let src = [-5i8, -7, 127, -128]; // 2 pixels x 2 channels
        let mut out = [0i8; 2];
        max_pool_row_i8(&src, 2, &[OUTSIDE, 0, 1], 3, &mut out).unwrap();
        assert_eq!(out, [127, -7]);
        max_pool_row_i8(&src, 2, &[OUTSIDE, OUTSIDE], 2, &mut out).unwrap();
        assert_eq!(out, [-128, -128]);
        let bad = Err(Error::BadGraph);
        assert_eq!(max_pool_row_i8(&src, 2, &[2], 1, &mut out), bad);
        assert_eq!(max_pool_row_i8(&src, 2, &[0, 1], 1, &mut out), bad);
        assert_eq!(max_pool_row_i8(&src, 2, &[0, 1, 0], 2, &mut out), bad);
        assert_eq!(max_pool_row_i8(&src, 0, &[0], 1, &mut []), bad);
    }

    #[test]
    fn int8_bilinear_pool_rounds_and_saturates() {
        let tap = |idx: [u32; 4], weight: [f32; 4]| BilinearTap { idx, weight };
        // Real values (z = -10): 12 and 14 -> 0.25 * (12 + 14) = 6.5 -> 7.
        let src = [2i8, 4, 127, -128];
        let mut out = [0i8];
        let t = tap([0, 1, OUTSIDE, OUTSIDE], [0.25; 4]);
        bilinear_max_pool_row_i8(&src, 1, -10, &[t], 1, &mut out).unwrap();
        assert_eq!(out, [-3]);
        // All outside: real zero.
        let t0 = tap([OUTSIDE; 4], [0.25; 4]);
        bilinear_max_pool_row_i8(&src, 1, -10, &[t0], 1, &mut out).unwrap();
        assert_eq!(out, [-10]);
        // Max over taps: the outside tap (real 0) beats a negative one.
        let neg = tap([3, 3, 3, 3], [0.25; 4]);
        bilinear_max_pool_row_i8(&src, 1, -10, &[neg, t0], 2, &mut out).unwrap();
        assert_eq!(out, [-10]);
        // Saturation: weights summing above 1 on 127 with z = -128.
        let hot = tap([2, 2, 2, 2], [0.5; 4]);
        bilinear_max_pool_row_i8(&src, 1, -128, &[hot], 1, &mut out).unwrap();
        assert_eq!(out, [127]);
        let cold = tap([3, 3, 3, 3], [0.5; 4]);
        bilinear_max_pool_row_i8(&src, 1, 127, &[cold], 1, &mut out).unwrap();
        assert_eq!(out, [-128]);
        // Ties round up: real -1 * 0.5 = -0.5 -> 0.
        let half = tap([0, OUTSIDE, OUTSIDE, OUTSIDE], [0.5, 0.0, 0.0, 0.0]);
        bilinear_max_pool_row_i8(&[-1], 1, 0, &[half], 1, &mut out).unwrap();
        assert_eq!(out, [0]);
        // Close to the float pool on random data.
        let mut rng = Rng(77);
        let c = 8;
        let px = rng.i8s(6 * c);
        let taps: Vec<BilinearTap> = (0..9 * 5)
            .map(|_| {
                let wx = (rng.next() % 1000) as f32 / 1000.0;
                let wy = (rng.next() % 1000) as f32 / 1000.0;
                let mut idx = [0u32; 4];
                for i in &mut idx {
                    *i = if rng.next().is_multiple_of(5) {
                        OUTSIDE
                    } else {
                        rng.next() % 6
                    };
                }
                let mut w = [
                    (1.0 - wx) * (1.0 - wy),
                    wx * (1.0 - wy),
                    (1.0 - wx) * wy,
                    wx * wy,
                ];
                for (wi, ii) in w.iter_mut().zip(&idx) {
                    if *ii == OUTSIDE {
                        *wi = 0.0;
                    }
                }
                tap(idx, w)
            })
            .collect();
        let (s, z) = (0.05f32, 3);
        let mut q_out = vec![0i8; 5 * c];
        bilinear_max_pool_row_i8(&px, c, z, &taps, 9, &mut q_out).unwrap();
        let mut real = vec![0.0f32; 6 * c];
        dequantize(&px, s, z, &mut real).unwrap();
        let mut f_out = vec![0.0f32; 5 * c];
        crate::kernels::pool::bilinear_max_pool_row(&real, c, &taps, 9, &mut f_out).unwrap();
        for (q, f) in q_out.iter().zip(&f_out) {
            let want = (f / s).round() as i32 + z;
            assert!(
                (i32::from(*q) - want.clamp(-128, 127)).abs() <= 1,
                "{q} {f}"
            );
        }
        let bad = Err(Error::BadGraph);
        assert_eq!(
            bilinear_max_pool_row_i8(&src, 1, -10, &[t], 2, &mut out),
            bad
        );
        assert_eq!(
            bilinear_max_pool_row_i8(&src, 1, 200, &[t], 1, &mut out),
            bad
        );
        assert_eq!(bilinear_max_pool_row_i8(&src, 2, 0, &[t], 1, &mut out), bad);
        let far = tap([4, 0, 0, 0], [0.25; 4]);
        assert_eq!(
            bilinear_max_pool_row_i8(&src, 1, 0, &[far], 1, &mut out),
            bad
        );
        assert_eq!(bilinear_max_pool_row_i8(&src, 0, 0, &[t], 1, &mut []), bad);
    }

    #[test]
    fn int8_q15_weights() {
        assert_eq!(q15_weight(0.0), 0);
        assert_eq!(q15_weight(1.0), 32768);
        assert_eq!(q15_weight(0.5), 16384);
        assert_eq!(q15_weight(1.5 / 32768.0), 2); // tie up
        assert_eq!(q15_weight(-1.5 / 32768.0), -1); // tie up
        assert_eq!(q15_weight(f32::NAN), 0);
        assert_eq!(q15_weight(f32::INFINITY), 32768);
        assert_eq!(q15_weight(-1e30), -32768);
    }

    #[test]
    fn int8_quantize_round_trip_and_saturation() {
        let x = [
            0.0f32,
            0.25,
            -0.25,
            0.75,
            1e9,
            -1e9,
            f32::NAN,
            f32::INFINITY,
            12.7,
            -12.8,
            0.05,
        ];
        let mut q = [0i8; 11];
        quantize(&x, 0.5, -1, &mut q).unwrap();
        // 0.25 / 0.5 = 0.5 -> 1 (away from zero); -0.5 -> -1; 1.5 -> 2.
        assert_eq!(q, [-1, 0, -2, 1, 127, -128, -1, 127, 24, -27, -1]);
        quantize(&x, 0.1, 0, &mut q).unwrap();
        assert_eq!(&q[8..], &[127, -128, 1]);
        let mut back = [0.0f32; 11];
        dequantize(&q, 0.1, 0, &mut back).unwrap();
        assert_eq!(back[8], 0.1 * 127.0);
        assert_eq!(back[9], -0.1 * 128.0);
        let bad = Err(Error::BadGraph);
        assert_eq!(quantize(&x, 0.5, 0, &mut q[..10]), bad);
        assert_eq!(quantize(&x, 0.0, 0, &mut q), bad);
        assert_eq!(quantize(&x, -1.0, 0, &mut q), bad);
        assert_eq!(quantize(&x, f32::NAN, 0, &mut q), bad);
        assert_eq!(quantize(&x, f32::INFINITY, 0, &mut q), bad);
        assert_eq!(quantize(&x, 1.0, 128, &mut q), bad);
        assert_eq!(dequantize(&q, 0.1, 0, &mut back[..3]), bad);
        // Every code round-trips.
        let all: Vec<i8> = (-128..=127).collect();
        let mut f = vec![0.0f32; 256];
        dequantize(&all, 0.037, 5, &mut f).unwrap();
        let mut again = vec![0i8; 256];
        quantize(&f, 0.037, 5, &mut again).unwrap();
        let want: Vec<i8> = all
            .iter()
            .map(|&v| (i32::from(v)).clamp(-128, 127) as i8)
            .collect();
        assert_eq!(again, want);
    }

    #[test]
    fn round_half_away_equals_libm_roundf() {
        let mut seed = 0x1234_5678u32;
        let mut specials = [
            0.5f32,
            -0.5,
            1.5,
            -1.5,
            2.5,
            0.49999997,
            -0.49999997,
            8388607.5,
            2147483648.0,
            -2147483904.0,
            1e30,
            -1e30,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            0.0,
            -0.0,
        ]
        .to_vec();
        for _ in 0..200_000 {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            specials.push(f32::from_bits(seed));
        }
        for y in specials {
            assert_eq!(round_half_away(y), libm::roundf(y) as i32, "{y}");
        }
    }
}
