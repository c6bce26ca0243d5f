//! The two integer contractions of [`super::netvlad_i8`], exact on every
//! path:
//!
//! * [`logits`]: `L[i][j] = sum_ch q[i][ch] * w[j][ch]`, int8 features times
//!   16-bit weights, bounded by [`weight_limit`] so that every sum fits `i32`.
//! * [`aggregate`]: `S[j][ch] = sum_i a[i][j] * q[i][ch]`, the 15-bit soft
//!   assignment times the features, summed in `i64`.
//!
//! Each has a scalar reference ([`logits_reference`], [`aggregate_reference`])
//! and three implementations that give the same integers, chosen by the
//! build:
//!
//! * AVX-512 VNNI (`avx512vnni` and `avx512bw` enabled, e.g. `-C
//!   target-cpu=native` on a recent x86): the 16-bit operand is split into
//!   two 8-bit planes (`w = 256 * hi + lo`, `a = 256 * hi + lo`) and each plane
//!   runs through `vpdpbusd` (64 multiply-adds per instruction): the logits
//!   through a `12 x 32` tile over weights packed per 4 channels (feature
//!   bytes broadcast), the aggregation through an `8 x 32` tile over groups
//!   of 4 points interleaved per 32-bit lane (u8 weights broadcast).
//! * SSE2 (every other x86-64): `pmaddwd` on 16-bit lanes, the features
//!   sign-extended (8 per instruction).
//! * Portable Rust elsewhere (Cortex-M, AArch64): plain loops in `i32`.
//!
//! No function here allocates or panics; bad lengths or out-of-range
//! operands are [`Error::BadGraph`].

use crate::error::{Error, Result};
use crate::format::ALIGN;
#[cfg(target_arch = "x86_64")]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;
#[cfg(target_arch = "x86_64")]
use crate::{bytes::cast_mut, kernels::int8::gemm_i8_i32};

/// Largest value of the 15-bit soft assignment [`aggregate`] takes.
pub const A_MAX: u16 = 32767;

/// Most points [`aggregate`] (and [`super::netvlad_i8`]) accept: each 8-bit
/// plane of the VNNI path then sums exactly in `i32`
/// (`255 * 128 * 2^16 < 2^31`).
pub const MAX_POINTS: usize = 1 << 16;

/// Largest magnitude of the weights [`logits`] takes for `c` channels:
/// `min(32639, (2^31 - 1) / (128 c))`, so that `c` products with int8
/// features sum exactly in `i32`, and the high plane `(w + 128) >> 8` of the
/// VNNI path stays in `-127 ..= 127` (32639 = 127 * 257). 16383 for 1024
/// channels; 0 beyond 2^24 channels.
pub fn weight_limit(c: usize) -> i16 {
    let bound = (i32::MAX as usize) / 128 / c.max(1);
    bound.min(32639) as i16
}

fn align_up(bytes: usize) -> Option<usize> {
    bytes.checked_add(ALIGN - 1).map(|b| b / ALIGN * ALIGN)
}

/// Bytes of scratch [`logits`] needs for `n` points, `c` channels and `k`
/// clusters (`None` on overflow): what the VNNI paths need (the packed
/// weight planes and the row sums of `q`, or the plane matrix of the int8
/// GEMM), the same on every target.
pub fn logits_scratch_bytes(n: usize, c: usize, k: usize) -> Option<usize> {
    let k2 = k.checked_mul(2)?;
    let panel = align_up(k2.checked_mul(c.div_ceil(4))?.checked_mul(4)?)?;
    let tiled = panel.checked_add(n.checked_mul(4)?)?;
    let gemm = align_up(k2.checked_mul(c)?)?.checked_add(k2.checked_mul(4)?)?;
    Some(tiled.max(gemm))
}

/// `out[i * 2k + j] = sum_ch q[i][ch] * w[j][ch]` for `i < n`, `j < k`: the
/// exact integer logits of [`super::netvlad_i8`]. `q` is `[n][c]`, `w` is
/// `[k][c]` with every `|w| <= weight_limit(c)`, `out` is `[n][2k]` (the
/// second half of each row is the VNNI path's working space, left
/// unspecified); `scratch` holds [`logits_scratch_bytes`] bytes (16-byte
/// aligned). With VNNI and `k` a multiple of 16, tiles of 12 points x 32
/// planes run over weights packed per 4 channels (see `vnni_logits`);
/// with VNNI and another `k`, both planes go through
/// [`crate::kernels::int8::gemm_i8_i32`].
/// Bit-identical to [`logits_reference`]. Bad lengths or a weight beyond the
/// limit are [`Error::BadGraph`].
#[allow(clippy::too_many_arguments)]
pub fn logits(
    kernels: Kernels,
    n: usize,
    c: usize,
    k: usize,
    q: &[i8],
    w: &[i16],
    scratch: &mut [u8],
    out: &mut [i32],
) -> Result<()> {
    check_logits(n, c, k, q, w, out)?;
    let need = logits_scratch_bytes(n, c, k).ok_or(Error::BadGraph)?;
    let scratch = scratch.get_mut(..need).ok_or(Error::BadGraph)?;
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Vnni => {
            // SAFETY: `kernels` proves that the CPU supports AVX-512 F, BW
            // and VNNI.
            unsafe { logits_vnni(kernels, n, c, k, q, w, scratch, out) }?
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 | Isa::Avx2Fma | Isa::Avx512 => sse2::logits(n, c, k, q, w, out),
        _ => {
            let _ = scratch;
            logits_portable(c, k, q, w, out);
        }
    }
    Ok(())
}

/// The VNNI [`logits`] (shapes checked by the caller): tiled for `k` a
/// multiple of 16, else two int8 planes through the int8 GEMM.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn logits_vnni(
    kernels: Kernels,
    n: usize,
    c: usize,
    k: usize,
    q: &[i8],
    w: &[i16],
    scratch: &mut [u8],
    out: &mut [i32],
) -> Result<()> {
    if k.is_multiple_of(16) {
        return vnni_logits::logits(n, c, k, q, w, scratch, out);
    }
    // Two int8 planes, `w = 256 * hi + lo` (`hi` rows first), through
    // the int8 GEMM: out[i][j] = H, out[i][k + j] = L, then
    // 256 * H + L, which cannot overflow (the weight limit).
    let (planes, zeros) = scratch.split_at_mut(align_up(2 * k * c).ok_or(Error::BadGraph)?);
    let planes: &mut [i8] = cast_mut::<i8>(planes)?
        .get_mut(..2 * k * c)
        .ok_or(Error::BadGraph)?;
    let (hi, lo) = planes.split_at_mut(k * c);
    for ((h, l), &v) in hi.iter_mut().zip(lo.iter_mut()).zip(w) {
        let high = (i32::from(v) + 128) >> 8;
        *h = high as i8;
        *l = (i32::from(v) - 256 * high) as i8;
    }
    let zeros: &mut [i32] = cast_mut(zeros.get_mut(..2 * k * 4).ok_or(Error::BadGraph)?)?;
    zeros.fill(0);
    gemm_i8_i32(kernels, n, c, 2 * k, q, planes, zeros, out)?;
    for row in out.chunks_exact_mut(2 * k) {
        let (h, l) = row.split_at_mut(k);
        h.iter_mut()
            .zip(l.iter())
            .for_each(|(h, &l)| *h = h.wrapping_mul(256).wrapping_add(l));
    }
    Ok(())
}

/// The portable [`logits`] (shapes checked by the caller): one `i32` dot
/// product per output, which LLVM vectorises.
fn logits_portable(c: usize, k: usize, q: &[i8], w: &[i16], out: &mut [i32]) {
    for (x, o) in q.chunks_exact(c).zip(out.chunks_exact_mut(2 * k)) {
        for (o, wr) in o.iter_mut().zip(w.chunks_exact(c)) {
            *o = x.iter().zip(wr).fold(0i32, |s, (&a, &b)| {
                s.wrapping_add(i32::from(a) * i32::from(b))
            });
        }
    }
}

/// The tiled VNNI [`logits`] (`k` a multiple of 16).
///
/// The weights are packed as `panel[quad][plane][4]` bytes: plane `p < k` is
/// the high byte `(w + 128) >> 8` of cluster `p`, plane `k + p` the low byte
/// `w - 256 * high`, each plus 128 as u8 (0 past `c` channels: value -128,
/// matched by zero features), 4 channels per 32-bit lane. A tile of 12
/// points x 32 planes (24 accumulators) broadcasts 4 feature bytes of each
/// point against 2 vectors of the panel, so no horizontal sums are needed;
/// the 12 rows stay in L1 while the 4 plane blocks of 32 pass. The offset of
/// 128 adds `128 * sum_ch q[i][ch]` to every sum, subtracted per row.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::incompatible_msrv)]
mod vnni_logits {
    use super::{align_up, Error, Result};
    use crate::bytes::cast_mut;
    use core::arch::x86_64::{
        __m512i, _mm512_dpbusd_epi32, _mm512_loadu_si512, _mm512_set1_epi32, _mm512_setzero_si512,
        _mm512_storeu_si512,
    };

    /// Points per tile.
    const R: usize = 12;
    /// Planes per tile (two vectors).
    const P: usize = 32;

    /// See the module documentation; shapes checked by the caller.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub fn logits(
        n: usize,
        c: usize,
        k: usize,
        q: &[i8],
        w: &[i16],
        scratch: &mut [u8],
        out: &mut [i32],
    ) -> Result<()> {
        let quads = c.div_ceil(4);
        let k2 = 2 * k;
        let (panel, rest) = scratch
            .split_at_mut_checked(align_up(quads * k2 * 4).ok_or(Error::BadGraph)?)
            .ok_or(Error::BadGraph)?;
        let panel = panel.get_mut(..quads * k2 * 4).ok_or(Error::BadGraph)?;
        let sums: &mut [i32] = cast_mut(rest.get_mut(..n * 4).ok_or(Error::BadGraph)?)?;
        panel.fill(128);
        for (j, row) in w.chunks_exact(c).enumerate().take(k) {
            for (ch, &v) in row.iter().enumerate() {
                let high = (i32::from(v) + 128) >> 8;
                let low = i32::from(v) - 256 * high;
                let at = |plane: usize| ((ch / 4) * k2 + plane) * 4 + ch % 4;
                if let Some(d) = panel.get_mut(at(j)) {
                    *d = (high + 128) as u8;
                }
                if let Some(d) = panel.get_mut(at(k + j)) {
                    *d = (low + 128) as u8;
                }
            }
        }
        for (s, row) in sums.iter_mut().zip(q.chunks_exact(c)) {
            *s = row.iter().fold(0i32, |s, &x| s.wrapping_add(i32::from(x)));
        }
        let mut i0 = 0;
        while i0 < n {
            if i0 + R <= n {
                tiles::<R>(i0, c, k, q, panel, sums, out);
                i0 += R;
            } else {
                tiles::<1>(i0, c, k, q, panel, sums, out);
                i0 += 1;
            }
        }
        for row in out.chunks_exact_mut(k2) {
            let (h, l) = row.split_at_mut(k);
            h.iter_mut()
                .zip(l.iter())
                .for_each(|(h, &l)| *h = h.wrapping_mul(256).wrapping_add(l));
        }
        Ok(())
    }

    /// Rows `i0 .. i0 + RR` of `out`, every plane: `out[i][p] = sum_ch
    /// q[i][ch] * plane_p[ch]` (wrapping).
    #[inline(never)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    fn tiles<const RR: usize>(
        i0: usize,
        c: usize,
        k: usize,
        q: &[i8],
        panel: &[u8],
        sums: &[i32],
        out: &mut [i32],
    ) {
        let (quads, full, k2) = (c.div_ceil(4), c / 4, 2 * k);
        if (i0 + RR) * c > q.len()
            || panel.len() < quads * k2 * 4
            || (i0 + RR) * k2 > out.len()
            || i0 + RR > sums.len()
            || k2 % P != 0
        {
            return;
        }
        // The last partial group of 4 channels of each row, zero padded.
        let tail: [i32; RR] = core::array::from_fn(|r| {
            let mut t = [0u8; 4];
            let row = q.get((i0 + r) * c..(i0 + r + 1) * c).unwrap_or(&[]);
            for (d, &x) in t.iter_mut().zip(row.iter().skip(4 * full)) {
                *d = x as u8;
            }
            i32::from_le_bytes(t)
        });
        for p0 in (0..k2).step_by(P) {
            // SAFETY: the `avx512f`, `avx512bw` and `avx512vnni` target
            // features are enabled on this function (its callers prove them).
            // Rows `i0 .. i0 + RR` of `q` lie inside `q` (checked above);
            // the 4-byte unaligned reads at `(i0 + r) * c + 4 * g` for
            // `g < full` end at most at `(i0 + r) * c + c`. The two 64-byte
            // loads of the panel at `(g * k2 + p0) * 4` end at
            // `(g * k2 + p0 + 32) * 4 <= quads * k2 * 4 <= panel.len()`
            // (`p0 + 32 <= k2`, `k2 % 32 == 0`). The stores write 32 `i32`s
            // at `(i0 + r) * k2 + p0`, inside `out` (checked above).
            unsafe {
                let mut acc = [[_mm512_setzero_si512(); 2]; RR];
                for g in 0..quads {
                    let wp = panel.as_ptr().add((g * k2 + p0) * 4);
                    let w0 = _mm512_loadu_si512(wp.cast());
                    let w1 = _mm512_loadu_si512(wp.add(64).cast());
                    for (r, (acc_r, &t)) in acc.iter_mut().zip(&tail).enumerate() {
                        let x = if g < full {
                            q.as_ptr()
                                .add((i0 + r) * c + 4 * g)
                                .cast::<i32>()
                                .read_unaligned()
                        } else {
                            t
                        };
                        let x = _mm512_set1_epi32(x);
                        acc_r[0] = _mm512_dpbusd_epi32(acc_r[0], w0, x);
                        acc_r[1] = _mm512_dpbusd_epi32(acc_r[1], w1, x);
                    }
                }
                for (r, acc_r) in acc.iter().enumerate() {
                    let corr =
                        _mm512_set1_epi32(sums.as_ptr().add(i0 + r).read().wrapping_mul(128));
                    let d = out.as_mut_ptr().add((i0 + r) * k2 + p0);
                    _mm512_storeu_si512(d.cast(), sub(acc_r[0], corr));
                    _mm512_storeu_si512(d.add(16).cast(), sub(acc_r[1], corr));
                }
            }
        }
    }

    /// `a - b` lane-wise (wrapping).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    fn sub(a: __m512i, b: __m512i) -> __m512i {
        core::arch::x86_64::_mm512_sub_epi32(a, b)
    }
}

/// Scalar reference of [`logits`]: one sum per output, over the channels in
/// order. Same arguments (no scratch), checks and errors; meant for tests.
pub fn logits_reference(
    n: usize,
    c: usize,
    k: usize,
    q: &[i8],
    w: &[i16],
    out: &mut [i32],
) -> Result<()> {
    check_logits(n, c, k, q, w, out)?;
    for (i, row) in out.chunks_exact_mut(2 * k).enumerate() {
        for (j, o) in row.iter_mut().take(k).enumerate() {
            let mut s = 0i32;
            for ch in 0..c {
                let x = q.get(i * c + ch).copied().unwrap_or(0);
                let v = w.get(j * c + ch).copied().unwrap_or(0);
                s = s.wrapping_add(i32::from(x) * i32::from(v));
            }
            *o = s;
        }
    }
    Ok(())
}

fn check_logits(n: usize, c: usize, k: usize, q: &[i8], w: &[i16], out: &[i32]) -> Result<()> {
    let limit = weight_limit(c);
    let ok = Some(q.len()) == n.checked_mul(c)
        && Some(w.len()) == k.checked_mul(c)
        && Some(out.len()) == k.checked_mul(2).and_then(|k2| k2.checked_mul(n))
        && w.iter().all(|&v| (-limit..=limit).contains(&v));
    if ok {
        Ok(())
    } else {
        Err(Error::BadGraph)
    }
}

/// Points per block of the VNNI aggregation (in groups of 4) and of the
/// SSE2 one (in pairs): 256 for both.
const BLOCK_POINTS: usize = 256;

/// Columns per strip of the VNNI aggregation.
const STRIP: usize = 32;

/// Bytes of scratch [`aggregate`] needs for `n` points, `c` channels and `k`
/// clusters (`None` on overflow): what the VNNI path needs (the i32 sums of
/// both planes, and one block of interleaved features, interleaved
/// assignment and assignment planes) or the SSE2 path needs (one block of
/// paired features and assignment), whichever is more. The same on every
/// target, so a blob planned on a host runs on a device.
pub fn aggregate_scratch_bytes(n: usize, c: usize, k: usize) -> Option<usize> {
    let rows = n.min(BLOCK_POINTS).div_ceil(4).checked_mul(4)?;
    let k2 = k.checked_mul(2)?;
    let vnni = [
        align_up(k2.checked_mul(c)?.checked_mul(4)?)?,
        align_up(rows.checked_mul(c / STRIP * STRIP)?)?,
        align_up(rows.checked_mul(k2)?)?,
        rows.checked_mul(k2)?,
    ]
    .iter()
    .try_fold(0usize, |a, &b| a.checked_add(b))?;
    let pairs = n.min(BLOCK_POINTS).div_ceil(2);
    let sse2 = align_up(pairs.checked_mul(4)?.checked_mul(c / 8 * 8)?)?
        .checked_add(pairs.checked_mul(4)?.checked_mul(k)?)?;
    Some(vnni.max(sse2))
}

fn check_aggregate(n: usize, c: usize, k: usize, a: &[u16], q: &[i8], s: &[i64]) -> Result<()> {
    let ok = n <= MAX_POINTS
        && Some(a.len()) == n.checked_mul(k)
        && Some(q.len()) == n.checked_mul(c)
        && Some(s.len()) == k.checked_mul(c)
        && a.iter().all(|&v| v <= A_MAX);
    if ok {
        Ok(())
    } else {
        Err(Error::BadGraph)
    }
}

/// `s[j][ch] = sum_i a[i][j] * q[i][ch]` for `j < k`, `ch < c`, exact: the
/// aggregation of [`super::netvlad_i8`]. `a` is the soft assignment `[n][k]`
/// (each at most [`A_MAX`]), `q` the int8 features `[n][c]`, `s` is `[k][c]`;
/// `scratch` holds [`aggregate_scratch_bytes`] bytes (16-byte aligned).
///
/// VNNI: blocks of 256 points are read once, row by row, into
/// copies interleaved 4 points per 32-bit lane (every whole strip of 32
/// columns, and both u8 planes of the assignment), over which `8 x 32` tiles
/// accumulate each plane's sums in `i32`. SSE2: blocks of 256 points in
/// pairs, `pmaddwd` of a pair of features against a pair of weights, each
/// block's `i32` sums added into `s`. Other columns and clusters, and other
/// targets, run the portable kernel. Bit-identical to
/// [`aggregate_reference`]. Bad lengths, an assignment above [`A_MAX`] or
/// `n > MAX_POINTS` are [`Error::BadGraph`].
#[allow(clippy::too_many_arguments)]
pub fn aggregate(
    kernels: Kernels,
    n: usize,
    c: usize,
    k: usize,
    a: &[u16],
    q: &[i8],
    scratch: &mut [u8],
    s: &mut [i64],
) -> Result<()> {
    check_aggregate(n, c, k, a, q, s)?;
    let need = aggregate_scratch_bytes(n, c, k).ok_or(Error::BadGraph)?;
    let scratch = scratch.get_mut(..need).ok_or(Error::BadGraph)?;
    s.fill(0);
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512Vnni => {
            // SAFETY: `kernels` proves that the CPU supports AVX-512 F, BW
            // and VNNI.
            let full = unsafe { vnni::aggregate(n, c, k, a, q, scratch, s) }?;
            portable(a, q, (n, c, k), (0, n), (full.0, c), (0, k), s);
            portable(a, q, (n, c, k), (0, n), (0, full.0), (full.1, k), s);
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Sse2 | Isa::Avx2Fma | Isa::Avx512 => {
            let full = sse2::aggregate(n, c, k, a, q, scratch, s)?;
            portable(a, q, (n, c, k), (0, n), (full, c), (0, k), s);
        }
        _ => {
            let _ = scratch;
            portable(a, q, (n, c, k), (0, n), (0, c), (0, k), s);
        }
    }
    Ok(())
}

/// Scalar reference of [`aggregate`]: one `i64` sum per output, over the
/// points in order. Same arguments (no scratch), checks and errors; meant for
/// tests.
pub fn aggregate_reference(
    n: usize,
    c: usize,
    k: usize,
    a: &[u16],
    q: &[i8],
    s: &mut [i64],
) -> Result<()> {
    check_aggregate(n, c, k, a, q, s)?;
    for (j, row) in s.chunks_exact_mut(c).enumerate() {
        for (ch, out) in row.iter_mut().enumerate() {
            let mut acc = 0i64;
            for i in 0..n {
                let w = a.get(i * k + j).copied().unwrap_or(0);
                let x = q.get(i * c + ch).copied().unwrap_or(0);
                acc += i64::from(w) * i64::from(x);
            }
            *out = acc;
        }
    }
    Ok(())
}

/// Columns per block of the portable aggregation.
const CB: usize = 64;

/// The portable aggregation, adding into `s` the sums over points
/// `points.0 .. points.1`, columns `cols.0 .. cols.1` and clusters
/// `clusters.0 .. clusters.1` (`dims` = `(n, c, k)`, shapes checked by the
/// caller): blocks of [`CB`] columns, whose `i32` accumulator rows stay in
/// L1 while up to 256 points pass (`256 * 32767 * 128 < 2^31`), then added
/// to `s`.
fn portable(
    a: &[u16],
    q: &[i8],
    dims: (usize, usize, usize),
    points: (usize, usize),
    cols: (usize, usize),
    clusters: (usize, usize),
    s: &mut [i64],
) {
    let (_, c, k) = dims;
    let (j0, j1) = clusters;
    if j0 >= j1 {
        return;
    }
    let mut acc = [[0i32; CB]; 8];
    let mut b0 = cols.0;
    while b0 < cols.1 {
        let b1 = (b0 + CB).min(cols.1);
        let w = b1 - b0;
        let mut i0 = points.0;
        while i0 < points.1 {
            let i1 = (i0 + 256).min(points.1);
            let mut g0 = j0;
            while g0 < j1 {
                let g1 = (g0 + 8).min(j1);
                for row in acc.iter_mut() {
                    row.fill(0);
                }
                for i in i0..i1 {
                    let (Some(x), Some(wts)) =
                        (q.get(i * c + b0..i * c + b1), a.get(i * k + g0..i * k + g1))
                    else {
                        continue;
                    };
                    for (row, &wt) in acc.iter_mut().zip(wts) {
                        let wt = i32::from(wt);
                        for (d, &v) in row.iter_mut().zip(x) {
                            // |wt * v| <= 32767 * 128: 256 of them fit i32.
                            *d += wt * i32::from(v);
                        }
                    }
                }
                for (j, row) in (g0..g1).zip(acc.iter()) {
                    if let Some(d) = s.get_mut(j * c + b0..j * c + b1) {
                        d.iter_mut()
                            .zip(row.iter().take(w))
                            .for_each(|(d, &v)| *d += i64::from(v));
                    }
                }
                g0 = g1;
            }
            i0 = i1;
        }
        b0 = b1;
    }
}

/// SSE2 kernels (every x86-64 without AVX-512 VNNI).
#[cfg(target_arch = "x86_64")]
mod sse2 {
    use super::{Error, Result, BLOCK_POINTS};
    use crate::bytes::cast_mut;
    use core::arch::x86_64::{
        __m128i, _mm_add_epi32, _mm_loadl_epi64, _mm_loadu_si128, _mm_madd_epi16, _mm_set1_epi32,
        _mm_setzero_si128, _mm_srai_epi16, _mm_storeu_si128, _mm_unpackhi_epi8, _mm_unpacklo_epi8,
    };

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
            _mm_srai_epi16::<8>(_mm_unpacklo_epi8(x, x))
        }
    }

    /// The 4 lanes of `v`, summed (wrapping).
    #[inline(always)]
    fn hsum(v: __m128i) -> i32 {
        let mut lanes = [0i32; 4];
        // SAFETY: SSE2; the store writes the 16 bytes of `lanes`.
        unsafe { _mm_storeu_si128(lanes.as_mut_ptr().cast(), v) };
        lanes.iter().fold(0i32, |s, &x| s.wrapping_add(x))
    }

    /// `out[r][cc] = sum_p x[r][p] * w[cc][p]` over `p < c` for rows of
    /// `c` features and `c` weights (wrapping); rows shorter than `c` give
    /// zeros.
    #[inline(always)]
    fn tile<const R: usize, const C: usize>(
        x: [&[i8]; R],
        w: [&[i16]; C],
        c: usize,
    ) -> [[i32; C]; R] {
        let mut out = [[0i32; C]; R];
        if x.iter().any(|r| r.len() < c) || w.iter().any(|r| r.len() < c) {
            return out;
        }
        let full = c / 8 * 8;
        // SAFETY: SSE2 is part of x86-64. Every row holds at least `c`
        // elements (checked above); the loads read elements `p .. p + 8`
        // with `p + 8 <= full <= c` (8 bytes of `x`, 16 of `w`, unaligned).
        unsafe {
            let mut acc = [[_mm_setzero_si128(); C]; R];
            let mut p = 0;
            while p < full {
                let xv: [__m128i; R] = core::array::from_fn(|r| load8(x[r].as_ptr().add(p)));
                for (cc, wr) in w.iter().enumerate() {
                    let wv = _mm_loadu_si128(wr.as_ptr().add(p).cast());
                    for (acc_r, xr) in acc.iter_mut().zip(&xv) {
                        acc_r[cc] = _mm_add_epi32(acc_r[cc], _mm_madd_epi16(*xr, wv));
                    }
                }
                p += 8;
            }
            for ((o_r, acc_r), xr) in out.iter_mut().zip(&acc).zip(&x) {
                for ((o, &v), wr) in o_r.iter_mut().zip(acc_r).zip(&w) {
                    let mut s = hsum(v);
                    for (&a, &b) in xr.iter().zip(wr.iter()).take(c).skip(full) {
                        s = s.wrapping_add(i32::from(a) * i32::from(b));
                    }
                    *o = s;
                }
            }
        }
        out
    }

    /// [`super::logits`] with `pmaddwd`: tiles of 3 rows x 4 clusters (12
    /// accumulators), the last rows one at a time.
    pub fn logits(n: usize, c: usize, k: usize, q: &[i8], w: &[i16], out: &mut [i32]) {
        let row = |i: usize| q.get(i * c..(i + 1) * c).unwrap_or(&[]);
        let wrow = |j: usize| w.get(j * c..(j + 1) * c).unwrap_or(&[]);
        let mut i0 = 0;
        while i0 < n {
            let rows = if i0 + 3 <= n { 3 } else { 1 };
            let mut j0 = 0;
            while j0 < k {
                let cols = if j0 + 4 <= k { 4 } else { 1 };
                let mut put = |r: usize, cc: usize, v: i32| {
                    if let Some(o) = out.get_mut((i0 + r) * 2 * k + j0 + cc) {
                        *o = v;
                    }
                };
                match (rows, cols) {
                    (3, 4) => {
                        let t = tile::<3, 4>(
                            [row(i0), row(i0 + 1), row(i0 + 2)],
                            [wrow(j0), wrow(j0 + 1), wrow(j0 + 2), wrow(j0 + 3)],
                            c,
                        );
                        for (r, tr) in t.iter().enumerate() {
                            for (cc, &v) in tr.iter().enumerate() {
                                put(r, cc, v);
                            }
                        }
                    }
                    (3, _) => {
                        let t = tile::<3, 1>([row(i0), row(i0 + 1), row(i0 + 2)], [wrow(j0)], c);
                        for (r, tr) in t.iter().enumerate() {
                            put(r, 0, tr[0]);
                        }
                    }
                    (_, 4) => {
                        let [t] = tile::<1, 4>(
                            [row(i0)],
                            [wrow(j0), wrow(j0 + 1), wrow(j0 + 2), wrow(j0 + 3)],
                            c,
                        );
                        for (cc, &v) in t.iter().enumerate() {
                            put(0, cc, v);
                        }
                    }
                    _ => {
                        let [[v]] = tile::<1, 1>([row(i0)], [wrow(j0)], c);
                        put(0, 0, v);
                    }
                }
                j0 += cols;
            }
            i0 += rows;
        }
    }

    /// Clusters per aggregation tile (12 accumulators with 8 columns).
    const J: usize = 6;

    /// The SSE2 aggregation of the first `c / 8 * 8` columns (returned), all
    /// points and clusters, added into `s`: per block of up to 256 points
    /// (128 pairs), the features of every group of 8 columns are paired,
    /// sign-extended (`[pair][group][16]` i16 in `scratch`) and the
    /// assignment paired (`(a[2p][j], a[2p + 1][j])` as one 32-bit word),
    /// then a `6 x 8` tile sums `pmaddwd` products over the block's pairs in
    /// `i32` (`256 * 32767 * 128 < 2^31`) and adds them to `s`.
    pub fn aggregate(
        n: usize,
        c: usize,
        k: usize,
        a: &[u16],
        q: &[i8],
        scratch: &mut [u8],
        s: &mut [i64],
    ) -> Result<usize> {
        let groups = c / 8;
        let pairs_max = n.min(BLOCK_POINTS).div_ceil(2);
        let (xp, rest) = scratch
            .split_at_mut_checked(
                super::align_up(pairs_max * 4 * groups * 8).ok_or(Error::BadGraph)?,
            )
            .ok_or(Error::BadGraph)?;
        let xp: &mut [i16] = cast_mut(xp)?;
        let ap: &mut [u32] = cast_mut(rest.get_mut(..pairs_max * 4 * k).ok_or(Error::BadGraph)?)?;
        if groups == 0 {
            return Ok(0);
        }
        let mut b0 = 0;
        while b0 < n {
            let b1 = (b0 + BLOCK_POINTS).min(n);
            let pairs = (b1 - b0).div_ceil(2);
            // Pair the features (zero past n) and the assignment.
            for p in 0..pairs {
                let (i, i2) = (b0 + 2 * p, b0 + 2 * p + 1);
                let r0 = q.get(i * c..(i + 1) * c).unwrap_or(&[]);
                let r1 = if i2 < b1 {
                    q.get(i2 * c..(i2 + 1) * c).unwrap_or(&[])
                } else {
                    &[]
                };
                let dst = xp
                    .get_mut(p * groups * 16..(p + 1) * groups * 16)
                    .unwrap_or(&mut []);
                if r0.len() < groups * 8 || dst.len() < groups * 16 {
                    continue;
                }
                for g in 0..groups {
                    // SAFETY: SSE2 is part of x86-64. `r0` (and `r1` when
                    // not empty) holds `groups * 8` bytes or more (checked
                    // above / taken whole), read 8 at `8 * g`; `dst` holds
                    // `groups * 16` i16, written 16 at `16 * g` (unaligned).
                    unsafe {
                        let x0 = _mm_loadl_epi64(r0.as_ptr().add(8 * g).cast());
                        let x1 = if r1.len() >= groups * 8 {
                            _mm_loadl_epi64(r1.as_ptr().add(8 * g).cast())
                        } else {
                            _mm_setzero_si128()
                        };
                        let x = _mm_unpacklo_epi8(x0, x1);
                        let lo = _mm_srai_epi16::<8>(_mm_unpacklo_epi8(x, x));
                        let hi = _mm_srai_epi16::<8>(_mm_unpackhi_epi8(x, x));
                        let d = dst.as_mut_ptr().add(16 * g);
                        _mm_storeu_si128(d.cast(), lo);
                        _mm_storeu_si128(d.add(8).cast(), hi);
                    }
                }
                let w0 = a.get(i * k..(i + 1) * k).unwrap_or(&[]);
                let w1 = if i2 < b1 {
                    a.get(i2 * k..(i2 + 1) * k).unwrap_or(&[])
                } else {
                    &[]
                };
                for (j, d) in ap.iter_mut().skip(p * k).take(k).enumerate() {
                    let lo = u32::from(w0.get(j).copied().unwrap_or(0));
                    let hi = u32::from(w1.get(j).copied().unwrap_or(0));
                    *d = lo | hi << 16;
                }
            }
            let mut j0 = 0;
            while j0 < k {
                let jn = J.min(k - j0);
                for g in 0..groups {
                    let acc = block_tile(xp, ap, pairs, groups, g, k, j0, jn);
                    for (jj, lanes) in acc.iter().enumerate().take(jn) {
                        let at = (j0 + jj) * c + 8 * g;
                        if let Some(d) = s.get_mut(at..at + 8) {
                            d.iter_mut()
                                .zip(lanes)
                                .for_each(|(d, &v)| *d += i64::from(v));
                        }
                    }
                }
                j0 += jn;
            }
            b0 = b1;
        }
        Ok(groups * 8)
    }

    /// The `i32` sums of one block for clusters `j0 .. j0 + jn` (`jn <= J`)
    /// and the 8 columns of group `g`: `[cluster][column]`.
    #[inline(never)]
    #[allow(clippy::too_many_arguments)]
    fn block_tile(
        xp: &[i16],
        ap: &[u32],
        pairs: usize,
        groups: usize,
        g: usize,
        k: usize,
        j0: usize,
        jn: usize,
    ) -> [[i32; 8]; J] {
        let mut out = [[0i32; 8]; J];
        if jn > J
            || j0 + jn > k
            || xp.len() < pairs * groups * 16
            || ap.len() < pairs * k
            || g >= groups
        {
            return out;
        }
        // SAFETY: SSE2 is part of x86-64. For `p < pairs`, the two 16-byte
        // loads read `xp[(p * groups + g) * 16 .. + 16]`, inside `xp`
        // (`g < groups`); the word `ap[p * k + j0 + jj]` has
        // `j0 + jj < j0 + jn <= k`, inside `ap` (checked above); the
        // stores write 16 bytes into each half of an `[i32; 8]`.
        unsafe {
            let mut acc = [[_mm_setzero_si128(); 2]; J];
            for p in 0..pairs {
                let x = xp.as_ptr().add((p * groups + g) * 16);
                let x0 = _mm_loadu_si128(x.cast());
                let x1 = _mm_loadu_si128(x.add(8).cast());
                let w = ap.as_ptr().add(p * k + j0);
                for (jj, acc_j) in acc.iter_mut().enumerate().take(jn) {
                    let wv = _mm_set1_epi32(*w.add(jj) as i32);
                    acc_j[0] = _mm_add_epi32(acc_j[0], _mm_madd_epi16(x0, wv));
                    acc_j[1] = _mm_add_epi32(acc_j[1], _mm_madd_epi16(x1, wv));
                }
            }
            for (o, acc_j) in out.iter_mut().zip(&acc) {
                _mm_storeu_si128(o.as_mut_ptr().cast(), acc_j[0]);
                _mm_storeu_si128(o.as_mut_ptr().add(4).cast(), acc_j[1]);
            }
        }
        out
    }
}

/// AVX-512 VNNI kernels of [`aggregate`].
// The AVX-512 intrinsics are stable since Rust 1.89, the MSRV.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::incompatible_msrv)]
mod vnni {
    use super::{align_up, Error, Result, BLOCK_POINTS, STRIP};
    use crate::bytes::cast_mut;
    use core::arch::x86_64::{
        __m128i, __m512i, _mm512_dpbusd_epi32, _mm512_loadu_si512, _mm512_set1_epi32,
        _mm512_storeu_si512, _mm_loadu_si128, _mm_setzero_si128, _mm_storeu_si128,
        _mm_unpackhi_epi16, _mm_unpackhi_epi8, _mm_unpacklo_epi16, _mm_unpacklo_epi8,
    };

    /// Planes per tile.
    const KG: usize = 8;

    /// The VNNI aggregation of the whole strips of 32 columns and the first
    /// `2k / 8 * 8` planes, i.e. clusters `0 .. k_done` (returned with the
    /// columns done, `(strips * 32, k_done)`), added into `s`. Plane `2j` is
    /// the high byte `a >> 8` of cluster `j`, plane `2j + 1` the low byte;
    /// each plane's sums over all points fit `i32` (`n <= MAX_POINTS`) and
    /// are combined as `256 * high + low` at the end.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub fn aggregate(
        n: usize,
        c: usize,
        k: usize,
        a: &[u16],
        q: &[i8],
        scratch: &mut [u8],
        s: &mut [i64],
    ) -> Result<(usize, usize)> {
        let strips = c / STRIP;
        let k2 = 2 * k;
        let planes = k2 / KG * KG;
        let k_done = planes / 2;
        if strips == 0 || planes == 0 {
            return Ok((0, 0));
        }
        let rows_max = n.min(BLOCK_POINTS).div_ceil(4) * 4;
        let (stage, rest) = scratch
            .split_at_mut_checked(align_up(k2 * c * 4).ok_or(Error::BadGraph)?)
            .ok_or(Error::BadGraph)?;
        let (xpack, rest) = rest
            .split_at_mut_checked(align_up(rows_max * strips * STRIP).ok_or(Error::BadGraph)?)
            .ok_or(Error::BadGraph)?;
        let (apack, rest) = rest
            .split_at_mut_checked(align_up(rows_max * k2).ok_or(Error::BadGraph)?)
            .ok_or(Error::BadGraph)?;
        let abytes = rest.get_mut(..rows_max * k2).ok_or(Error::BadGraph)?;
        let stage: &mut [i32] = cast_mut(stage)?;
        stage.fill(0);
        let quads = n.div_ceil(4);
        let block = rows_max / 4;
        let mut b0 = 0;
        while b0 < quads {
            let nb = block.min(quads - b0);
            // The two planes of the block's assignment, interleaved per
            // cluster (`[row][2k]`), then per 4 points.
            for (r, dst) in abytes.chunks_exact_mut(k2).take(4 * nb).enumerate() {
                let i = 4 * b0 + r;
                let src = if i < n {
                    a.get(i * k..(i + 1) * k).unwrap_or(&[])
                } else {
                    &[]
                };
                dst.fill(0);
                for (d, &v) in dst.chunks_exact_mut(2).zip(src) {
                    d[0] = (v >> 8) as u8;
                    d[1] = (v & 255) as u8;
                }
            }
            pack_block(abytes, 4 * nb, k2, 0, nb, 0, apack);
            pack_block(q, n, c, b0, nb, block, xpack);
            for (st, strip) in xpack
                .chunks_exact(block * 4 * STRIP)
                .enumerate()
                .take(strips)
            {
                for p0 in (0..planes).step_by(KG) {
                    tile(nb, k2, p0, apack, strip, st * STRIP, c, stage);
                }
            }
            b0 += nb;
        }
        for (j, row) in s.chunks_exact_mut(c).enumerate().take(k_done) {
            let (Some(hi), Some(lo)) = (
                stage.get(2 * j * c..(2 * j + 1) * c),
                stage.get((2 * j + 1) * c..(2 * j + 2) * c),
            ) else {
                continue;
            };
            for ((d, &h), &l) in row.iter_mut().zip(hi).zip(lo).take(strips * STRIP) {
                *d += i64::from(h) * 256 + i64::from(l);
            }
        }
        Ok((strips * STRIP, k_done))
    }

    /// Interleaves groups of 4 rows `b0 .. b0 + nb` of the byte matrix `x`
    /// (`[n][w]`, rows past `n` read as 0), 4 rows per 32-bit lane, 16
    /// columns at a time with SSE2 byte and word unpacks, reading each row
    /// once, in order.
    ///
    /// With `stride > 0` (the features), only whole strips of [`STRIP`]
    /// columns are packed, strip-major: `pack[(st * stride + g) * 128 +
    /// 4 * col + r] = x[4 * (b0 + g) + r][st * STRIP + col]`. With
    /// `stride == 0` (the assignment planes), all `w` columns
    /// row-group-major: `pack[(g * w + col) * 4 + r] = x[4 * (b0 + g) +
    /// r][col]`, the last `w % 16` columns by scalar code. Does nothing if a
    /// length is short.
    fn pack_block<T: Copy + Into<i32>>(
        x: &[T],
        n: usize,
        w: usize,
        b0: usize,
        nb: usize,
        stride: usize,
        pack: &mut [u8],
    ) {
        let strips = w / STRIP;
        let (cols, need) = if stride > 0 {
            (strips * STRIP, strips * stride * 4 * STRIP)
        } else {
            (w, nb * 4 * w)
        };
        if (stride > 0 && nb > stride)
            || pack.len() < need
            || x.len() < n * w
            || (b0 + nb) * 4 > n + 3
            || core::mem::size_of::<T>() != 1
        {
            return;
        }
        let dst_of = |g: usize, col: usize| {
            if stride > 0 {
                ((col / STRIP * stride + g) * STRIP + col % STRIP) * 4
            } else {
                (g * w + col) * 4
            }
        };
        for g in 0..nb {
            let rows: [Option<usize>; 4] = core::array::from_fn(|r| {
                let i = 4 * (b0 + g) + r;
                (i < n).then_some(i * w)
            });
            let mut col = 0;
            while col + 16 <= cols {
                let dst = dst_of(g, col);
                // SAFETY: SSE2 is part of x86-64, and `T` is one byte
                // (checked above). A row `i < n` has bytes `i * w + col ..
                // i * w + col + 16` inside `x` (`col + 16 <= w`,
                // `x.len() >= n * w`); the 64 bytes stored from `dst` are the
                // 16 lanes of columns `col .. col + 16` of group `g`, which
                // lie inside the `need <= pack.len()` bytes of the layout
                // (strip-major: 16 consecutive columns of one strip).
                unsafe {
                    let load = |r: usize| -> __m128i {
                        match rows[r] {
                            Some(at) => _mm_loadu_si128(x.as_ptr().add(at + col).cast()),
                            None => _mm_setzero_si128(),
                        }
                    };
                    let (r0, r1, r2, r3) = (load(0), load(1), load(2), load(3));
                    let lo01 = _mm_unpacklo_epi8(r0, r1);
                    let hi01 = _mm_unpackhi_epi8(r0, r1);
                    let lo23 = _mm_unpacklo_epi8(r2, r3);
                    let hi23 = _mm_unpackhi_epi8(r2, r3);
                    let out = [
                        _mm_unpacklo_epi16(lo01, lo23),
                        _mm_unpackhi_epi16(lo01, lo23),
                        _mm_unpacklo_epi16(hi01, hi23),
                        _mm_unpackhi_epi16(hi01, hi23),
                    ];
                    let p = pack.as_mut_ptr().add(dst);
                    for (m, v) in out.iter().enumerate() {
                        _mm_storeu_si128(p.add(16 * m).cast(), *v);
                    }
                }
                col += 16;
            }
            for col in col..cols {
                for (r, row) in rows.iter().enumerate() {
                    let v = row
                        .and_then(|at| x.get(at + col))
                        .map_or(0, |&v| v.into() as u8);
                    if let Some(d) = pack.get_mut(dst_of(g, col) + r) {
                        *d = v;
                    }
                }
            }
        }
    }

    /// `s[p0 + kk][c0 + col] += sum_g sum_r aq[g][p0 + kk][r] *
    /// strip[g][col][r]` (wrapping) for `kk < KG`, `col < STRIP`, `g < nb`,
    /// with `aq` the interleaved `[nb][k][4]` planes and `s` the `[k][c]`
    /// plane sums. Does nothing if a length is short, `p0 + KG > k` or
    /// `c0 + STRIP > c`.
    #[inline(never)]
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    fn tile(
        nb: usize,
        k: usize,
        p0: usize,
        aq: &[u8],
        strip: &[u8],
        c0: usize,
        c: usize,
        s: &mut [i32],
    ) {
        if p0 + KG > k
            || c0 + STRIP > c
            || aq.len() < nb * 4 * k
            || strip.len() < nb * 4 * STRIP
            || s.len() < k * c
        {
            return;
        }
        // SAFETY: the `avx512f`, `avx512bw` and `avx512vnni` target features
        // are enabled on this function (its callers prove them). Row `p0 + kk`
        // of `s` has 32 `i32`s from `(p0 + kk) * c + c0`, inside `s`
        // (`p0 + kk < k`, `c0 + 32 <= c`, `s.len() >= k * c`): two 64-byte
        // unaligned loads and stores each. For `g < nb` the two 64-byte
        // loads read `strip[g * 128 .. g * 128 + 128]`, inside `strip`; the
        // 4-byte unaligned reads of `aq` at `(g * k + p0 + kk) * 4` end at
        // most at `(g * k + k) * 4 <= nb * 4 * k <= aq.len()` (all checked
        // above).
        unsafe {
            let row = |kk: usize| s.as_ptr().add((p0 + kk) * c + c0);
            let mut acc: [[__m512i; 2]; KG] = core::array::from_fn(|kk| {
                [
                    _mm512_loadu_si512(row(kk).cast()),
                    _mm512_loadu_si512(row(kk).add(16).cast()),
                ]
            });
            for g in 0..nb {
                let p = strip.as_ptr().add(g * 4 * STRIP);
                let x0 = _mm512_loadu_si512(p.cast());
                let x1 = _mm512_loadu_si512(p.add(64).cast());
                let a = aq.as_ptr().add((g * k + p0) * 4);
                for (kk, acc_k) in acc.iter_mut().enumerate() {
                    let w = _mm512_set1_epi32(a.add(4 * kk).cast::<i32>().read_unaligned());
                    acc_k[0] = _mm512_dpbusd_epi32(acc_k[0], w, x0);
                    acc_k[1] = _mm512_dpbusd_epi32(acc_k[1], w, x1);
                }
            }
            for (kk, acc_k) in acc.iter().enumerate() {
                let d = s.as_mut_ptr().add((p0 + kk) * c + c0);
                _mm512_storeu_si512(d.cast(), acc_k[0]);
                _mm512_storeu_si512(d.add(16).cast(), acc_k[1]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    use crate::kernels::isa::per_isa;
    use crate::kernels::test_rng::Rng;

    /// A 16-byte aligned byte buffer.
    fn scratch(bytes: usize) -> Vec<u128> {
        vec![0x5A5A_5A5Au128; bytes.div_ceil(16)]
    }

    fn bytes(v: &mut [u128]) -> &mut [u8] {
        let len = v.len() * 16;
        // SAFETY: test-only byte view of a u128 buffer.
        unsafe { core::slice::from_raw_parts_mut(v.as_mut_ptr().cast(), len) }
    }

    fn check_logits_case(
        kernels: Kernels,
        n: usize,
        c: usize,
        k: usize,
        rng: &mut Rng,
        extreme: bool,
    ) {
        let limit = weight_limit(c);
        let q: Vec<i8> = (0..n * c)
            .map(|_| if extreme { -128 } else { rng.next() as i8 })
            .collect();
        let w: Vec<i16> = (0..k * c)
            .map(|_| {
                if extreme {
                    -limit
                } else {
                    (rng.below(2 * limit as usize + 1) as i32 - i32::from(limit)) as i16
                }
            })
            .collect();
        let mut s = scratch(logits_scratch_bytes(n, c, k).unwrap());
        let mut got = vec![0i32; n * 2 * k];
        let mut want = vec![0i32; n * 2 * k];
        let mut port = vec![0i32; n * 2 * k];
        logits(kernels, n, c, k, &q, &w, bytes(&mut s), &mut got).unwrap();
        logits_reference(n, c, k, &q, &w, &mut want).unwrap();
        // The portable kernel too, whatever the variant.
        logits_portable(c, k, &q, &w, &mut port);
        for ((g, r), p) in got
            .chunks_exact(2 * k)
            .zip(want.chunks_exact(2 * k))
            .zip(port.chunks_exact(2 * k))
        {
            assert_eq!(g[..k], r[..k], "{kernels:?} n={n} c={c} k={k}");
            assert_eq!(p[..k], r[..k], "portable n={n} c={c} k={k}");
        }
        if extreme {
            let exact = i64::from(limit) * 128 * c as i64;
            assert!(want.chunks_exact(2 * k).all(|r| i64::from(r[0]) == exact));
        }
    }

    per_isa! {
    fn logits_match_reference_exactly(kernels) {
        let mut rng = Rng(0x1234_5679);
        for &(n, c, k) in &[
            (1, 1, 1),
            (3, 8, 4),
            (4, 9, 5),
            (7, 33, 3),
            (13, 100, 17),
            (64, 1024, 8),
            (5, 1023, 64),
            (30, 1024, 16),
            (13, 130, 32),
            (25, 3, 48),
        ] {
            check_logits_case(kernels, n, c, k, &mut rng, false);
        }
        for _ in 0..40 {
            let (n, c, k) = (1 + rng.below(20), 1 + rng.below(300), 1 + rng.below(20));
            check_logits_case(kernels, n, c, k, &mut rng, false);
        }
        // The largest sums the weight limit allows.
        check_logits_case(kernels, 4, 1024, 8, &mut rng, true);
        check_logits_case(kernels, 14, 1024, 16, &mut rng, true);
        check_logits_case(kernels, 3, 77, 5, &mut rng, true);
    }
    }

    per_isa! {
    fn logits_reject_bad_arguments(kernels) {
        let (n, c, k) = (3, 4, 2);
        let q = vec![1i8; n * c];
        let w = vec![2i16; k * c];
        let mut s = scratch(logits_scratch_bytes(n, c, k).unwrap());
        let mut out = vec![0i32; n * 2 * k];
        let bad = Err(Error::BadGraph);
        assert_eq!(logits(kernels, n, c, k, &q, &w, bytes(&mut s), &mut out), Ok(()));
        assert_eq!(out[..k], [8, 8]);
        assert_eq!(logits(kernels, n, c, k, &q[1..], &w, bytes(&mut s), &mut out), bad);
        assert_eq!(logits(kernels, n, c, k, &q, &w[1..], bytes(&mut s), &mut out), bad);
        assert_eq!(logits(kernels, n, c, k, &q, &w, bytes(&mut s), &mut out[1..]), bad);
        assert_eq!(logits(kernels, n, c, k, &q, &w, &mut [], &mut out), bad);
        let mut big = w.clone();
        big[3] = weight_limit(c).saturating_add(1);
        assert_eq!(logits(kernels, n, c, k, &q, &big, bytes(&mut s), &mut out), bad);
        assert_eq!(logits_reference(n, c, k, &q, &big, &mut out), bad);
        assert_eq!(
            logits(kernels, usize::MAX, c, k, &q, &w, bytes(&mut s), &mut out),
            bad
        );
        assert_eq!(weight_limit(1024), 16383);
        assert_eq!(weight_limit(1), 32639);
        assert_eq!(weight_limit(1 << 25), 0);
        assert_eq!(logits_scratch_bytes(4, usize::MAX, 2), None);
    }
    }

    fn check_aggregate_case(
        kernels: Kernels,
        n: usize,
        c: usize,
        k: usize,
        rng: &mut Rng,
        fill: Option<(u16, i8)>,
    ) {
        let (a, q): (Vec<u16>, Vec<i8>) = match fill {
            Some((w, x)) => (vec![w; n * k], vec![x; n * c]),
            None => (
                (0..n * k).map(|_| (rng.next() % 32768) as u16).collect(),
                (0..n * c).map(|_| rng.next() as i8).collect(),
            ),
        };
        let mut s = scratch(aggregate_scratch_bytes(n, c, k).unwrap());
        let mut got = vec![0x1234i64; k * c];
        let mut want = vec![-7i64; k * c];
        aggregate(kernels, n, c, k, &a, &q, bytes(&mut s), &mut got).unwrap();
        aggregate_reference(n, c, k, &a, &q, &mut want).unwrap();
        assert_eq!(got, want, "{kernels:?} n={n} c={c} k={k}");
        // The portable kernel alone, whatever the variant.
        let mut port = vec![0i64; k * c];
        portable(&a, &q, (n, c, k), (0, n), (0, c), (0, k), &mut port);
        assert_eq!(port, want, "portable n={n} c={c} k={k}");
    }

    per_isa! {
    fn aggregate_matches_reference_exactly(kernels) {
        let mut rng = Rng(0x2545_f491);
        for &(n, c, k) in &[
            (1, 1, 1),
            (4, 32, 4),
            (5, 33, 9),
            (7, 64, 16),
            (64, 96, 64),
            (61, 100, 13),
            (130, 31, 8),
            (257, 160, 24),
            (3, 65, 7),
            (600, 64, 5),
            (513, 8, 64),
        ] {
            check_aggregate_case(kernels, n, c, k, &mut rng, None);
        }
        for _ in 0..60 {
            let (n, c, k) = (1 + rng.below(300), 1 + rng.below(140), 1 + rng.below(20));
            check_aggregate_case(kernels, n, c, k, &mut rng, None);
        }
        // Extremes: the largest products, and the largest sums at the point
        // limit.
        check_aggregate_case(kernels, 37, 70, 9, &mut rng, Some((A_MAX, -128)));
        check_aggregate_case(kernels, MAX_POINTS, 32, 4, &mut rng, Some((A_MAX, -128)));
        check_aggregate_case(kernels, MAX_POINTS - 3, 40, 1, &mut rng, Some((A_MAX, 127)));
    }
    }

    per_isa! {
    fn aggregate_rejects_bad_arguments(kernels) {
        let (n, c, k) = (5, 3, 2);
        let a = vec![1u16; n * k];
        let q = vec![1i8; n * c];
        let mut s = scratch(aggregate_scratch_bytes(n, c, k).unwrap());
        let mut out = vec![0i64; k * c];
        let bad = Err(Error::BadGraph);
        assert_eq!(aggregate(kernels, n, c, k, &a, &q, bytes(&mut s), &mut out), Ok(()));
        assert_eq!(out, [5; 6]);
        assert_eq!(
            aggregate(kernels, n, c, k, &a[1..], &q, bytes(&mut s), &mut out),
            bad
        );
        assert_eq!(
            aggregate(kernels, n, c, k, &a, &q[1..], bytes(&mut s), &mut out),
            bad
        );
        assert_eq!(
            aggregate(kernels, n, c, k, &a, &q, bytes(&mut s), &mut out[1..]),
            bad
        );
        assert_eq!(aggregate(kernels, n, c, k, &a, &q, &mut [], &mut out), bad);
        let mut big = a.clone();
        big[0] = A_MAX + 1;
        assert_eq!(aggregate(kernels, n, c, k, &big, &q, bytes(&mut s), &mut out), bad);
        assert_eq!(aggregate_reference(n, c, k, &big, &q, &mut out), bad);
        assert_eq!(
            aggregate(kernels, usize::MAX, c, k, &a, &q, bytes(&mut s), &mut out),
            bad
        );
        assert_eq!(
            aggregate_reference(MAX_POINTS + 1, 0, 0, &[], &[], &mut []),
            bad
        );
        assert_eq!(aggregate_scratch_bytes(usize::MAX, usize::MAX, 2), None);
    }
    }
}
