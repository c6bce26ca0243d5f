//! Dense matrix multiply with a fused bias / residual / activation epilogue.
//!
//! All matrices are row-major. [`gemm`] is the fast path, in the variant the
//! [`Kernels`] value names (chosen at run time, see [`crate::kernels::isa`]):
//! `b` is packed panel by panel (`KC` rows x `NR` columns, converted to
//! `f32` once) into a small stack buffer, and an `MR x NR` register-blocked
//! micro-kernel that LLVM vectorises walks the rows of `a` over it. `m == 1`
//! (matrix-vector) takes a streaming path that reads `b` exactly once. The
//! variants:
//!
//! * portable ([`Portable`](crate::Isa::Portable), [`Sse2`](crate::Isa::Sse2)): separate
//!   multiply and add, `3 x 16` tiles on x86-64 (16 xmm), `6 x 16` on AArch64,
//!   `4 x 4` on scalar FPUs (Cortex-M4F/M7);
//! * AVX2 + FMA ([`Avx2Fma`](crate::Isa::Avx2Fma)): fused multiply-add, `6 x 16` tiles;
//! * AVX-512 ([`Avx512`](crate::Isa::Avx512) and up): a `6 x 32` packed micro-kernel with
//!   512-bit intrinsics, and with `f32` weights `b` read in place by a
//!   `12 x 32` kernel (24 zmm accumulators, `k` blocks of 128, each
//!   `96`-row block of `c` finished while in cache; see `x86::avx512_12x32`).
//!
//! [`gemm_reference`] is the plain triple loop every variant is tested
//! against.
//!
//! Neither function allocates, and neither panics: every length is checked
//! up front and a mismatch (or an `m * k` that overflows) is
//! [`Error::BadGraph`].

use crate::kernels::invariant;
use core::num::NonZeroUsize;

use crate::error::{Error, Result};
#[cfg(target_arch = "x86_64")]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;
use crate::kernels::rows::rows as rows_of;

const FOUR: NonZeroUsize = NonZeroUsize::MIN.saturating_add(3);

/// A weight element type the kernels read (f32 or f16 in flash).
pub trait Weight: Copy + 'static {
    /// The value as `f32` (exact for both implementations).
    fn to_f32(self) -> f32;

    /// `s` itself if `Self` is `f32` (lets [`gemm`] read `b` in place
    /// instead of converting it into a packed buffer), else `None`.
    #[inline(always)]
    fn as_f32_slice(s: &[Self]) -> Option<&[f32]> {
        let _ = s;
        None
    }
}

impl Weight for f32 {
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }

    #[inline(always)]
    fn as_f32_slice(s: &[Self]) -> Option<&[f32]> {
        Some(s)
    }
}

impl Weight for half::f16 {
    #[inline(always)]
    fn to_f32(self) -> f32 {
        f16_bits_to_f32(self.to_bits())
    }
}

/// Branch-free IEEE binary16 -> binary32 conversion, exact for every input
/// (normals, subnormals, infinities, NaN payloads), and vectorisable, unlike
/// `half`'s `no_std` fallback. Subnormal halves go through an f32 subnormal,
/// so they flush to zero only if the FPU is set to flush denormal inputs.
#[inline(always)]
fn f16_bits_to_f32(h: u16) -> f32 {
    let h = u32::from(h);
    let sign = (h & 0x8000) << 16;
    let em = h & 0x7fff;
    // Reinterpret exponent+mantissa with the f32 bias (127) instead of the
    // f16 one (15), then rescale by 2^(127-15) = 2^112: exact, and it also
    // normalises subnormals.
    let mag = (f32::from_bits(em << 13) * f32::from_bits(0x7780_0000)).to_bits();
    // Infinity / NaN: force the f32 exponent to all ones (payload preserved).
    let mag = if em >= 0x7c00 { mag | 0x7f80_0000 } else { mag };
    f32::from_bits(mag | sign)
}

/// Epilogue activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    /// Identity.
    None,
    /// `max(x, 0)` (NaN becomes 0).
    Relu,
    /// `1 / (1 + e^-x)`, with `libm::expf`.
    Sigmoid,
}

/// Branch-free (`maxss`): random signs would mispredict a branch.
#[inline(always)]
fn relu(x: f32) -> f32 {
    x.max(0.0)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    crate::kernels::vector::sigmoid(x)
}

/// Floats of the packed panel of `b` (`KC = PACK_FLOATS / NR` rows).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
const PACK_FLOATS: usize = 2048;
/// Scalar FPUs: a 2 KB pack buffer spares small stacks.
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
const PACK_FLOATS: usize = 512;

/// Rows of `a` per outer block: the `MC x KC` block of `a` stays in L2 while
/// every column panel of `b` passes over it.
const MC: usize = 256;

/// One variant of the packed GEMM: its multiply-add and its micro-kernel.
/// The tile shape (`MR` rows x `NR` columns of `c` in registers) is passed
/// to the driver as const parameters by the variant's entry point.
trait Variant {
    /// `a * b + c` (one rounding where the variant has FMA).
    fn mul_add(a: f32, b: f32, c: f32) -> f32;

    /// `acc += ap^T * bp` over `min(ap.len(), bp.len())` steps.
    ///
    /// # Safety
    /// The CPU must support the variant's target features.
    unsafe fn micro_tile<const R: usize, const P: usize>(
        ap: &[[f32; R]],
        bp: &[[f32; P]],
        acc: &mut [[f32; P]; R],
    );
}

/// The portable variant: separate multiply and add.
struct Portable;

impl Variant for Portable {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }

    #[inline(always)]
    unsafe fn micro_tile<const R: usize, const P: usize>(
        ap: &[[f32; R]],
        bp: &[[f32; P]],
        acc: &mut [[f32; P]; R],
    ) {
        micro_tile_portable(ap, bp, acc);
    }
}

/// `acc += ap^T * bp` with [`Variant::mul_add`] of `V`; the accumulator
/// lives in registers for the whole loop.
#[inline(always)]
fn micro_tile_with<V: Variant, const R: usize, const P: usize>(
    ap: &[[f32; R]],
    bp: &[[f32; P]],
    acc: &mut [[f32; P]; R],
) {
    let mut t = *acc;
    for (ak, bk) in ap.iter().zip(bp) {
        for r in 0..R {
            for j in 0..P {
                t[r][j] = V::mul_add(ak[r], bk[j], t[r][j]);
            }
        }
    }
    *acc = t;
}

/// The portable micro-kernel, kept out of line so that LLVM promotes the
/// accumulator to registers (inlined into the packing loop it spills).
#[inline(never)]
fn micro_tile_portable<const R: usize, const P: usize>(
    ap: &[[f32; R]],
    bp: &[[f32; P]],
    acc: &mut [[f32; P]; R],
) {
    micro_tile_with::<Portable, R, P>(ap, bp, acc);
}

#[cfg(target_arch = "x86_64")]
mod x86;

/// Checks every slice length against the shape (overflow-safe).
#[allow(clippy::too_many_arguments)]
fn check<W>(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[W],
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    c: &[f32],
) -> Result<()> {
    let mk = m.checked_mul(k).ok_or(Error::BadGraph)?;
    let kn = k.checked_mul(n).ok_or(Error::BadGraph)?;
    let mn = m.checked_mul(n).ok_or(Error::BadGraph)?;
    let ok = a.len() == mk
        && b.len() == kn
        && c.len() == mn
        && bias.is_none_or(|v| v.len() == n)
        && residual.is_none_or(|v| v.len() == mn);
    if ok {
        Ok(())
    } else {
        Err(Error::BadGraph)
    }
}

/// Finishes `c` in place when it holds the raw sums:
/// `c = act(c + bias + residual)` on whole rows `c` (`n` wide) with the
/// matching rows of the residual (same length as `c` when given).
#[inline(always)]
fn epilogue_rows(n: usize, c: &mut [f32], bias: Option<&[f32]>, res: Option<&[f32]>, act: Act) {
    if n == 0 {
        return;
    }
    for (i, row) in c.chunks_exact_mut(n).enumerate() {
        let r = res.and_then(|r| r.get(i * n..(i + 1) * n));
        match act {
            Act::None => finish_in_place(row, bias, r, |x| x),
            Act::Relu => finish_in_place(row, bias, r, relu),
            Act::Sigmoid => finish_in_place(row, bias, r, sigmoid),
        }
    }
}

/// `dst = f(dst + bias + res)` element-wise, the operands decided once.
#[inline(always)]
fn finish_in_place(
    dst: &mut [f32],
    bias: Option<&[f32]>,
    res: Option<&[f32]>,
    f: impl Fn(f32) -> f32,
) {
    match (bias, res) {
        (Some(b), Some(r)) => {
            for ((d, b), r) in dst.iter_mut().zip(b).zip(r) {
                *d = f(*d + *b + *r);
            }
        }
        (Some(b), None) => {
            for (d, b) in dst.iter_mut().zip(b) {
                *d = f(*d + *b);
            }
        }
        (None, Some(r)) => {
            for (d, r) in dst.iter_mut().zip(r) {
                *d = f(*d + *r);
            }
        }
        (None, None) => {
            for d in dst.iter_mut() {
                *d = f(*d);
            }
        }
    }
}

/// `c[m][n] = act(sum_k a[m][k] * b[k][n] + bias[n] + residual[m][n])`,
/// in the variant `kernels` names.
///
/// All matrices are row-major: `a` is `m * k`, `b` is `k * n`, `bias` is `n`,
/// `residual` is `m * n` and `c` is `m * n`; `c` is overwritten, not
/// accumulated into. `bias` and `residual` are optional. The sum is formed
/// first, then `bias`, then `residual` are added, then `act` is applied
/// (`Sigmoid` is `1 / (1 + libm::expf(-x))`). Summation order over `k`
/// differs from [`gemm_reference`] (blocked, fused multiply-add in the FMA
/// variants), and between variants; the portable variant gives the same
/// result on every x86-64 build.
///
/// Returns [`Error::BadGraph`] if any slice length does not match the shape
/// or a product of dimensions overflows `usize`; `c` is then untouched.
#[allow(clippy::too_many_arguments)]
pub fn gemm<W: Weight>(
    kernels: Kernels,
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[W],
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Act,
    c: &mut [f32],
) -> Result<()> {
    check(m, k, n, a, b, bias, residual, c)?;
    let Some(n) = NonZeroUsize::new(n) else {
        return Ok(());
    };
    if m == 0 {
        return Ok(());
    }
    let args = Args {
        m,
        k,
        n,
        a,
        b,
        bias,
        residual,
        act,
    };
    #[cfg(target_arch = "x86_64")]
    let fused = kernels.fused();
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma if fused => {
            // SAFETY: `kernels` proves that the CPU supports AVX2 and FMA.
            unsafe { gemm_avx2::<W, true>(args, c) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => {
            // SAFETY: as above.
            unsafe { gemm_avx2::<W, false>(args, c) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx512Vnni if fused => {
            // SAFETY: `kernels` proves that the CPU supports the AVX-512
            // features (and AVX2, FMA).
            unsafe { gemm_avx512::<W, true>(args, c) }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx512Vnni => {
            // SAFETY: as above.
            unsafe { gemm_avx512::<W, false>(args, c) }
        }
        _ => gemm_portable(args, c),
    }
    Ok(())
}

/// The checked arguments of one [`gemm`] call (`m > 0`).
struct Args<'a, W> {
    m: usize,
    k: usize,
    n: NonZeroUsize,
    a: &'a [f32],
    b: &'a [W],
    bias: Option<&'a [f32]>,
    residual: Option<&'a [f32]>,
    act: Act,
}

/// The portable entry point.
#[cfg(target_arch = "x86_64")]
fn gemm_portable<W: Weight>(args: Args<'_, W>, c: &mut [f32]) {
    // SAFETY: the portable variant needs no target feature.
    unsafe { drive::<W, Portable, 3, 16, 8, 4>(args, c) }
}

/// The portable entry point (AArch64 NEON, 32 q registers: 6 x 16).
#[cfg(target_arch = "aarch64")]
fn gemm_portable<W: Weight>(args: Args<'_, W>, c: &mut [f32]) {
    // SAFETY: the portable variant needs no target feature.
    unsafe { drive::<W, Portable, 6, 16, 8, 4>(args, c) }
}

/// The portable entry point (scalar FPUs, Cortex-M4F/M7 with 32 single
/// registers: 4 x 4).
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn gemm_portable<W: Weight>(args: Args<'_, W>, c: &mut [f32]) {
    // SAFETY: the portable variant needs no target feature.
    unsafe { drive::<W, Portable, 4, 4, 2, 1>(args, c) }
}

/// The AVX2 + FMA entry point: 6 x 16 tiles (12 ymm accumulators), fused
/// multiply-adds if `FUSED`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma")]
fn gemm_avx2<W: Weight, const FUSED: bool>(args: Args<'_, W>, c: &mut [f32]) {
    // SAFETY: this function's features are the variant's.
    unsafe { drive::<W, x86::Avx2<FUSED>, 6, 16, 8, 4>(args, c) }
}

/// The AVX-512 entry point: with `f32` weights the in-place `12 x 32`
/// kernel, else packed `6 x 32` tiles.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
fn gemm_avx512<W: Weight, const FUSED: bool>(args: Args<'_, W>, c: &mut [f32]) {
    let Args {
        m,
        k,
        n,
        a,
        b,
        bias,
        residual,
        act,
    } = args;
    if m > 1 && k > 0 {
        if let Some(b) = W::as_f32_slice(b) {
            let n = n.get();
            x86::avx512_12x32::gemm_f32::<FUSED>(m, k, n, a, b, c, |i0, rows: &mut [f32]| {
                let res = residual.and_then(|r| r.get(i0 * n..i0 * n + rows.len()));
                epilogue_rows(n, rows, bias, res, act);
            });
            return;
        }
    }
    // SAFETY: this function's features are the variant's.
    unsafe { drive::<W, x86::Avx512<FUSED>, 6, 32, 16, 8>(args, c) }
}

/// The shared driver: `k == 0` (epilogue only), `m == 1` ([`gemv`]), else
/// `MC`-row blocks of panels of `NR` columns (the last, narrow one at
/// `NR2 = NR / 2` or `NR4 = NR / 4` so that little of the padded width is
/// wasted), with `MR`-row tiles. Inlined into each variant's entry point,
/// so it is compiled with that variant's features.
///
/// # Safety
/// The CPU must support `V`'s target features.
#[inline(always)]
unsafe fn drive<
    W: Weight,
    V: Variant,
    const MR: usize,
    const NR: usize,
    const NR2: usize,
    const NR4: usize,
>(
    args: Args<'_, W>,
    c: &mut [f32],
) {
    let (m, k, n) = (args.m, args.k, args.n.get());
    if k == 0 {
        c.fill(0.0);
        epilogue_rows(n, c, args.bias, args.residual, args.act);
        return;
    }
    if m == 1 {
        gemv::<W, V>(args.n, args.a, args.b, c);
        epilogue_rows(n, c, args.bias, args.residual, args.act);
        return;
    }
    let mut m_lo = 0;
    while m_lo < m {
        let m_hi = m.min(m_lo + MC);
        let mut n0 = 0;
        while n0 < n {
            let rem = n - n0;
            let width = if rem > NR2 {
                // SAFETY: the caller guarantees `V`'s features.
                unsafe { args.panel::<V, MR, NR>(m_lo, m_hi, n0, rem.min(NR), c) };
                rem.min(NR)
            } else if rem > NR4 {
                // SAFETY: the caller guarantees `V`'s features.
                unsafe { args.panel::<V, MR, NR2>(m_lo, m_hi, n0, rem, c) };
                rem
            } else {
                // SAFETY: the caller guarantees `V`'s features.
                unsafe { args.panel::<V, MR, NR4>(m_lo, m_hi, n0, rem, c) };
                rem
            };
            n0 += width;
        }
        m_lo = m_hi;
    }
}

/// `c[0..n] = sum_k a[k] * b[k][..]` for `m == 1`: streams `b` once, four
/// rows at a time, with `c` (one row) as the accumulator. `k, n > 0`.
#[inline(always)]
fn gemv<W: Weight, V: Variant>(n_nz: NonZeroUsize, a: &[f32], b: &[W], c: &mut [f32]) {
    c.fill(0.0);
    let n = n_nz.get();
    let Some(n4) = n_nz.checked_mul(FOUR) else {
        return;
    };
    let a4 = a.chunks_exact(4);
    let a_tail = a4.remainder();
    let quads = a4.len().min(b.len() / n4);
    let (b4, b_tail) = b.split_at_checked(quads * n4.get()).unwrap_or((&[], b));
    for (x, rows) in a4.zip(rows_of(b4, n4)) {
        let Some((r0, rest)) = rows.split_at_checked(n) else {
            return;
        };
        let Some((r1, rest)) = rest.split_at_checked(n) else {
            return;
        };
        let Some((r2, r3)) = rest.split_at_checked(n) else {
            return;
        };
        let (x0, x1, x2, x3) = match *x {
            [x0, x1, x2, x3] => (x0, x1, x2, x3),
            _ => return,
        };
        for ((((cv, w0), w1), w2), w3) in c.iter_mut().zip(r0).zip(r1).zip(r2).zip(r3) {
            let s = V::mul_add(x0, w0.to_f32(), *cv);
            let s = V::mul_add(x1, w1.to_f32(), s);
            let s = V::mul_add(x2, w2.to_f32(), s);
            *cv = V::mul_add(x3, w3.to_f32(), s);
        }
    }
    for (x, row) in a_tail.iter().zip(rows_of(b_tail, n_nz)) {
        for (cv, w) in c.iter_mut().zip(row) {
            *cv = V::mul_add(*x, w.to_f32(), *cv);
        }
    }
}

impl<W: Weight> Args<'_, W> {
    /// Computes columns `n0..n0 + width` (`width <= P`) of rows
    /// `m_lo..m_hi` of `c`, with a `KC x P` packed panel of `b`
    /// (`KC = PACK_FLOATS / P`) and `MR`-row tiles.
    ///
    /// # Safety
    /// The CPU must support `V`'s target features.
    #[inline(always)]
    unsafe fn panel<V: Variant, const MR: usize, const P: usize>(
        &self,
        m_lo: usize,
        m_hi: usize,
        n0: usize,
        width: usize,
        c: &mut [f32],
    ) {
        let (k, n_nz) = (self.k, self.n);
        let n = n_nz.get();
        let mut pack = [0.0f32; PACK_FLOATS];
        let (bp, _) = pack.as_chunks_mut::<P>();
        let kc_max = bp.len();
        if kc_max == 0 {
            return;
        }
        let mut k0 = 0;
        while k0 < k {
            let kc = kc_max.min(k - k0);
            let first = k0 == 0;
            let last = k0 + kc == k;
            // Pack rows k0..k0+kc, columns n0..n0+width of b, zero-padded.
            let rows = invariant(self.b.get(k0 * n..(k0 + kc) * n)).unwrap_or(&[]);
            for (dst, src) in bp.iter_mut().zip(rows_of(rows, n_nz)) {
                *dst = [0.0; P];
                let src = invariant(src.get(n0..n0 + width)).unwrap_or(&[]);
                for (d, s) in dst.iter_mut().zip(src) {
                    *d = s.to_f32();
                }
            }
            let bp = invariant(bp.get(..kc)).unwrap_or(&[]);
            let mut m0 = m_lo;
            while m0 < m_hi {
                let rows = MR.min(m_hi - m0);
                // Rows past the edge repeat the last valid row; their
                // results are computed but never stored.
                let a_rows: [&[f32]; MR] = core::array::from_fn(|r| {
                    let i = m0 + r.min(rows - 1);
                    invariant(self.a.get(i * k + k0..i * k + k0 + kc)).unwrap_or(&[])
                });
                let mut acc = [[0.0f32; P]; MR];
                if !first {
                    for (r, acc_row) in acc.iter_mut().enumerate().take(rows) {
                        let at = (m0 + r) * n + n0;
                        let src = invariant(c.get(at..at + width)).unwrap_or(&[]);
                        for (d, s) in acc_row.iter_mut().zip(src) {
                            *d = *s;
                        }
                    }
                }
                // SAFETY: the caller guarantees `V`'s features.
                unsafe { micro::<V, MR, P>(&a_rows, bp, &mut acc) };
                for (r, acc_row) in acc.iter().enumerate().take(rows) {
                    let i = m0 + r;
                    let at = i * n + n0;
                    let Some(dst) = c.get_mut(at..at + width) else {
                        return;
                    };
                    if last {
                        self.store_final(i, n0, acc_row, dst);
                    } else {
                        for (d, s) in dst.iter_mut().zip(acc_row) {
                            *d = *s;
                        }
                    }
                }
                m0 += rows;
            }
            k0 += kc;
        }
    }

    /// Writes `act(acc + bias + residual)` to `dst` (row `i`, from column
    /// `n0`, `dst.len()` columns).
    #[inline(always)]
    fn store_final(&self, i: usize, n0: usize, acc: &[f32], dst: &mut [f32]) {
        let w = dst.len();
        let bias = self.bias.and_then(|b| b.get(n0..n0 + w));
        let at = i * self.n.get() + n0;
        let res = self.residual.and_then(|r| r.get(at..at + w));
        finish(dst, acc, bias, res, self.act);
    }
}

/// `dst = act(sum + bias + residual)` element-wise, with `act` and the
/// optional operands decided once per row so the loops vectorise.
#[inline(always)]
fn finish(dst: &mut [f32], sum: &[f32], bias: Option<&[f32]>, res: Option<&[f32]>, act: Act) {
    match act {
        Act::None => finish_with(dst, sum, bias, res, |x| x),
        Act::Relu => finish_with(dst, sum, bias, res, relu),
        Act::Sigmoid => finish_with(dst, sum, bias, res, sigmoid),
    }
}

#[inline(always)]
fn finish_with(
    dst: &mut [f32],
    sum: &[f32],
    bias: Option<&[f32]>,
    res: Option<&[f32]>,
    f: impl Fn(f32) -> f32,
) {
    match (bias, res) {
        (Some(b), Some(r)) => {
            for (((d, s), b), r) in dst.iter_mut().zip(sum).zip(b).zip(r) {
                *d = f(*s + *b + *r);
            }
        }
        (Some(b), None) => {
            for ((d, s), b) in dst.iter_mut().zip(sum).zip(b) {
                *d = f(*s + *b);
            }
        }
        (None, Some(r)) => {
            for ((d, s), r) in dst.iter_mut().zip(sum).zip(r) {
                *d = f(*s + *r);
            }
        }
        (None, None) => {
            for (d, s) in dst.iter_mut().zip(sum) {
                *d = f(*s);
            }
        }
    }
}

/// Columns of `a` packed at a time by [`micro`] (`MR * KA` floats on the
/// stack).
const KA: usize = 64;

/// The register-blocked inner loop: `acc[r][..] += sum_kk a[r][kk] * bp[kk][..]`.
/// Every `a[r]` must hold at least `bp.len()` values (else nothing is done).
/// `a` is copied `KA` columns at a time into a `[kk][r]` tile so that the hot
/// loop is a zip of two contiguous arrays, free of bounds checks.
///
/// # Safety
/// The CPU must support `V`'s target features.
#[inline(always)]
unsafe fn micro<V: Variant, const R: usize, const P: usize>(
    a: &[&[f32]; R],
    bp: &[[f32; P]],
    acc: &mut [[f32; P]; R],
) {
    let kc = bp.len();
    if a.iter().any(|row| row.len() < kc) {
        return;
    }
    let mut ap = [[0.0f32; R]; KA];
    for (kb, bchunk) in bp.chunks(KA).enumerate() {
        let lo = kb * KA;
        let hi = lo + bchunk.len();
        for (r, row) in a.iter().enumerate() {
            let src = invariant(row.get(lo..hi)).unwrap_or(&[]);
            for (dst, x) in ap.iter_mut().zip(src) {
                if let Some(d) = dst.get_mut(r) {
                    *d = *x;
                }
            }
        }
        // SAFETY: the caller guarantees `V`'s features.
        unsafe { V::micro_tile(&ap, bchunk, acc) };
    }
}

/// The portable scalar reference of [`gemm`]: a plain triple loop with `k`
/// innermost, summed in order with separate multiply and add, then `+ bias`,
/// `+ residual`, `act`. Same arguments, checks and errors as [`gemm`]; meant
/// for tests.
#[allow(clippy::too_many_arguments)]
pub fn gemm_reference<W: Weight>(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[W],
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Act,
    c: &mut [f32],
) -> Result<()> {
    check(m, k, n, a, b, bias, residual, c)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    for (i, c_row) in c.chunks_exact_mut(n).enumerate() {
        let a_row = invariant(a.get(i * k..(i + 1) * k)).unwrap_or(&[]);
        for (j, cv) in c_row.iter_mut().enumerate() {
            let mut s = 0.0f32;
            for (x, w) in a_row.iter().zip(b.iter().skip(j).step_by(n)) {
                s += *x * w.to_f32();
            }
            *cv = s;
        }
    }
    epilogue_rows(n, c, bias, residual, act);
    Ok(())
}

#[cfg(test)]
mod tests;
