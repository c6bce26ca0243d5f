//! SSE2 kernels (every x86-64 without AVX-512 VNNI).

use super::{Error, Result, BLOCK_POINTS};
use crate::kernels::bytes::cast_mut;
use core::arch::x86_64::{
    __m128i, _mm_add_epi32, _mm_loadl_epi64, _mm_loadu_si128, _mm_madd_epi16, _mm_set1_epi32,
    _mm_setzero_si128, _mm_srai_epi16, _mm_storeu_si128, _mm_unpackhi_epi8, _mm_unpacklo_epi8,
};

use crate::kernels::sse2::load8;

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
fn tile<const R: usize, const C: usize>(x: [&[i8]; R], w: [&[i16]; C], c: usize) -> [[i32; C]; R] {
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
    super::logits_by_tiles::<Tiles, 3>(n, c, k, q, w, out);
}

/// This module's [`tile`].
struct Tiles;

impl super::LogitsTile for Tiles {
    #[inline(always)]
    fn tile<const R: usize, const C: usize>(
        x: [&[i8]; R],
        w: [&[i16]; C],
        c: usize,
    ) -> [[i32; C]; R] {
        tile::<R, C>(x, w, c)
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
    // The sizes `aggregate_scratch_bytes` checked, checked again (they
    // bound every index below).
    let xp_bytes = pairs_max
        .checked_mul(4)
        .and_then(|b| b.checked_mul(groups))
        .and_then(|b| b.checked_mul(8))
        .ok_or(Error::BadGraph)?;
    let ap_bytes = pairs_max
        .checked_mul(4)
        .and_then(|b| b.checked_mul(k))
        .ok_or(Error::BadGraph)?;
    let (xp, rest) = scratch
        .split_at_mut_checked(super::align_up(xp_bytes).ok_or(Error::BadGraph)?)
        .ok_or(Error::BadGraph)?;
    let xp: &mut [i16] = cast_mut(xp)?;
    let ap: &mut [u32] = cast_mut(rest.get_mut(..ap_bytes).ok_or(Error::BadGraph)?)?;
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
