//! AVX-512 VNNI micro-kernels: each dot product is a 16-lane `vpdpbusd`
//! accumulator over 64-byte chunks of the two rows (the last chunk a masked
//! load), and the `R * C = 16` accumulators are reduced together by a
//! shuffle tree into one vector.
#![allow(clippy::incompatible_msrv)]

use crate::kernels::invariant;
use core::arch::x86_64::{
    __m512i, _mm512_add_epi32, _mm512_castps_si512, _mm512_castsi512_ps, _mm512_dpbusd_epi32,
    _mm512_loadu_si512, _mm512_maskz_loadu_epi8, _mm512_set1_epi32, _mm512_set1_epi8,
    _mm512_setzero_si512, _mm512_shuffle_i32x4, _mm512_shuffle_ps, _mm512_storeu_si512,
    _mm512_sub_epi32, _mm512_unpackhi_epi32, _mm512_unpackhi_epi64, _mm512_unpacklo_epi32,
    _mm512_unpacklo_epi64, _mm512_xor_si512,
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
/// Fewest rows of `a` for the small-`k` path: one full `PR`-row tile
/// (packing `b` is not repaid by fewer).
pub const SMALL_K_MIN_ROWS: usize = PR;
/// Columns per packed panel (two vectors).
const PW: usize = 32;
/// Rows per small-`k` tile.
const PR: usize = 8;

/// Rows of `a` per chunk of the small-`k` driver: their offset corrections
/// are computed once per chunk (2 KB of stack), and each panel of `b` is
/// packed once per chunk.
const CHUNK: usize = 512;

/// The small-`k` driver (`k <= SMALL_K_MAX`): a `[k / 4][32][4]` panel of
/// `b + 128` (as `u8`, zero padded: 8 KB) is packed per 32 columns, and
/// an `8 x 32` kernel broadcasts 4 bytes of each row of `a` against it,
/// so no horizontal reduction is needed. The offset correction is
/// `128 * sum_p a[i][p]` per row, computed once per row of a chunk of
/// [`CHUNK`] rows, which all run against each panel in turn. Same contract
/// as `super::drive`.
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
    let mut corrections = [0i32; CHUNK];
    let mut c0 = 0;
    while c0 < m {
        let chunk = CHUNK.min(m - c0);
        for (r, d) in corrections.iter_mut().enumerate().take(chunk) {
            *d = super::row(a, c0 + r, k)
                .iter()
                .fold(0i32, |s, &x| s.wrapping_add(i32::from(x)))
                .wrapping_mul(128);
        }
        let mut j0 = 0;
        while j0 < n {
            let cols = PW.min(n - j0);
            let panel = pack_panel(&mut panel, b, j0, cols, k, quads);
            let mut add = [0i32; PW];
            for (c, d) in add.iter_mut().enumerate().take(cols) {
                *d = invariant(bias.get(j0 + c)).copied().unwrap_or(0);
            }
            let mut r = 0;
            while r < chunk {
                let i0 = c0 + r;
                if r + PR <= chunk {
                    let rows: [&[i8]; PR] = core::array::from_fn(|t| super::row(a, i0 + t, k));
                    let corr: [i32; PR] = core::array::from_fn(|t| {
                        invariant(corrections.get(r + t)).copied().unwrap_or(0)
                    });
                    // SAFETY: the caller guarantees the features.
                    unsafe { panel_tile::<PR>(&rows, &corr, k, panel, &add, &mut out) };
                    for (t, o) in out.iter().enumerate() {
                        emit(i0 + t, j0, invariant(o.get(..cols)).unwrap_or(&[]));
                    }
                    r += PR;
                } else {
                    let rows = [super::row(a, i0, k)];
                    let corr = [invariant(corrections.get(r)).copied().unwrap_or(0)];
                    let (o, _) = out.split_at_mut(1);
                    let Ok(o) = <&mut [[i32; PW]; 1]>::try_from(o) else {
                        return;
                    };
                    // SAFETY: the caller guarantees the features.
                    unsafe { panel_tile::<1>(&rows, &corr, k, panel, &add, o) };
                    emit(i0, j0, invariant(o[0].get(..cols)).unwrap_or(&[]));
                    r += 1;
                }
            }
            j0 += cols;
        }
        c0 += chunk;
    }
}

/// Packs columns `j0 .. j0 + cols` of `b` (rows of `k`) as `b + 128` into
/// the first `quads` quads of `panel` (`panel[q][c]` = bytes `4q .. 4q + 4`
/// of column `c`, missing bytes and columns 0) and returns them: by
/// [`pack_panel_transposed`] for whole panels with `k` a multiple of 64,
/// else column by column.
#[inline(always)]
fn pack_panel<'p>(
    panel: &'p mut [[[u8; 4]; PW]; SMALL_K_MAX / 4],
    b: &[i8],
    j0: usize,
    cols: usize,
    k: usize,
    quads: usize,
) -> &'p [[[u8; 4]; PW]] {
    if cols == PW && k.is_multiple_of(64) && quads == k / 4 {
        // SAFETY: the callers of this module's drivers guarantee AVX-512 F
        // and BW.
        unsafe { pack_panel_transposed(panel, b, j0, k) };
        return invariant(panel.get(..quads)).unwrap_or(&[]);
    }
    pack_panel_by_column(panel, b, j0, cols, k, quads)
}

/// [`pack_panel`] of `PW` whole columns with `k` a multiple of 64 (up to
/// [`SMALL_K_MAX`]): each block of 16 columns by 64 bytes is transposed as
/// a 16 x 16 matrix of 4-byte quads in registers (32- and 64-bit unpacks,
/// then two rounds of 128-bit lane shuffles). Columns past `b` or a `k`
/// not a multiple of 64 leave `panel` as it is.
///
/// # Safety
/// The CPU must support AVX-512 F and BW.
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn pack_panel_transposed(
    panel: &mut [[[u8; 4]; PW]; SMALL_K_MAX / 4],
    b: &[i8],
    j0: usize,
    k: usize,
) {
    if !k.is_multiple_of(64) || k > SMALL_K_MAX {
        return;
    }
    let Some(cols) = j0.checked_mul(k).and_then(|at| b.get(at..at + PW * k)) else {
        return;
    };
    let flip = _mm512_set1_epi8(-128);
    for c0 in (0..PW).step_by(16) {
        for q0 in (0..k / 4).step_by(16) {
            // SAFETY: row `c0 + i` of `cols` is bytes `(c0 + i) * k ..` of
            // `PW * k`; the load reads its bytes `4 * q0 .. 4 * q0 + 64`,
            // `4 * q0 + 64 <= k`. The stores write the 16 quads
            // `panel[q0 + q][c0 .. c0 + 16]` (64 bytes each), with
            // `q0 + q < k / 4 <= SMALL_K_MAX / 4` and `c0 + 16 <= PW`.
            unsafe {
                let r: [__m512i; 16] = core::array::from_fn(|i| {
                    let at = cols.as_ptr().add((c0 + i) * k + 4 * q0);
                    _mm512_xor_si512(_mm512_loadu_si512(at.cast()), flip)
                });
                // a[2i] (a[2i + 1]) holds, per 128-bit lane L, quads 4L and
                // 4L + 1 (4L + 2 and 4L + 3) of columns 2i and 2i + 1.
                let a: [__m512i; 16] = core::array::from_fn(|i| {
                    let (x, y) = (r[i & !1], r[i | 1]);
                    if i % 2 == 0 {
                        _mm512_unpacklo_epi32(x, y)
                    } else {
                        _mm512_unpackhi_epi32(x, y)
                    }
                });
                // b4[4j + s] holds, per lane L, quad 4L + s of columns
                // 4j .. 4j + 4.
                let b4: [__m512i; 16] = core::array::from_fn(|i| {
                    let (j, s) = (i / 4, i % 4);
                    let (x, y) = (a[4 * j + s / 2], a[4 * j + 2 + s / 2]);
                    if s % 2 == 0 {
                        _mm512_unpacklo_epi64(x, y)
                    } else {
                        _mm512_unpackhi_epi64(x, y)
                    }
                });
                for s in 0..4 {
                    let v = [b4[s], b4[4 + s], b4[8 + s], b4[12 + s]];
                    let w0 = _mm512_shuffle_i32x4::<0x44>(v[0], v[1]);
                    let w1 = _mm512_shuffle_i32x4::<0xEE>(v[0], v[1]);
                    let w2 = _mm512_shuffle_i32x4::<0x44>(v[2], v[3]);
                    let w3 = _mm512_shuffle_i32x4::<0xEE>(v[2], v[3]);
                    // Quad 4L + s of columns c0 .. c0 + 16, L = 0 .. 4.
                    let out = [
                        _mm512_shuffle_i32x4::<0x88>(w0, w2),
                        _mm512_shuffle_i32x4::<0xDD>(w0, w2),
                        _mm512_shuffle_i32x4::<0x88>(w1, w3),
                        _mm512_shuffle_i32x4::<0xDD>(w1, w3),
                    ];
                    for (l, o) in out.into_iter().enumerate() {
                        let dst = panel.as_mut_ptr().add(q0 + 4 * l + s).cast::<[u8; 4]>();
                        _mm512_storeu_si512(dst.add(c0).cast(), o);
                    }
                }
            }
        }
    }
}

/// [`pack_panel`] column by column (any `cols` and `k`).
#[inline(always)]
fn pack_panel_by_column<'p>(
    panel: &'p mut [[[u8; 4]; PW]; SMALL_K_MAX / 4],
    b: &[i8],
    j0: usize,
    cols: usize,
    k: usize,
    quads: usize,
) -> &'p [[[u8; 4]; PW]] {
    let panel = invariant(panel.get_mut(..quads)).unwrap_or(&mut []);
    for c in 0..PW {
        let br: &[i8] = if c < cols {
            super::row(b, j0 + c, k)
        } else {
            &[]
        };
        let (full, rest) = br.as_chunks::<4>();
        let mut full = full.iter();
        for pq in panel.iter_mut() {
            if let Some(d) = pq.get_mut(c) {
                *d = full.next().map_or([0; 4], |q| q.map(|x| (x as u8) ^ 0x80));
            }
        }
        // The partial last quad (`k % 4` bytes), zero padded.
        if let Some(d) = panel.last_mut().and_then(|pq| pq.get_mut(c)) {
            for (d, &x) in d.iter_mut().zip(rest) {
                *d = (x as u8) ^ 0x80;
            }
        }
    }
    panel
}

/// `out[r][c] = add[c] + sum_p a[r][p] * b[c][p]` (wrapping) for the
/// packed panel (`panel.len() == ceil(k / 4)`) of `b + 128`, given the
/// offset corrections `corr[r] = 128 * sum_p a[r][p]`; rows shorter than
/// `k` give nothing.
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
fn panel_tile<const R: usize>(
    a: &[&[i8]; R],
    corr: &[i32; R],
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
        for ((o, acc_r), &corr) in out.iter_mut().zip(&acc).zip(corr) {
            let corr = _mm512_set1_epi32(corr);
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

/// `out[r][c] = sum_p (a[r][p] + 128) * b[c][p]` (wrapping) over `p < k`,
/// or with `FLIP_B` `sum_p a[r][p] * (b[c][p] + 128)`, for `R * C == 16`
/// (otherwise, or if a row is shorter than `k`, zeros).
#[inline(never)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub fn tile<const R: usize, const C: usize, const FLIP_B: bool>(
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
        // The operand offset by 128 is `vpdpbusd`'s unsigned one.
        let a_flip = if FLIP_B { _mm512_setzero_si512() } else { flip };
        let b_flip = if FLIP_B { flip } else { _mm512_setzero_si512() };
        let dot = |acc: __m512i, av: __m512i, bv: __m512i| {
            if FLIP_B {
                _mm512_dpbusd_epi32(acc, bv, av)
            } else {
                _mm512_dpbusd_epi32(acc, av, bv)
            }
        };
        while p + 64 <= k {
            let av: [__m512i; R] = core::array::from_fn(|r| {
                _mm512_xor_si512(_mm512_loadu_si512(a[r].as_ptr().add(p).cast()), a_flip)
            });
            for c in 0..C {
                let bv = _mm512_xor_si512(_mm512_loadu_si512(b[c].as_ptr().add(p).cast()), b_flip);
                for r in 0..R {
                    acc[r * C + c] = dot(acc[r * C + c], av[r], bv);
                }
            }
            p += 64;
        }
        if p < k {
            let mask = u64::MAX >> (64 - (k - p));
            // Masked-off bytes load as 0: `0 ^ 0x80` times a zero byte of
            // the other operand adds nothing.
            let av: [__m512i; R] = core::array::from_fn(|r| {
                _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, a[r].as_ptr().add(p)), a_flip)
            });
            for c in 0..C {
                let bv =
                    _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, b[c].as_ptr().add(p)), b_flip);
                for r in 0..R {
                    acc[r * C + c] = dot(acc[r * C + c], av[r], bv);
                }
            }
        }
        _mm512_storeu_si512(lanes.as_mut_ptr().cast(), reduce16(&acc));
    }
    // reduce16 puts the sum of accumulator s in lane 4 * (s % 4) + s / 4.
    for (r, out_r) in out.iter_mut().enumerate() {
        for (c, o) in out_r.iter_mut().enumerate() {
            let s = r * C + c;
            *o = invariant(lanes.get(4 * (s % 4) + s / 4))
                .copied()
                .unwrap_or(0);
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

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn transposed_panel_packing_equals_column_packing() {
        if !crate::Isa::Avx512Vnni.is_supported() {
            return;
        }
        let mut seed = 0x9e37_79b9u32;
        for k in [64usize, 128, 192, 256] {
            let n = 3 * PW + 5;
            let b: std::vec::Vec<i8> = (0..n * k)
                .map(|_| {
                    seed ^= seed << 13;
                    seed ^= seed >> 17;
                    seed ^= seed << 5;
                    (seed >> 8) as i8
                })
                .collect();
            for j0 in [0, PW, 2 * PW, 3] {
                let quads = k / 4;
                let mut want = [[[0u8; 4]; PW]; SMALL_K_MAX / 4];
                let mut got = [[[7u8; 4]; PW]; SMALL_K_MAX / 4];
                let want = pack_panel_by_column(&mut want, &b, j0, PW, k, quads).to_vec();
                let got = pack_panel(&mut got, &b, j0, PW, k, quads).to_vec();
                assert_eq!(got, want, "k {k} j0 {j0}");
            }
        }
    }
}
