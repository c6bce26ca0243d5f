//! Requantization of int8 accumulators (TFLite / gemmlowp fixed point),
//! shared by the int8 GEMM's output stages: the per-channel [`Requant`],
//! the exact TFLite functions, their branch-free forms, the residual
//! epilogue and the SSE2 clamp.

#[cfg(target_arch = "x86_64")]
use crate::kernels::invariant;
#[cfg(target_arch = "x86_64")]
use core::arch::x86_64::{
    __m128i, __m512i, _mm512_add_epi32, _mm512_add_epi64, _mm512_and_si512,
    _mm512_cmpgt_epi32_mask, _mm512_cmplt_epi32_mask, _mm512_cvtepi32_epi8, _mm512_loadu_si512,
    _mm512_mask_sub_epi32, _mm512_max_epi32, _mm512_min_epi32, _mm512_mul_epi32,
    _mm512_permutex2var_epi32, _mm512_set1_epi32, _mm512_set1_epi64, _mm512_setr_epi32,
    _mm512_setzero_si512, _mm512_shuffle_epi32, _mm512_sllv_epi32, _mm512_srav_epi32,
    _mm512_srli_epi32, _mm512_srli_epi64, _mm512_storeu_si512, _mm512_sub_epi32, _mm_storeu_si128,
};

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
/// With a residual, [`crate::kernels::qgemm::gemm_i8`] computes, for `acc` as in [`OutputStage`]:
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
pub(crate) fn requant_one(acc: i32, r: Requant, zero_point: i32, min: i8, max: i8) -> i8 {
    let v = multiply_by_quantized_multiplier(acc, r).saturating_add(zero_point);
    v.max(i32::from(min)).min(i32::from(max)) as i8
}

/// The same as [`requant_one`] for a valid `r` (`multiplier >= 0`, `shift`
/// in `-31 ..= 30`) and a zero point in `-128 ..= 127`, in a branch-free
/// form that vectorises: with `multiplier != i32::MIN` SRDHM never saturates
/// and equals `floor((y * M + 2^30) / 2^31)`, and RoundingDivideByPOT by
/// `e > 0` equals `(h + 2^(e-1) - [h < 0]) >> e`.
// ARMv7E-M uses the DSP kernel's 32-bit stage instead.
#[cfg(not(panoloc_arm_dsp))]
#[inline(always)]
pub(crate) fn requant_fast(acc: i32, r: Requant, zero_point: i32, min: i8, max: i8) -> i8 {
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
// ARMv7E-M uses the DSP kernel's 32-bit stage instead.
#[cfg(not(panoloc_arm_dsp))]
#[inline(always)]
pub(crate) fn requant_row<const SSE2: bool>(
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
            invariant(out.get_mut(done..)).unwrap_or(&mut []),
            invariant(acc.get(done..)).unwrap_or(&[]),
            invariant(rq.get(done..)).unwrap_or(&[]),
        )
    } else {
        (out, acc, rq)
    };
    for ((o, &x), &r) in out.iter_mut().zip(acc).zip(rq) {
        *o = requant_fast(x, r, zero_point, min, max);
    }
}

/// [`requant_row`] with AVX-512: 16 outputs per step in 32-bit lanes (64
/// bits only for the products), bit-identical to [`requant_fast`] for valid
/// requantizations: SRDHM's `h` fits in `i32` (`|y * M| < 2^62`), the even
/// and odd lanes' products come from `vpmuldq`, the rounding shift is
/// `(h >> e) + [h & mask > (mask >> 1) + [h < 0]]` (gemmlowp's form of
/// `(h + half - neg) >> e`, without its overflow), and the zero point is
/// added after clamping to `[min - z, max - z]`, which cannot overflow.
///
/// # Safety
/// The CPU must support AVX-512 F and BW.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn requant_row_avx512(
    out: &mut [i8],
    acc: &[i32],
    rq: &[Requant],
    zero_point: i32,
    min: i8,
    max: i8,
) {
    let len = out.len().min(acc.len()).min(rq.len());
    let (out, acc, rq) = (
        invariant(out.get_mut(..len)).unwrap_or(&mut []),
        invariant(acc.get(..len)).unwrap_or(&[]),
        invariant(rq.get(..len)).unwrap_or(&[]),
    );
    let (o16, o_rest) = out.as_chunks_mut::<16>();
    let (a16, a_rest) = acc.as_chunks::<16>();
    let (r16, r_rest) = rq.as_chunks::<16>();
    let clamp = Avx512Clamp::new(zero_point, min, max);
    for ((o, a), r) in o16.iter_mut().zip(a16).zip(r16) {
        let c = Avx512Channels16::new(r);
        // SAFETY: unaligned 64-byte load from a `[i32; 16]`, 16-byte store
        // into a `[i8; 16]`.
        unsafe {
            let x = _mm512_loadu_si512(a.as_ptr().cast());
            _mm_storeu_si128(o.as_mut_ptr().cast(), c.requant(x, &clamp));
        }
    }
    for ((o, &x), &r) in o_rest.iter_mut().zip(a_rest).zip(r_rest) {
        *o = requant_fast(x, r, zero_point, min, max);
    }
}

/// The clamp and zero point of the AVX-512 output stage:
/// `clamp(q + z, min, max) = clamp(q, min - z, max - z) + z`.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx512Clamp {
    lo: __m512i,
    hi: __m512i,
    zero_point: __m512i,
}

#[cfg(target_arch = "x86_64")]
impl Avx512Clamp {
    #[inline(always)]
    fn new(zero_point: i32, min: i8, max: i8) -> Self {
        // SAFETY: broadcasts; only inlined into AVX-512 functions.
        unsafe {
            Self {
                lo: _mm512_set1_epi32(i32::from(min) - zero_point),
                hi: _mm512_set1_epi32(i32::from(max) - zero_point),
                zero_point: _mm512_set1_epi32(zero_point),
            }
        }
    }
}

/// The per-channel constants of the AVX-512 output stage for 16 channels,
/// derived from their [`Requant`]s: the multipliers (even lanes in place,
/// odd lanes moved down), the left and right shifts, the rounding mask and
/// its half.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx512Channels16 {
    m_even: __m512i,
    m_odd: __m512i,
    left: __m512i,
    right: __m512i,
    mask: __m512i,
    half: __m512i,
}

#[cfg(target_arch = "x86_64")]
impl Avx512Channels16 {
    /// The constants of 16 channels.
    #[inline(always)]
    fn new(r: &[Requant; 16]) -> Self {
        // SAFETY: 2 x 64-byte unaligned loads from a `[Requant; 16]`
        // (`repr(C)`: multiplier, shift); only inlined into AVX-512
        // functions.
        unsafe {
            let r0 = _mm512_loadu_si512(r.as_ptr().cast());
            let r1 = _mm512_loadu_si512(r.as_ptr().add(8).cast());
            let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
            let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
            let zero = _mm512_setzero_si512();
            let m = _mm512_permutex2var_epi32(r0, even, r1);
            let s = _mm512_permutex2var_epi32(r0, odd, r1);
            let right = _mm512_and_si512(
                _mm512_max_epi32(_mm512_sub_epi32(zero, s), zero),
                _mm512_set1_epi32(63),
            );
            let one = _mm512_set1_epi32(1);
            let mask = _mm512_sub_epi32(_mm512_sllv_epi32(one, right), one);
            Self {
                m_even: m,
                m_odd: _mm512_srli_epi64::<32>(m),
                left: _mm512_and_si512(_mm512_max_epi32(s, zero), _mm512_set1_epi32(31)),
                right,
                mask,
                half: _mm512_srli_epi32::<1>(mask),
            }
        }
    }

    /// 16 requantized outputs of the accumulators `x`, as bytes. Most
    /// steps avoid the shift unit (one port on x86): the odd lanes move
    /// down by a shuffle, `floor(p / 2^31)` is the high half of `p + p`,
    /// gathered from the even and odd products by one permute, and the
    /// `[h < 0]` of the threshold is a masked add.
    #[inline(always)]
    fn requant(&self, x: __m512i, clamp: &Avx512Clamp) -> __m128i {
        // SAFETY: register arithmetic; only inlined into AVX-512 functions.
        unsafe {
            let round = _mm512_set1_epi64(1 << 30);
            let minus_one = _mm512_set1_epi32(-1);
            // Lane 2i: the high half of the even product of pair i; lane
            // 2i + 1: the high half of its odd product.
            let high = _mm512_setr_epi32(1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31);
            let y = _mm512_sllv_epi32(x, self.left);
            let y_odd = _mm512_shuffle_epi32::<0xF5>(y);
            let p_even = _mm512_add_epi64(_mm512_mul_epi32(y, self.m_even), round);
            let p_odd = _mm512_add_epi64(_mm512_mul_epi32(y_odd, self.m_odd), round);
            let h = _mm512_permutex2var_epi32(
                _mm512_add_epi64(p_even, p_even),
                high,
                _mm512_add_epi64(p_odd, p_odd),
            );
            let negative = _mm512_cmplt_epi32_mask(h, _mm512_setzero_si512());
            let threshold = _mm512_mask_sub_epi32(self.half, negative, self.half, minus_one);
            let up = _mm512_cmpgt_epi32_mask(_mm512_and_si512(h, self.mask), threshold);
            let q = _mm512_srav_epi32(h, self.right);
            let q = _mm512_mask_sub_epi32(q, up, q, minus_one);
            let v = _mm512_add_epi32(
                _mm512_min_epi32(_mm512_max_epi32(q, clamp.lo), clamp.hi),
                clamp.zero_point,
            );
            _mm512_cvtepi32_epi8(v)
        }
    }
}

/// The AVX-512 output stage of one table of requantizations (one per
/// output channel), with the constants of a run of up to
/// [`AVX512_CHANNELS`] consecutive channels kept across calls: a GEMM whose
/// rows come to the output stage column block by column block derives each
/// block's constants once instead of once per row
/// ([`Avx512Channels::requant_row`]).
#[cfg(target_arch = "x86_64")]
pub(crate) struct Avx512Channels<'a> {
    /// The requantization of every output channel.
    requant: &'a [Requant],
    /// First channel held, `usize::MAX` when none.
    start: usize,
    /// Channels held (their groups of 16 in `words`).
    len: usize,
    /// `[m_even, m_odd, left, right, mask, half]` of each group of 16
    /// channels (3 KB).
    words: [[[i32; 16]; 6]; AVX512_CHANNELS / 16],
}

/// Most channels [`Avx512Channels`] keeps: the int8 GEMM's column block.
#[cfg(target_arch = "x86_64")]
pub(crate) const AVX512_CHANNELS: usize = 128;

#[cfg(target_arch = "x86_64")]
impl<'a> Avx512Channels<'a> {
    /// The output stage of `requant`, holding no constants yet.
    pub(crate) const fn new(requant: &'a [Requant]) -> Self {
        Self {
            requant,
            start: usize::MAX,
            len: 0,
            words: [[[0; 16]; 6]; AVX512_CHANNELS / 16],
        }
    }

    /// [`requant_row_avx512`] of channels `start .. start + acc.len()`,
    /// deriving their constants only if the previous call covered other
    /// channels (the last `len % 16` take [`requant_fast`]). Rows of more
    /// than [`AVX512_CHANNELS`] take [`requant_row_avx512`]; channels past
    /// the table give nothing.
    ///
    /// # Safety
    /// The CPU must support AVX-512 F and BW.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(crate) unsafe fn requant_row(
        &mut self,
        start: usize,
        out: &mut [i8],
        acc: &[i32],
        zero_point: i32,
        min: i8,
        max: i8,
    ) {
        let Some(rq) = self.requant.get(start..start.saturating_add(acc.len())) else {
            return;
        };
        let len = out.len().min(acc.len());
        if len > AVX512_CHANNELS {
            // SAFETY: this function's features.
            unsafe { requant_row_avx512(out, acc, rq, zero_point, min, max) };
            return;
        }
        let (out, acc) = (
            invariant(out.get_mut(..len)).unwrap_or(&mut []),
            invariant(acc.get(..len)).unwrap_or(&[]),
        );
        if self.start != start || self.len != len {
            let (r16, _) = rq.as_chunks::<16>();
            for (w, r) in self.words.iter_mut().zip(r16) {
                let c = Avx512Channels16::new(r);
                for (d, v) in w
                    .iter_mut()
                    .zip([c.m_even, c.m_odd, c.left, c.right, c.mask, c.half])
                {
                    // SAFETY: a 64-byte unaligned store into a `[i32; 16]`.
                    unsafe { _mm512_storeu_si512(d.as_mut_ptr().cast(), v) };
                }
            }
            (self.start, self.len) = (start, len);
        }
        let clamp = Avx512Clamp::new(zero_point, min, max);
        let (o16, o_rest) = out.as_chunks_mut::<16>();
        let (a16, a_rest) = acc.as_chunks::<16>();
        for ((o, a), w) in o16.iter_mut().zip(a16).zip(&self.words) {
            // SAFETY: unaligned 64-byte loads from `[i32; 16]`s, a 16-byte
            // store into a `[i8; 16]`.
            unsafe {
                let c = Avx512Channels16 {
                    m_even: _mm512_loadu_si512(w[0].as_ptr().cast()),
                    m_odd: _mm512_loadu_si512(w[1].as_ptr().cast()),
                    left: _mm512_loadu_si512(w[2].as_ptr().cast()),
                    right: _mm512_loadu_si512(w[3].as_ptr().cast()),
                    mask: _mm512_loadu_si512(w[4].as_ptr().cast()),
                    half: _mm512_loadu_si512(w[5].as_ptr().cast()),
                };
                let x = _mm512_loadu_si512(a.as_ptr().cast());
                _mm_storeu_si128(o.as_mut_ptr().cast(), c.requant(x, &clamp));
            }
        }
        let (_, r_rest) = rq.as_chunks::<16>();
        for ((o, &x), &r) in o_rest.iter_mut().zip(a_rest).zip(r_rest) {
            *o = requant_fast(x, r, zero_point, min, max);
        }
    }
}

/// [`requant_fast`] without the final clamp, as `i32`: `|h| < 2^31` and the
/// rounding shift does not increase it, so only the zero point can leave
/// the `i32` range, and saturating there does not change the clamped value.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn requant_unclamped(acc: i32, r: Requant, zero_point: i32) -> i32 {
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
pub(crate) fn clamp_rows_sse2(out: &mut [i8], min: i8, max: i8, f: impl Fn(usize) -> i32) -> usize {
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
pub(crate) fn scale_residual_term(p: i64, shift: i32) -> i64 {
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
pub(crate) fn requant_residual(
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
pub(crate) fn requant_residual_value(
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

/// [`requant_residual`] over a row, clamped with SSE2 packs when `SSE2`.
#[inline(always)]
pub(crate) fn requant_residual_row<const SSE2: bool>(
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
                invariant(acc.get(j)).copied().unwrap_or(0),
                rq.get(j).copied().unwrap_or(Requant {
                    multiplier: 0,
                    shift: 0,
                }),
                invariant(rv.get(j)).copied().unwrap_or(0),
            );
            let v = requant_residual_value(x, r, v, rz, rr, z);
            // Saturating to i32 does not change the i8 clamp.
            v.clamp(-(1 << 20), 1 << 20) as i32
        });
        (
            invariant(out.get_mut(done..)).unwrap_or(&mut []),
            invariant(acc.get(done..)).unwrap_or(&[]),
            invariant(rq.get(done..)).unwrap_or(&[]),
            invariant(rv.get(done..)).unwrap_or(&[]),
        )
    } else {
        (out, acc, rq, rv)
    };
    for (((o, &x), &r), &v) in out.iter_mut().zip(acc).zip(rq).zip(rv) {
        *o = requant_residual(x, r, v, rz, rr, stage);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::test_rng::Rng;

    pub(crate) const fn rq(multiplier: i32, shift: i32) -> Requant {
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

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx512_requant_row_equals_the_fast_form() {
        if !crate::Isa::Avx512.is_supported() {
            return;
        }
        let mut rng = Rng(0x2468_ace0);
        for len in [0usize, 1, 15, 16, 17, 32, 48, 100, 144, 4096] {
            for trial in 0..40u32 {
                let acc: std::vec::Vec<i32> = (0..len)
                    .map(|i| match (i as u32 + trial) % 5 {
                        0 => rng.next() as i32,
                        1 => [i32::MIN, i32::MAX, 0, -1, 1][i % 5],
                        _ => rng.next() as i32 >> (rng.next() % 32),
                    })
                    .collect();
                let rqs: std::vec::Vec<Requant> = (0..len)
                    .map(|i| {
                        let m = match i % 7 {
                            0 => 0,
                            1 => i32::MAX,
                            _ => rng.range(1 << 30, i32::MAX),
                        };
                        rq(m, rng.range(-31, 30))
                    })
                    .collect();
                let z = rng.range(-128, 127);
                let (lo, hi) = match trial % 3 {
                    0 => (-128, 127),
                    1 => (z.max(-128) as i8, 127),
                    _ => (-100, 90),
                };
                let want: std::vec::Vec<i8> = acc
                    .iter()
                    .zip(&rqs)
                    .map(|(&x, &r)| requant_fast(x, r, z, lo, hi))
                    .collect();
                let mut got = std::vec![0i8; len];
                // SAFETY: the CPU has AVX-512 F and BW (checked above).
                unsafe { requant_row_avx512(&mut got, &acc, &rqs, z, lo, hi) };
                assert_eq!(got, want, "len {len} trial {trial}");
                // The kept constants: rows of 16 or 32 channels at starts
                // that repeat and change.
                let mut channels = Avx512Channels::new(&rqs);
                for start in [0, 0, 16, 16, 0] {
                    let end = len.min(start + [16, 32, 40, 128][trial as usize % 4]);
                    if start > end {
                        continue;
                    }
                    let mut got = std::vec![0i8; end - start];
                    // SAFETY: as above.
                    unsafe { channels.requant_row(start, &mut got, &acc[start..end], z, lo, hi) };
                    assert_eq!(
                        got,
                        want[start..end],
                        "len {len} trial {trial} start {start}"
                    );
                }
            }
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
}
