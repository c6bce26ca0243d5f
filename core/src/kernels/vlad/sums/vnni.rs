//! AVX-512 VNNI kernels of [`aggregate`].
// The AVX-512 intrinsics are stable since Rust 1.89, the MSRV.
#![allow(clippy::incompatible_msrv)]

use super::{align_up, Error, Result, BLOCK_POINTS, STRIP};
use crate::kernels::bytes::cast_mut;
use core::arch::x86_64::{
    __m128i, __m512i, _mm512_dpbusd_epi32, _mm512_loadu_si512, _mm512_set1_epi32,
    _mm512_storeu_si512, _mm_loadu_si128, _mm_setzero_si128, _mm_storeu_si128, _mm_unpackhi_epi16,
    _mm_unpackhi_epi8, _mm_unpacklo_epi16, _mm_unpacklo_epi8,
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
    // The sizes `aggregate_scratch_bytes` checked, checked again (they
    // bound every index below; `k2 = 2 k <= 2 s.len()` cannot overflow).
    let stage_bytes = k2
        .checked_mul(c)
        .and_then(|b| b.checked_mul(4))
        .ok_or(Error::BadGraph)?;
    let xpack_bytes = rows_max
        .checked_mul(strips * STRIP)
        .ok_or(Error::BadGraph)?;
    let a_bytes = rows_max.checked_mul(k2).ok_or(Error::BadGraph)?;
    let (stage, rest) = scratch
        .split_at_mut_checked(align_up(stage_bytes).ok_or(Error::BadGraph)?)
        .ok_or(Error::BadGraph)?;
    let (xpack, rest) = rest
        .split_at_mut_checked(align_up(xpack_bytes).ok_or(Error::BadGraph)?)
        .ok_or(Error::BadGraph)?;
    let (apack, rest) = rest
        .split_at_mut_checked(align_up(a_bytes).ok_or(Error::BadGraph)?)
        .ok_or(Error::BadGraph)?;
    let abytes = rest.get_mut(..a_bytes).ok_or(Error::BadGraph)?;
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
