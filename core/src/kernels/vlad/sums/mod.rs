//! The two integer contractions of [`super::int8::netvlad_i8`], exact on every
//! path:
//!
//! * [`logits`]: `L[i][j] = sum_ch q[i][ch] * w[j][ch]`, int8 features times
//!   16-bit weights, bounded by [`weight_limit`] so that every sum fits `i32`.
//! * [`aggregate`]: `S[j][ch] = sum_i a[i][j] * q[i][ch]`, the 15-bit soft
//!   assignment times the features, summed in `i64`.
//!
//! Each has a scalar reference ([`logits_reference`], [`aggregate_reference`])
//! and implementations that give the same integers, chosen at run time
//! by the caller's [`Kernels`] (one file each):
//!
//! * AVX-512 VNNI ([`crate::Isa::Avx512Vnni`]; `vnni.rs`, `vnni_logits.rs`): the
//!   16-bit operand is split into
//!   two 8-bit planes (`w = 256 * hi + lo`, `a = 256 * hi + lo`) and each plane
//!   runs through `vpdpbusd` (64 multiply-adds per instruction): the logits
//!   through a `12 x 32` tile over weights packed per 4 channels (feature
//!   bytes broadcast), the aggregation through an `8 x 32` tile over groups
//!   of 4 points interleaved per 32-bit lane (u8 weights broadcast).
//! * SSE2 (the other x86-64 variants; `sse2.rs`): `pmaddwd` on 16-bit
//!   lanes, the features sign-extended (8 per instruction).
//! * NEON (the AArch64 variants; `neon.rs`), the logits only: `smlal` on
//!   16-bit lanes, the features sign-extended (8 per instruction pair); the
//!   aggregation runs the portable loops there.
//! * Portable Rust ([`crate::Isa::Portable`], and Cortex-M): plain loops in
//!   `i32`.
//!
//! No function here allocates or panics; bad lengths or out-of-range
//! operands are [`Error::BadGraph`].

use crate::error::{Error, Result};
use crate::kernels::align::align_up;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;
#[cfg(target_arch = "x86_64")]
use crate::{kernels::bytes::cast_mut, kernels::qgemm::gemm_i8_i32};

/// Largest value of the 15-bit soft assignment [`aggregate`] takes.
pub const A_MAX: u16 = 32767;

/// Most points [`aggregate`] (and [`super::int8::netvlad_i8`]) accept: each 8-bit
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
/// exact integer logits of [`super::int8::netvlad_i8`]. `q` is `[n][c]`, `w` is
/// `[k][c]` with every `|w| <= weight_limit(c)`, `out` is `[n][2k]` (the
/// second half of each row is the VNNI path's working space, left
/// unspecified); `scratch` holds [`logits_scratch_bytes`] bytes (16-byte
/// aligned). With VNNI and `k` a multiple of 16, tiles of 12 points x 32
/// planes run over weights packed per 4 channels (see `vnni_logits`);
/// with VNNI and another `k`, both planes go through
/// [`crate::kernels::qgemm::gemm_i8_i32`].
/// Bit-identical to [`logits_reference`]. Bad lengths, `c` or `k` of 0 or a
/// weight beyond the limit are [`Error::BadGraph`].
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
        #[cfg(target_arch = "aarch64")]
        Isa::Neon | Isa::NeonDot => neon::logits(n, c, k, q, w, out),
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
    // The sizes as `logits_scratch_bytes` checked them (`scratch` holds
    // that many bytes).
    let k2 = k.checked_mul(2).ok_or(Error::BadGraph)?;
    let plane_bytes = k2.checked_mul(c).ok_or(Error::BadGraph)?;
    let (planes, zeros) = scratch
        .split_at_mut_checked(align_up(plane_bytes).ok_or(Error::BadGraph)?)
        .ok_or(Error::BadGraph)?;
    let planes: &mut [i8] = cast_mut::<i8>(planes)?
        .get_mut(..plane_bytes)
        .ok_or(Error::BadGraph)?;
    let (hi, lo) = planes.split_at_mut(k * c);
    for ((h, l), &v) in hi.iter_mut().zip(lo.iter_mut()).zip(w) {
        let high = (i32::from(v) + 128) >> 8;
        *h = high as i8;
        *l = (i32::from(v) - 256 * high) as i8;
    }
    let zero_bytes = k2.checked_mul(4).ok_or(Error::BadGraph)?;
    let zeros: &mut [i32] = cast_mut(zeros.get_mut(..zero_bytes).ok_or(Error::BadGraph)?)?;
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

#[cfg(target_arch = "x86_64")]
mod vnni_logits;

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

/// The checks of [`logits`]; `c, k > 0` (the kernels take rows of `c`
/// features and of `2 k` logits), every product of sizes checked, so that
/// the kernels' index arithmetic (below these products) cannot overflow.
fn check_logits(n: usize, c: usize, k: usize, q: &[i8], w: &[i16], out: &[i32]) -> Result<()> {
    let limit = weight_limit(c);
    let ok = c != 0
        && k != 0
        && Some(q.len()) == n.checked_mul(c)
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

/// The checks of [`aggregate`]; `c, k > 0` (the kernels take rows of `c`
/// sums), every product of sizes checked, so that the kernels' index
/// arithmetic (below these products) cannot overflow.
fn check_aggregate(n: usize, c: usize, k: usize, a: &[u16], q: &[i8], s: &[i64]) -> Result<()> {
    let ok = c != 0
        && k != 0
        && n <= MAX_POINTS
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
/// aggregation of [`super::int8::netvlad_i8`]. `a` is the soft assignment `[n][k]`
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
/// [`aggregate_reference`]. Bad lengths, `c` or `k` of 0, an assignment
/// above [`A_MAX`] or `n > MAX_POINTS` are [`Error::BadGraph`].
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

/// A logits tile kernel: `out[r][j] = sum_p x[r][p] * w[j][p]` over
/// `p < c` (wrapping) for `R` rows of `c` features and `C` clusters' `c`
/// weights; rows shorter than `c` give zeros.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
trait LogitsTile {
    /// The tile.
    fn tile<const R: usize, const C: usize>(
        x: [&[i8]; R],
        w: [&[i16]; C],
        c: usize,
    ) -> [[i32; C]; R];
}

/// [`logits`] with the tile kernel `T`: tiles of `R` rows x 4 clusters,
/// the last rows and clusters one at a time. The logits of point `i` and
/// cluster `j` go to `out[i * 2k + j]`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
fn logits_by_tiles<T: LogitsTile, const R: usize>(
    n: usize,
    c: usize,
    k: usize,
    q: &[i8],
    w: &[i16],
    out: &mut [i32],
) {
    let row = |i: usize| q.get(i * c..(i + 1) * c).unwrap_or(&[]);
    let wrow = |j: usize| w.get(j * c..(j + 1) * c).unwrap_or(&[]);
    let mut i0 = 0;
    while i0 < n {
        let rows = if i0 + R <= n { R } else { 1 };
        let mut j0 = 0;
        while j0 < k {
            let cols = if j0 + 4 <= k { 4 } else { 1 };
            let mut put = |r: usize, cc: usize, v: i32| {
                if let Some(o) = out.get_mut((i0 + r) * 2 * k + j0 + cc) {
                    *o = v;
                }
            };
            let rs: [&[i8]; R] = core::array::from_fn(|r| row(i0 + r));
            let ws: [&[i16]; 4] = core::array::from_fn(|j| wrow(j0 + j));
            match (rows == R, cols) {
                (true, 4) => {
                    for (r, tr) in T::tile::<R, 4>(rs, ws, c).iter().enumerate() {
                        for (cc, &v) in tr.iter().enumerate() {
                            put(r, cc, v);
                        }
                    }
                }
                (true, _) => {
                    for (r, tr) in T::tile::<R, 1>(rs, [ws[0]], c).iter().enumerate() {
                        put(r, 0, tr[0]);
                    }
                }
                (false, 4) => {
                    let [t] = T::tile::<1, 4>([rs[0]], ws, c);
                    for (cc, &v) in t.iter().enumerate() {
                        put(0, cc, v);
                    }
                }
                (false, _) => {
                    let [[v]] = T::tile::<1, 1>([rs[0]], [ws[0]], c);
                    put(0, 0, v);
                }
            }
            j0 += cols;
        }
        i0 += rows;
    }
}

#[cfg(target_arch = "x86_64")]
mod sse2;

#[cfg(target_arch = "x86_64")]
mod vnni;

#[cfg(target_arch = "aarch64")]
mod neon;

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

    /// Zero channels or clusters (rows of width 0 for the kernels), and
    /// sizes whose products overflow `usize` (standing in for Cortex-M's
    /// 32-bit overflows), are errors in every variant, never panics.
    #[test]
    fn zero_and_absurd_sizes_are_errors() {
        let bad = Err(Error::BadGraph);
        let half = usize::MAX / 2 + 1;
        let mut s = scratch(1 << 12);
        let mut out = vec![0i32; 64];
        let mut sums = vec![0i64; 64];
        for kernels in Kernels::supported() {
            let s = bytes(&mut s);
            for (n, c, k) in [
                // Zero channels (`out` `[n][2k]` still consistent).
                (3, 0, 2),
                (0, 0, 2),
                // Zero clusters (`k` a multiple of 16 for VNNI).
                (3, 4, 0),
                (0, 4, 0),
                (0, 0, 0),
                // Overflowing products.
                (half, 2, 1),
                (2, half, 1),
                (1, 2, half),
                (usize::MAX, usize::MAX, usize::MAX),
                (0, usize::MAX, 2),
            ] {
                let (nc, kc) = (n.saturating_mul(c), k.saturating_mul(c));
                let q = vec![1i8; nc.min(64)];
                let w = vec![1i16; kc.min(64)];
                let o = &mut out[..n.saturating_mul(2 * k.min(32)).min(64)];
                assert_eq!(logits(kernels, n, c, k, &q, &w, s, o), bad, "{n} {c} {k}");
                assert_eq!(logits_reference(n, c, k, &q, &w, o), bad, "{n} {c} {k}");
                let a = vec![1u16; n.saturating_mul(k).min(64)];
                let sm = &mut sums[..kc.min(64)];
                assert_eq!(
                    aggregate(kernels, n, c, k, &a, &q, s, sm),
                    bad,
                    "{n} {c} {k}"
                );
                assert_eq!(aggregate_reference(n, c, k, &a, &q, sm), bad, "{n} {c} {k}");
            }
        }
        assert_eq!(logits_scratch_bytes(half, 1, 1), None);
        assert_eq!(aggregate_scratch_bytes(1, half, 1), None);
        assert_eq!(weight_limit(0), 32639);
        assert_eq!(weight_limit(usize::MAX), 0);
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
