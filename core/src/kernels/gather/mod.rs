//! im2col: gathering the k x k patches of one output row into a matrix
//! (f32 and int8), the references here and in `fixed_c` the word gathers
//! of Cortex-M for fixed channel counts.

#[cfg(any(target_arch = "arm", test))]
pub mod fixed_c;

use core::num::NonZeroUsize;

use crate::error::{Error, Result};
use crate::kernels::rows::rows_mut;
use crate::kernels::taps::OUTSIDE;

/// Fills the sample indices of output row `ho` of a plain (zero-padded)
/// convolution or pooling: `out[t * out_w + wo]` = `iy * w + ix`, or
/// [`OUTSIDE`] where the tap falls in the padding.
///
/// [`Error::BadGraph`] if `k` is 0, `out.len()` is not `k * k * out_w`, a
/// tap position (`ho * stride + k - 1`, `(out_w - 1) * stride + k - 1`)
/// overflows `usize` or the map has more pixels (`h * w`) than a `u32`
/// index below [`OUTSIDE`] can name.
#[allow(clippy::too_many_arguments)]
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn plain_row_indices(
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    ho: usize,
    out_w: usize,
    out: &mut [u32],
) -> Result<()> {
    let k_nz = NonZeroUsize::new(k).ok_or(Error::BadGraph)?;
    if Some(out.len()) != k.checked_mul(k).and_then(|t| t.checked_mul(out_w)) {
        return Err(Error::BadGraph);
    }
    // Checked once here, so that the loops below cannot overflow: the
    // largest input row `ho * stride + (k - 1)` and column `(out_w - 1) *
    // stride + (k - 1)` a tap reaches, and the pixel count `h * w`, which
    // bounds every index `y * w + x` (`y < h`, `x < w`) and must fit a
    // `u32` (its largest index, `h * w - 1`, is then below `OUTSIDE`).
    let last_row = ho.checked_mul(stride).and_then(|r| r.checked_add(k - 1));
    let last_col = out_w
        .saturating_sub(1)
        .checked_mul(stride)
        .and_then(|r| r.checked_add(k - 1));
    let pixels = h.checked_mul(w).and_then(|p| u32::try_from(p).ok());
    if last_row.is_none() || last_col.is_none() || pixels.is_none() {
        return Err(Error::BadGraph);
    }
    for (t, taps) in out.chunks_exact_mut(out_w.max(1)).enumerate() {
        let (i, j) = (t / k_nz, t % k_nz);
        // `i < k`: at most `last_row`.
        let iy = (ho * stride + i).checked_sub(pad).filter(|&y| y < h);
        for (wo, slot) in taps.iter_mut().enumerate() {
            // `wo < out_w`, `j < k`: at most `last_col`.
            let ix = (wo * stride + j).checked_sub(pad).filter(|&x| x < w);
            *slot = match (iy, ix) {
                // Below `h * w <= u32::MAX`.
                (Some(y), Some(x)) => (y * w + x) as u32,
                _ => OUTSIDE,
            };
        }
    }
    Ok(())
}

/// Builds the patch matrix of one output row: `patch[wo][t * c + ch]` =
/// `src[idx[t * out_w + wo] * c + ch]`, zero where the index is [`OUTSIDE`].
/// `src` is `[pixels][c]`, `idx` is `[taps][out_w]`, `patch` is
/// `[out_w][taps * c]`.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn gather_patches(
    src: &[f32],
    c: usize,
    idx: &[u32],
    taps: usize,
    patch: &mut [f32],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let (row_len, c_nz) = patch_widths(taps, c)?;
    if Some(patch.len()) != out_w.checked_mul(row_len.get()) {
        return Err(Error::BadGraph);
    }
    for (wo, row) in rows_mut(patch, row_len).enumerate() {
        for (t, dst) in rows_mut(row, c_nz).enumerate() {
            // `wo < out_w`, `t < taps`: below `taps * out_w = idx.len()`.
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                dst.fill(0.0);
            } else {
                dst.copy_from_slice(pixel(src, index, c)?);
            }
        }
    }
    Ok(())
}

/// The widths of a patch row (`taps * c`) and of one tap (`c`), or
/// [`Error::BadGraph`] if either is zero or the product overflows.
pub fn patch_widths(taps: usize, c: usize) -> Result<(NonZeroUsize, NonZeroUsize)> {
    let c = NonZeroUsize::new(c).ok_or(Error::BadGraph)?;
    let row = NonZeroUsize::new(taps)
        .and_then(|t| t.checked_mul(c))
        .ok_or(Error::BadGraph)?;
    Ok((row, c))
}

/// [`gather_patches`] for any element type, where a tap at [`OUTSIDE`] reads
/// `fill[ch]` (one value per channel): for a first layer whose input's real
/// zero differs per channel (u8 RGB with the normalisation folded in).
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn gather_patches_filled<T: Copy>(
    src: &[T],
    c: usize,
    idx: &[u32],
    taps: usize,
    fill: &[T],
    patch: &mut [T],
) -> Result<()> {
    if taps == 0 || c == 0 || fill.len() != c || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let (row_len, c_nz) = patch_widths(taps, c)?;
    if Some(patch.len()) != out_w.checked_mul(row_len.get()) {
        return Err(Error::BadGraph);
    }
    for (wo, row) in rows_mut(patch, row_len).enumerate() {
        for (t, dst) in rows_mut(row, c_nz).enumerate() {
            // `wo < out_w`, `t < taps`: below `taps * out_w = idx.len()`.
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                dst.copy_from_slice(fill);
            } else {
                dst.copy_from_slice(pixel(src, index, c)?);
            }
        }
    }
    Ok(())
}

/// Builds the int8 patch matrix of one output row, like
/// [`gather_patches`]: `patch[wo][t * c + ch]` =
/// `src[idx[t * out_w + wo] * c + ch]`, or `fill` (the input zero point, real
/// 0) where the index is [`OUTSIDE`]. `src` is `[pixels][c]`, `idx` is
/// `[taps][out_w]`, `patch` is `[out_w][taps * c]`. Inconsistent lengths or an
/// index past `src` are [`Error::BadGraph`].
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn gather_patches_i8(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    let (width, c_nz) = patch_widths(taps, c)?;
    if Some(patch.len()) != out_w.checked_mul(width.get()) {
        return Err(Error::BadGraph);
    }
    for (wo, dst_row) in rows_mut(patch, width).enumerate() {
        for (t, dst) in rows_mut(dst_row, c_nz).enumerate() {
            // `wo < out_w`, `t < taps`: below `taps * out_w = idx.len()`.
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                dst.fill(fill);
            } else {
                dst.copy_from_slice(pixel(src, index, c)?);
            }
        }
    }
    Ok(())
}

/// The int8 patch matrix of one output row as the int8 convolution builds
/// it: [`gather_patches_filled`] with `channel_fill` (`c` values) where the
/// index is [`OUTSIDE`], else [`gather_patches_i8`] with `fill`. On Cortex-M
/// (`target_arch = "arm"`) the same results come from the fixed-channel
/// copies of `fixed_c`, which make no `memcpy` call per tap.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn gather_int8_patches(
    src: &[i8],
    c: usize,
    idx: &[u32],
    taps: usize,
    channel_fill: Option<&[i8]>,
    fill: i8,
    patch: &mut [i8],
) -> Result<()> {
    #[cfg(target_arch = "arm")]
    return fixed_c::gather_patches_i8_fixed(src, c, idx, taps, channel_fill, fill, patch);
    #[cfg(not(target_arch = "arm"))]
    match channel_fill {
        Some(f) => gather_patches_filled(src, c, idx, taps, f, patch),
        None => gather_patches_i8(src, c, idx, taps, fill, patch),
    }
}

/// The `c` channels of pixel `index` (`src[index * c .. index * c + c]`),
/// or [`Error::BadGraph`] if they are not all inside `src` (or their
/// position overflows `usize`).
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub(crate) fn pixel<T>(src: &[T], index: u32, c: usize) -> Result<&[T]> {
    let start = (index as usize).checked_mul(c).ok_or(Error::BadGraph)?;
    let end = start.checked_add(c).ok_or(Error::BadGraph)?;
    src.get(start..end).ok_or(Error::BadGraph)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn plain_indices_pad_with_outside() {
        let mut idx = [0u32; 9 * 2];
        plain_row_indices(4, 4, 3, 2, 1, 0, 2, &mut idx).unwrap();
        // tap (0, *) is above the image
        assert!(idx[..6].iter().all(|&i| i == OUTSIDE));
        // tap (1, 0): row 0, columns -1 and 1
        assert_eq!(&idx[6..8], &[OUTSIDE, 1]);
    }

    #[test]
    fn gathers_channels_of_each_tap() {
        let src = [1.0, 2.0, 3.0, 4.0]; // 2 pixels x 2 channels
        let idx = [1, OUTSIDE, 0, 1]; // 2 taps x 2 columns
        let mut patch = [9.0; 8];
        gather_patches(&src, 2, &idx, 2, &mut patch).unwrap();
        assert_eq!(patch, [3.0, 4.0, 1.0, 2.0, 0.0, 0.0, 3.0, 4.0]);
        assert!(gather_patches(&src, 2, &[7, 0], 1, &mut patch[..4]).is_err());
    }

    #[test]
    fn filled_gather_uses_per_channel_fill() {
        let src = [1i8, 2, 3, 4];
        let mut patch = [0i8; 4];
        gather_patches_filled(&src, 2, &[OUTSIDE, 1], 1, &[-7, 9], &mut patch).unwrap();
        assert_eq!(patch, [-7, 9, 3, 4]);
        assert!(gather_patches_filled(&src, 2, &[0], 1, &[0], &mut patch[..2]).is_err());
    }

    #[test]
    fn int8_gather_fills_outside_with_zero_point() {
        let src = [1i8, 2, -128, 127]; // 2 pixels x 2 channels
        let idx = [1, OUTSIDE, 0, 1]; // 2 taps x 2 columns
        let mut patch = [9i8; 8];
        gather_patches_i8(&src, 2, &idx, 2, -3, &mut patch).unwrap();
        assert_eq!(patch, [-128, 127, 1, 2, -3, -3, -128, 127]);
        let bad = Err(Error::BadGraph);
        assert_eq!(
            gather_patches_i8(&src, 2, &[7, 0], 1, 0, &mut patch[..4]),
            bad
        );
        assert_eq!(gather_patches_i8(&src, 2, &idx, 2, 0, &mut patch[..7]), bad);
        assert_eq!(gather_patches_i8(&src, 2, &idx, 3, 0, &mut patch), bad);
        assert_eq!(gather_patches_i8(&src, 0, &idx, 2, 0, &mut patch), bad);
        assert_eq!(gather_patches_i8(&src, 2, &idx, 0, 0, &mut patch), bad);
        assert_eq!(
            gather_patches_i8(&src, usize::MAX, &idx, 2, 0, &mut patch),
            bad
        );
        assert_eq!(
            gather_patches_i8(&src, 2, &[u32::MAX - 1, 0], 1, 0, &mut patch[..4]),
            bad
        );
    }

    /// Sizes whose products overflow `usize` (on 64-bit hosts, standing in
    /// for the 32-bit overflows of Cortex-M, e.g. `65536 * 65536`) are
    /// errors, never panics or wrapped indices.
    #[test]
    fn plain_indices_reject_absurd_sizes() {
        let bad = Err(Error::BadGraph);
        let half = usize::MAX / 2 + 1;
        let mut idx = [0u32; 9 * 3];
        // `ho * stride` and `ho * stride + k - 1` overflow.
        assert_eq!(
            plain_row_indices(4, 4, 3, half, 0, 2, 1, &mut idx[..9]),
            bad
        );
        assert_eq!(
            plain_row_indices(4, 4, 3, 1, 0, usize::MAX, 1, &mut idx[..9]),
            bad
        );
        assert_eq!(
            plain_row_indices(4, 4, 3, usize::MAX, 0, 1, 1, &mut idx[..9]),
            bad
        );
        // `(out_w - 1) * stride` overflows.
        assert_eq!(plain_row_indices(4, 4, 3, half, 0, 0, 3, &mut idx), bad);
        // `k * k * out_w` overflows.
        assert_eq!(
            plain_row_indices(4, 4, 3, 1, 0, 0, usize::MAX, &mut idx),
            bad
        );
        assert_eq!(plain_row_indices(4, 4, half, 1, 0, 0, 1, &mut idx), bad);
        assert_eq!(
            plain_row_indices(4, 4, usize::MAX, 1, 0, 0, 1, &mut idx),
            bad
        );
        // `h * w` overflows `usize`, or names more pixels than a `u32`
        // index below `OUTSIDE` can (65536 x 65536, a 32-bit overflow).
        assert_eq!(
            plain_row_indices(usize::MAX, 2, 3, 1, 1, 0, 3, &mut idx),
            bad
        );
        assert_eq!(plain_row_indices(half, 2, 3, 1, 1, 0, 3, &mut idx), bad);
        assert_eq!(
            plain_row_indices(65536, 65536, 3, 1, 1, 0, 3, &mut idx),
            bad
        );
        assert_eq!(
            plain_row_indices(1 << 16, 1 << 16, 1, 1, 0, 0, 1, &mut idx[..1]),
            bad
        );
        // The largest map that fits: `h * w = u32::MAX`, its last pixel
        // `u32::MAX - 1` (not `OUTSIDE`).
        let (h, w) = (65535, 65537);
        assert_eq!(h * w, u32::MAX as usize);
        plain_row_indices(h, w, 3, 1, 1, h - 1, 1, &mut idx[..9]).unwrap();
        assert_eq!(idx[4], ((h - 1) * w) as u32);
        assert_eq!(idx[3], OUTSIDE);
        assert_eq!(idx[5], ((h - 1) * w + 1) as u32);
        assert_eq!(idx[7], OUTSIDE);
        let mut row = std::vec![0u32; w];
        plain_row_indices(h, w, 1, 1, 0, h - 1, w, &mut row).unwrap();
        assert_eq!(row[0], ((h - 1) * w) as u32);
        assert_eq!(row[w - 1], u32::MAX - 1);
        // Nothing to write.
        assert_eq!(plain_row_indices(0, 0, 3, 1, 0, 0, 0, &mut []), Ok(()));
    }

    #[test]
    fn gathers_reject_absurd_sizes() {
        let bad = Err(Error::BadGraph);
        let half = usize::MAX / 2 + 1;
        let src = [1.0f32; 8];
        let src8 = [1i8; 8];
        let mut patch = [0.0f32; 8];
        let mut patch8 = [0i8; 8];
        for (c, taps, idx) in [
            // `out_w * taps * c` overflows (out_w = 2).
            (half, 1, &[0u32, 0][..]),
            (usize::MAX, 1, &[0, 0][..]),
            // `taps * c` overflows.
            (2, half, &[][..]),
            (half, 2, &[0, 0][..]),
            (usize::MAX, usize::MAX, &[][..]),
            // A patch too short for `c` (the overflows of `index * c` and
            // `index * c + c` are `pixel`'s, below).
            (half, 1, &[1][..]),
            (usize::MAX, 1, &[u32::MAX - 1][..]),
        ] {
            let n = patch.len().min(idx.len());
            assert_eq!(gather_patches(&src, c, idx, taps, &mut patch[..n]), bad);
            assert_eq!(gather_patches(&src, c, idx, taps, &mut []), bad);
            assert_eq!(
                gather_patches_filled(&src8, c, idx, taps, &[0; 2], &mut patch8[..n]),
                bad
            );
            assert_eq!(
                gather_patches_filled(&src8, c, idx, taps, &[], &mut []),
                bad
            );
            assert_eq!(
                gather_patches_i8(&src8, c, idx, taps, 0, &mut patch8[..n]),
                bad
            );
            for fill in [None, Some(&[0i8; 2][..])] {
                assert_eq!(
                    gather_int8_patches(&src8, c, idx, taps, fill, 0, &mut patch8[..n]),
                    bad
                );
            }
        }
        // A patch row of `usize::MAX` taps with no column: nothing to do.
        assert_eq!(gather_patches(&src, 1, &[], usize::MAX, &mut []), Ok(()));
        // The pixel lookup itself.
        let bad = Err(Error::BadGraph);
        assert_eq!(pixel(&src8, 1, half), bad);
        assert_eq!(pixel(&src8, u32::MAX - 1, usize::MAX), bad);
        assert_eq!(pixel(&src8, OUTSIDE, 1), bad);
        assert_eq!(pixel(&src8, 3, 2), Ok(&src8[6..8]));
        assert_eq!(pixel(&src8, 4, 2), bad);
    }
}
