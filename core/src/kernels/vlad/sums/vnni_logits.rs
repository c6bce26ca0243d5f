//! The tiled VNNI [`logits`] (`k` a multiple of 16).
//!
//! The weights are packed as `panel[quad][plane][4]` bytes: plane `p < k` is
//! the high byte `(w + 128) >> 8` of cluster `p`, plane `k + p` the low byte
//! `w - 256 * high`, each plus 128 as u8 (0 past `c` channels: value -128,
//! matched by zero features), 4 channels per 32-bit lane. A tile of 12
//! points x 32 planes (24 accumulators) broadcasts 4 feature bytes of each
//! point against 2 vectors of the panel, so no horizontal sums are needed;
//! the 12 rows stay in L1 while the 4 plane blocks of 32 pass. The offset of
//! 128 adds `128 * sum_ch q[i][ch]` to every sum, subtracted per row.
#![allow(clippy::incompatible_msrv)]

use super::{align_up, Error, Result};
use crate::kernels::bytes::cast_mut;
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
    // The sizes `logits_scratch_bytes` checked, checked again (they bound
    // every index below; `k2 = 2 k` fits, `check_logits` checked it).
    let k2 = 2 * k;
    let panel_bytes = quads
        .checked_mul(k2)
        .and_then(|b| b.checked_mul(4))
        .ok_or(Error::BadGraph)?;
    let sum_bytes = n.checked_mul(4).ok_or(Error::BadGraph)?;
    let (panel, rest) = scratch
        .split_at_mut_checked(align_up(panel_bytes).ok_or(Error::BadGraph)?)
        .ok_or(Error::BadGraph)?;
    let panel = panel.get_mut(..panel_bytes).ok_or(Error::BadGraph)?;
    let sums: &mut [i32] = cast_mut(rest.get_mut(..sum_bytes).ok_or(Error::BadGraph)?)?;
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
                let corr = _mm512_set1_epi32(sums.as_ptr().add(i0 + r).read().wrapping_mul(128));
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
