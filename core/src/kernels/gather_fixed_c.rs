//! The int8 im2col gather with the channel count fixed at compile time, for
//! cores where a `memcpy` call per tap costs more than the copy (Cortex-M:
//! a 7x7 stem over RGB copies 3 bytes per tap). Same results as
//! [`super::gather::gather_patches_i8`] and
//! [`super::gather::gather_patches_filled`];
//! [`super::gather::gather_int8_patches`] uses it on `target_arch = "arm"`.

use crate::error::{Error, Result};
use crate::kernels::rows::rows_mut;
use crate::kernels::taps::OUTSIDE;

/// The patch matrix of one output row: `patch[wo][t * c + ch]` =
/// `src[idx[t * out_w + wo] * c + ch]`, or the fill where the index is
/// [`OUTSIDE`]: `channel_fill[ch]` if given (`c` values), else `fill`.
/// `src` is `[pixels][c]`, `idx` `[taps][out_w]`, `patch` `[out_w][taps *
/// c]`. Inconsistent lengths or an index past `src` are
/// [`Error::BadGraph`]. Never inlined: inlined into a conv's row loop,
/// its copies for each `c` made the stem 7 % slower.
#[inline(never)]
pub fn gather_patches_i8_fixed(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    channel_fill: Option<&[i8]>,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    match c {
        1 => gather::<1>(src, idx, taps, channel_fill, fill, patch),
        2 => gather::<2>(src, idx, taps, channel_fill, fill, patch),
        3 => gather::<3>(src, idx, taps, channel_fill, fill, patch),
        4 => gather::<4>(src, idx, taps, channel_fill, fill, patch),
        8 => gather::<8>(src, idx, taps, channel_fill, fill, patch),
        16 => gather::<16>(src, idx, taps, channel_fill, fill, patch),
        32 => gather::<32>(src, idx, taps, channel_fill, fill, patch),
        _ => match channel_fill {
            Some(f) => super::gather::gather_patches_filled(src, c, idx, taps, f, patch),
            None => super::gather::gather_patches_i8(src, c, idx, taps, fill, patch),
        },
    }
}

/// [`gather_patches_i8_fixed`] for `c == C`: each tap is a `[i8; C]` copy
/// (inline loads and stores, no call).
fn gather<const C: usize>(
    src: &[i8],
    idx: &[u32],
    taps: usize,
    channel_fill: Option<&[i8]>,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    let fill: [i8; C] = match channel_fill {
        Some(f) => f.try_into().map_err(|_| Error::BadGraph)?,
        None => [fill; C],
    };
    if taps == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let (pixels, _) = src.as_chunks::<C>();
    let (cells, rest) = patch.as_chunks_mut::<C>();
    if !rest.is_empty() || Some(cells.len()) != out_w.checked_mul(taps) {
        return Err(Error::BadGraph);
    }
    // Output column by column (the patch row is written in order), the
    // index of tap `t` read `out_w` entries apart.
    let Some(taps_nz) = core::num::NonZeroUsize::new(taps) else {
        return Err(Error::BadGraph);
    };
    // Fewer than `OUTSIDE` pixels (all of them but on 64-bit hosts), so that
    // one bounds check covers both tests below.
    let pixels = pixels.get(..OUTSIDE as usize).unwrap_or(pixels);
    for (wo, row) in rows_mut(cells, taps_nz).enumerate().take(out_w) {
        let mut at = wo;
        for cell in row.iter_mut() {
            debug_assert!(at < idx.len());
            // SAFETY: `row` is the `wo`-th of the `out_w` rows of `taps`
            // cells (`cells.len() == out_w taps`, `wo < out_w`), and
            // `at = wo + t out_w` for its cell `t < taps`, so `at <= out_w
            // - 1 + (taps - 1) out_w < taps out_w = idx.len()`.
            let i = unsafe { *idx.get_unchecked(at) };
            at += out_w;
            *cell = match pixels.get(i as usize) {
                Some(p) => *p,
                None if i == OUTSIDE => fill,
                None => return Err(Error::BadGraph),
            };
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::test_rng::Rng;
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn fixed_c_gather_equals_generic() {
        let mut rng = Rng(0x0bad_cafe);
        for c in [1, 2, 3, 4, 5, 8, 16, 32, 64] {
            for (taps, out_w) in [(1, 7), (9, 16), (49, 8)] {
                let pixels = 40;
                let src = rng.i8s(pixels * c);
                let idx: Vec<u32> = (0..taps * out_w)
                    .map(|_| match rng.below(5) {
                        0 => OUTSIDE,
                        _ => rng.below(pixels) as u32,
                    })
                    .collect();
                let fills = rng.i8s(c);
                for channel_fill in [None, Some(fills.as_slice())] {
                    let mut want = vec![0i8; out_w * taps * c];
                    let mut got = vec![1i8; out_w * taps * c];
                    match channel_fill {
                        Some(f) => super::super::gather::gather_patches_filled(
                            &src, c, &idx, taps, f, &mut want,
                        ),
                        None => super::super::gather::gather_patches_i8(
                            &src, c, &idx, taps, -3, &mut want,
                        ),
                    }
                    .unwrap();
                    gather_patches_i8_fixed(&src, c, &idx, taps, channel_fill, -3, &mut got)
                        .unwrap();
                    assert_eq!(got, want, "c {c} taps {taps}");
                }
                // An index past the source, a bad patch length.
                let mut bad = idx.clone();
                bad[0] = pixels as u32;
                let mut patch = vec![0i8; out_w * taps * c];
                assert!(gather_patches_i8_fixed(&src, c, &bad, taps, None, 0, &mut patch).is_err());
                assert!(
                    gather_patches_i8_fixed(&src, c, &idx, taps, None, 0, &mut patch[1..]).is_err()
                );
            }
        }
    }
}
