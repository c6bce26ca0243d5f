//! Int8 GEMM (TFLite-style quantization) with a requantizing epilogue
//! ([`crate::kernels::requant`]).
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
//!   exactly as TFLite / gemmlowp ([`crate::kernels::requant::multiply_by_quantized_multiplier`]).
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
//! * [`Avx512Vnni`](crate::Isa::Avx512Vnni): AVX-512 VNNI intrinsics; with `k <= 256` a
//!   packed-panel broadcast kernel instead (no horizontal reductions, which
//!   dominate at small `k`);
//! * [`Sse2`](crate::Isa::Sse2), [`Avx2Fma`](crate::Isa::Avx2Fma),
//!   [`Avx512`](crate::Isa::Avx512): SSE2 intrinsics (`pmaddwd` on sign-extended
//!   bytes), the output stage's clamp done by
//!   saturating packs under SSE2 and by LLVM-vectorised scalar code compiled
//!   for AVX2 above it;
//! * [`NeonDot`](crate::Isa::NeonDot): AArch64 `sdot` (dot-product extension), 4 x 4 tiles
//!   (inner loop 27 instructions per 256 multiply-adds, against 64 per 64
//!   in the portable 4 x 2 loop LLVM makes for AArch64);
//! * [`Neon`](crate::Isa::Neon): AArch64 NEON intrinsics (`smull` / `smull2` to exact
//!   `i16` products, `sadalp` into `i32` lanes), 4 x 4 tiles (75
//!   instructions per 256 multiply-adds);
//! * [`Portable`](crate::Isa::Portable): portable Rust (lanes of exact 16-bit products that
//!   LLVM vectorises); on Cortex-M a plain 2 x 2 loop over pairs of bytes
//!   (the build selects a DSP kernel there at compile time, if any: on
//!   ARMv7E-M `dsp`, with the fused kernel `dsp::fixed_k` for `k` of 8 to
//!   64 and the plain output stage, the 1x1 convolutions).
//!
//! Every variant is bit-identical to the scalar references.
//!
//! No function here allocates or panics: lengths are checked up front and a
//! mismatch is [`Error::BadGraph`].

use crate::error::{Error, Result};
use crate::kernels::invariant;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;
#[cfg(not(panoloc_arm_dsp))]
use crate::kernels::requant::requant_row;
#[cfg(target_arch = "x86_64")]
use crate::kernels::requant::Avx512Channels;
use crate::kernels::requant::{
    requant_one, requant_residual, requant_residual_row, OutputStage, Requant, Residual,
};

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

/// Scratch of a [`FusedGemm`]: the fused kernel's per-channel constants
/// (2.3 KB on ARMv7E-M, nothing elsewhere).
pub struct FusedScratch {
    /// The column pairs' constants.
    #[cfg(panoloc_arm_dsp)]
    pairs: dsp::fixed_k::PairBuf,
}

impl FusedScratch {
    /// Scratch for one [`FusedGemm`] (not zeroed).
    pub const fn new() -> Self {
        FusedScratch {
            #[cfg(panoloc_arm_dsp)]
            pairs: dsp::fixed_k::pair_buf(),
        }
    }
}

impl Default for FusedScratch {
    fn default() -> Self {
        Self::new()
    }
}

/// An int8 GEMM `c = stage(bias + a b^T)` with `k`, `n`, the weights `b`
/// and the plain output stage fixed, which the fused small-`k` kernel of
/// ARMv7E-M covers (`k` of 8, 16, 32 or 64: the 1x1 convolutions): the
/// stage checked and its per-channel constants worked out once, for many
/// calls with different `a` (a convolution's, one per output row).
#[derive(Clone, Copy, Debug)]
pub struct FusedGemm<'t> {
    /// `[n][k]` int8 weights.
    b: &'t [i8],
    /// The fused kernel's constants.
    #[cfg(panoloc_arm_dsp)]
    prepared: dsp::fixed_k::Prepared<'t>,
    /// Off ARMv7E-M there is no fused kernel, so no value.
    #[cfg(not(panoloc_arm_dsp))]
    none: core::convert::Infallible,
}

impl<'t> FusedGemm<'t> {
    /// The GEMM with `k`, `n`, the `[n][k]` weights `b` and the output stage
    /// `stage` (no residual), its constants written to `scratch`; `None`
    /// if the fused kernel does not cover it (`k` not 8, 16, 32 or 64, `n`
    /// odd or above 128, a shift outside `-22 ..= -2`, `stage.max` below
    /// 127, a length or another value [`gemm_i8`] rejects), and always off
    /// ARMv7E-M: [`gemm_i8`] is the path then.
    #[inline(always)]
    pub fn new(
        k: usize,
        n: usize,
        b: &'t [i8],
        stage: &OutputStage<'_>,
        scratch: &'t mut FusedScratch,
    ) -> Option<Self> {
        #[cfg(panoloc_arm_dsp)]
        return dsp::fixed_k::Prepared::new(k, n, stage, &mut scratch.pairs)
            .map(|prepared| FusedGemm { b, prepared });
        #[cfg(not(panoloc_arm_dsp))]
        {
            let _ = (k, n, b, stage, scratch);
            None
        }
    }

    /// `c = stage(bias + a b^T)` for `[m][k]` `a` and `[m][n]` `c`,
    /// bit-identical to [`gemm_i8_reference`] (and [`gemm_i8`]) with the
    /// same operands. Returns [`Error::BadGraph`], with `c` untouched, if a
    /// length does not match.
    #[inline(always)]
    pub fn run(&self, m: usize, a: &[i8], c: &mut [i8]) -> Result<()> {
        #[cfg(panoloc_arm_dsp)]
        return match self.prepared.run(m, a, self.b, c) {
            true => Ok(()),
            false => Err(Error::BadGraph),
        };
        #[cfg(not(panoloc_arm_dsp))]
        {
            let _ = (m, a, c, self.b);
            match self.none {}
        }
    }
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
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => run_neon(g, bias, out),
        #[cfg(target_arch = "aarch64")]
        Isa::NeonDot => {
            // SAFETY: `kernels` proves that the CPU supports the dot-product
            // extension (and NEON).
            unsafe { run_neon_dot(g, bias, out) }
        }
        _ => run_portable(g, bias, out),
    }
}

/// The portable variant (the build's base kernel: portable Rust, or the
/// Cortex-M one the build selects).
fn run_portable(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: the base kernel needs no target feature beyond the build's.
    unsafe {
        run::<Base, { base_kernel::MR }, { base_kernel::NR }, { base_kernel::NR1 }, false, false>(
            g, bias, out,
        )
    }
}

/// The SSE2 variant (every x86-64): `pmaddwd` kernel, packs for the clamp.
#[cfg(target_arch = "x86_64")]
fn run_sse2(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: SSE2 is part of x86-64.
    unsafe { run::<Sse2, { sse2::MR }, { sse2::NR }, { sse2::NR1 }, true, false>(g, bias, out) }
}

/// The AVX2 variant: the `pmaddwd` kernel, the output stage compiled for
/// AVX2 (LLVM vectorises its scalar clamp).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma")]
fn run_avx2(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: the SSE2 kernel needs nothing beyond x86-64.
    unsafe { run::<Sse2, { sse2::MR }, { sse2::NR }, { sse2::NR1 }, false, false>(g, bias, out) }
}

/// The AVX-512 VNNI variant.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl,avx512vnni")]
fn run_vnni(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: this function's features are the VNNI kernel's.
    unsafe { run::<Vnni, { vnni::MR }, { vnni::NR }, { vnni::NR1 }, false, true>(g, bias, out) }
}

/// The NEON variant (every AArch64).
#[cfg(target_arch = "aarch64")]
fn run_neon(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: NEON is part of the AArch64 base architecture.
    unsafe { run::<Neon, { neon::MR }, { neon::NR }, { neon::NR1 }, false, false>(g, bias, out) }
}

/// The AArch64 dot-product variant.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon,dotprod")]
fn run_neon_dot(g: Gemm<'_>, bias: &[i32], out: Out<'_, '_>) {
    // SAFETY: this function's features are the `sdot` kernel's.
    unsafe {
        run::<NeonDot, { neon_dot::MR }, { neon_dot::NR }, { neon_dot::NR1 }, false, false>(
            g, bias, out,
        )
    }
}

/// The shared body of both GEMMs for micro-kernel `K` (`MR`, `NR`, `NR1`
/// its tile shape), the int8 clamp with SSE2 packs when `SSE2`, the
/// AVX-512 output stage when `AVX512`: inlined into each variant's entry
/// point, so it is compiled with its features.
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
    const AVX512: bool,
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
            // ARMv7E-M: the table-driven 32-bit output stage, when it covers
            // the requantizations.
            #[cfg(panoloc_arm_dsp)]
            {
                // The fused small-`k` kernel (1x1 convolutions), when it
                // covers the GEMM.
                if dsp::fixed_k::gemm_plain(m, k, n, a, b, stage, &mut *c) {
                    return;
                }
                // Both operands expanded and that kernel's output stage,
                // when they cover the GEMM (the stem, the first 3x3 convs).
                if dsp::expanded_weights::may_take(k, n)
                    && dsp::expanded_weights::drive_plain(m, k, n, a, b, stage, &mut *c)
                {
                    return;
                }
                let mut buf = dsp::output_stage::channels();
                if let Some(table) = dsp::output_stage::PlainTable::new(stage.requant, &mut buf) {
                    // SAFETY: the caller guarantees `K`'s features.
                    unsafe {
                        drive::<K, MR, NR, NR1>(m, k, n, a, b, bias, |i, j0, acc| {
                            let at = i * n + j0;
                            if let Some(out) = c.get_mut(at..at + acc.len()) {
                                table.row(j0, out, acc, z, lo, hi);
                            }
                        })
                    }
                    return;
                }
            }
            #[cfg(target_arch = "x86_64")]
            let mut channels = Avx512Channels::new(stage.requant);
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
                    // ARMv7E-M: the DSP kernel's 32-bit output stage.
                    #[cfg(panoloc_arm_dsp)]
                    dsp::requant_row(out, acc, rq, z, lo, hi);
                    #[cfg(target_arch = "x86_64")]
                    if AVX512 {
                        // (Inside the `unsafe` above: `K`'s features, which
                        // the caller guarantees, include AVX-512 F and BW
                        // when `AVX512`.)
                        channels.requant_row(j0, out, acc, z, lo, hi);
                        return;
                    }
                    #[cfg(not(panoloc_arm_dsp))]
                    requant_row::<SSE2>(out, acc, rq, z, lo, hi);
                })
            }
        }
        Out::I8 {
            stage,
            residual: Some(res),
            c,
        } => {
            // ARMv7E-M: the table-driven 32-bit residual stage, when it
            // covers the requantizations.
            #[cfg(panoloc_arm_dsp)]
            {
                // Both operands expanded, each column pair requantized from
                // its sums, when they cover the GEMM (the first 3x3 convs).
                if dsp::expanded_weights::may_take(k, n)
                    && dsp::expanded_weights::drive_residual(m, k, n, a, b, stage, &res, &mut *c)
                {
                    return;
                }
                let mut buf = dsp::output_stage::channels();
                if let Some(table) = dsp::output_stage::ResidualTable::new(
                    stage.requant,
                    bias,
                    k,
                    &res,
                    stage.zero_point,
                    &mut buf,
                ) {
                    let (lo, hi) = (stage.min, stage.max);
                    // SAFETY: the caller guarantees `K`'s features.
                    unsafe {
                        drive::<K, MR, NR, NR1>(m, k, n, a, b, bias, |i, j0, acc| {
                            let at = i * n + j0;
                            if let (Some(out), Some(rv)) = (
                                c.get_mut(at..at + acc.len()),
                                res.values.get(at..at + acc.len()),
                            ) {
                                table.row(j0, out, acc, rv, lo, hi);
                            }
                        })
                    }
                    return;
                }
            }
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
                    let v = invariant(res.values.get(i * n + j)).copied().unwrap_or(0);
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
    let ar = invariant(a.get(i * k..(i + 1) * k)).unwrap_or(&[]);
    let br = invariant(b.get(j * k..(j + 1) * k)).unwrap_or(&[]);
    let mut acc = invariant(bias.get(j)).copied().unwrap_or(0);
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
    /// Fewest rows of `a` for which the small-`k` driver runs: it packs all
    /// of `b` first, which costs as much as the product itself when `a` has
    /// a row or two (a transform net's `1 x 256 x 4096` layer).
    const SMALL_K_MIN_ROWS: usize = 0;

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

    /// Whether the kernel has a row-offset form ([`MicroKernel::row_tile`]),
    /// which products of fewer than `MR` rows use: their per-column
    /// offsets would cost a whole extra pass over `b` (a 1 x 65536 x 256
    /// layer took twice as long with it).
    const ROW_FORM: bool = false;

    /// The term [`MicroKernel::row_tile`]'s sums must be corrected by.
    fn row_offset(a_row: &[i8]) -> i32 {
        let _ = a_row;
        0
    }

    /// One row against `C` columns: `out[c] = sum_p a[p] * b[c][p] +
    /// row_offset(a)` (wrapping); the default is [`MicroKernel::tile`]
    /// (kernels without an offset).
    ///
    /// # Safety
    /// The CPU must support the kernel's target features.
    #[inline(always)]
    unsafe fn row_tile<const C: usize>(a: &[i8], b: &[&[i8]; C], k: usize) -> [i32; C] {
        // SAFETY: the caller guarantees the kernel's features.
        let [t] = unsafe { Self::tile::<1, C>(&[a], b, k) };
        t
    }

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

// The base kernel, the portable variant's: the SXTB16 / SMLAD kernel on
// ARMv7E-M (`panoloc_arm_dsp`, set by `core/build.rs`), portable Rust
// elsewhere.
#[cfg(panoloc_arm_dsp)]
use dsp as base_kernel;
#[cfg(not(panoloc_arm_dsp))]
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

#[cfg(target_arch = "aarch64")]
micro_kernel!(
    /// The NEON `smull` / `sadalp` kernel.
    Neon = neon
);
#[cfg(target_arch = "aarch64")]
micro_kernel!(
    /// The AArch64 `sdot` kernel (the caller guarantees `dotprod`).
    NeonDot = neon_dot
);

/// The AVX-512 VNNI kernel, with its small-`k` driver.
#[cfg(target_arch = "x86_64")]
struct Vnni;

#[cfg(target_arch = "x86_64")]
impl MicroKernel for Vnni {
    const NAME: &'static str = vnni::NAME;
    const SMALL_K_MAX: usize = vnni::SMALL_K_MAX;
    const SMALL_K_MIN_ROWS: usize = vnni::SMALL_K_MIN_ROWS;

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
        unsafe { vnni::tile::<R, C, false>(a, b, k) }
    }

    const ROW_FORM: bool = true;

    #[inline(always)]
    fn row_offset(a_row: &[i8]) -> i32 {
        // `128 * sum_p a[p]`, as `column_offset` is for `b`.
        vnni::column_offset(a_row)
    }

    #[inline(always)]
    unsafe fn row_tile<const C: usize>(a: &[i8], b: &[&[i8]; C], k: usize) -> [i32; C] {
        // SAFETY: the caller guarantees the VNNI kernel's features.
        let [t] = unsafe { vnni::tile::<1, C, true>(&[a], b, k) };
        t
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
/// `"sse2"`, `"avx512vnni"`, `"neon"` or `"neon-dot"`), for benchmarks and
/// logs.
pub fn gemm_kernel_name(kernels: Kernels) -> &'static str {
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 | Isa::Avx2Fma | Isa::Avx512 => Sse2::NAME,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Vnni => Vnni::NAME,
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => Neon::NAME,
        #[cfg(target_arch = "aarch64")]
        Isa::NeonDot => NeonDot::NAME,
        _ => Base::NAME,
    }
}

/// Row `i` (`len` long) of a row-major matrix, or empty if out of range.
#[inline(always)]
fn row(x: &[i8], i: usize, len: usize) -> &[i8] {
    invariant(x.get(i * len..(i + 1) * len)).unwrap_or(&[])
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
    if K::SMALL_K_MAX > 0 && k <= K::SMALL_K_MAX && m >= K::SMALL_K_MIN_ROWS {
        // SAFETY: the caller guarantees `K`'s features.
        unsafe { K::drive_small_k(m, k, n, a, b, bias, emit) };
        return;
    }
    // ARMv7E-M: the DSP kernel's own driver (row pairs expanded once).
    #[cfg(panoloc_arm_dsp)]
    if m >= 2 {
        // Both operands expanded when the weights' blocks fit its buffer,
        // else the row pairs only.
        if dsp::expanded_weights::drive(m, k, n, a, b, bias, &mut emit) {
            return;
        }
        dsp::drive_row_pairs(m, k, n, a, b, bias, &mut emit);
        return;
    }
    if K::ROW_FORM && m < MR {
        // SAFETY: the caller guarantees `K`'s features.
        unsafe { drive_rows::<K, NR1>(m, k, n, a, b, bias, emit) };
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
            let bj = invariant(bias.get(j)).copied().unwrap_or(0);
            *d = bj.wrapping_sub(K::column_offset(row(b, j, k)));
        }
        let col_add = invariant(col_add.get(..nb)).unwrap_or(&[]);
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
                    let dst = invariant(dst.get_mut(jj..jj + cols)).unwrap_or(&mut []);
                    let add = invariant(col_add.get(jj..jj + cols)).unwrap_or(&[]);
                    for ((d, &s), &o) in dst.iter_mut().zip(t).zip(add) {
                        *d = s.wrapping_add(o);
                    }
                }
                jj += cols;
            }
            for (r, acc) in buf.iter().enumerate() {
                emit(i0 + r, j0, invariant(acc.get(..nb)).unwrap_or(&[]));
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
                let dst = invariant(buf[0].get_mut(jj..jj + cols)).unwrap_or(&mut []);
                let add = invariant(col_add.get(jj..jj + cols)).unwrap_or(&[]);
                for ((d, &s), &o) in dst.iter_mut().zip(&t).zip(add) {
                    *d = s.wrapping_add(o);
                }
                jj += cols;
            }
            emit(i0, j0, invariant(buf[0].get(..nb)).unwrap_or(&[]));
            i0 += 1;
        }
        j0 += nb;
    }
}

/// [`drive`] for a kernel's row-offset form ([`MicroKernel::ROW_FORM`]):
/// each row against `NR1` columns at a time, corrected by its row offset.
///
/// # Safety
/// The CPU must support `K`'s target features.
#[inline(always)]
unsafe fn drive_rows<K: MicroKernel, const NR1: usize>(
    m: usize,
    k: usize,
    n: usize,
    a: &[i8],
    b: &[i8],
    bias: &[i32],
    mut emit: impl FnMut(usize, usize, &[i32]),
) {
    for i in 0..m {
        let a_row = row(a, i, k);
        let offset = K::row_offset(a_row);
        let mut j0 = 0;
        while j0 < n {
            let cols = NR1.min(n - j0);
            let br: [&[i8]; NR1] = core::array::from_fn(|c| row(b, j0 + c.min(cols - 1), k));
            // SAFETY: the caller guarantees `K`'s features.
            let mut t = unsafe { K::row_tile::<NR1>(a_row, &br, k) };
            let add = invariant(bias.get(j0..j0 + cols)).unwrap_or(&[]);
            for (d, &b) in t.iter_mut().zip(add) {
                *d = d.wrapping_add(b).wrapping_sub(offset);
            }
            emit(i, j0, invariant(t.get(..cols)).unwrap_or(&[]));
            j0 += cols;
        }
    }
}

#[cfg(any(panoloc_arm_dsp, test))]
mod dsp;
#[cfg(not(panoloc_arm_dsp))]
mod portable;

#[cfg(target_arch = "x86_64")]
mod sse2;

#[cfg(target_arch = "x86_64")]
mod vnni;

#[cfg(target_arch = "aarch64")]
mod neon;

#[cfg(target_arch = "aarch64")]
mod neon_dot;

#[cfg(test)]
mod tests;
