//! Max pooling over k x k taps: plain (padding reads minus infinity) and
//! spherical (each tap bilinearly sampled, outside neighbours read zero).

use crate::error::{Error, Result};
use crate::sphere::{BilinearTap, OUTSIDE};

/// One output row of a plain max-pool: `idx` from
/// [`super::gather::plain_row_indices`] (`[taps][out_w]`), `src` `[pixels][c]`,
/// `out` `[out_w][c]`. Padding taps are skipped (PyTorch pads with -inf).
pub fn max_pool_row(
    src: &[f32],
    c: usize,
    idx: &[u32],
    taps: usize,
    out: &mut [f32],
) -> Result<()> {
    if taps == 0 || c == 0 || !idx.len().is_multiple_of(taps) || out.len() != idx.len() / taps * c {
        return Err(Error::BadGraph);
    }
    let out_w = idx.len() / taps;
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(f32::NEG_INFINITY);
        for t in 0..taps {
            let index = *idx.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            if index == OUTSIDE {
                continue;
            }
            let start = (index as usize).checked_mul(c).ok_or(Error::BadGraph)?;
            let pixel = src.get(start..start + c).ok_or(Error::BadGraph)?;
            dst.iter_mut().zip(pixel).for_each(|(o, &x)| *o = o.max(x));
        }
    }
    Ok(())
}

/// One output row of the spherical max-pool: `taps_row` from
/// [`crate::sphere::BilinearTable::fill_row`] (`[taps][out_w]`), `src`
/// `[pixels][c]`, `out` `[out_w][c]`.
pub fn bilinear_max_pool_row(
    src: &[f32],
    c: usize,
    taps_row: &[BilinearTap],
    taps: usize,
    out: &mut [f32],
) -> Result<()> {
    if taps == 0
        || c == 0
        || !taps_row.len().is_multiple_of(taps)
        || out.len() != taps_row.len() / taps * c
    {
        return Err(Error::BadGraph);
    }
    let out_w = taps_row.len() / taps;
    for (wo, dst) in out.chunks_exact_mut(c).enumerate() {
        dst.fill(f32::NEG_INFINITY);
        for t in 0..taps {
            let tap = taps_row.get(t * out_w + wo).ok_or(Error::BadGraph)?;
            let mut corner: [&[f32]; 4] = [&[]; 4];
            let mut weight = [0.0f32; 4];
            for n in 0..4 {
                if tap.idx[n] != OUTSIDE {
                    let start = (tap.idx[n] as usize)
                        .checked_mul(c)
                        .ok_or(Error::BadGraph)?;
                    corner[n] = src.get(start..start + c).ok_or(Error::BadGraph)?;
                    weight[n] = tap.weight[n];
                }
            }
            for (ch, o) in dst.iter_mut().enumerate() {
                let mut v = 0.0;
                for n in 0..4 {
                    if let Some(&x) = corner[n].get(ch) {
                        v += x * weight[n];
                    }
                }
                *o = o.max(v);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_pool_skips_padding() {
        let src = [-5.0, -7.0]; // 2 pixels, 1 channel
        let mut out = [0.0];
        max_pool_row(&src, 1, &[OUTSIDE, 0, 1], 3, &mut out).unwrap();
        assert_eq!(out, [-5.0]);
    }

    #[test]
    fn bilinear_pool_weights_and_zero_outside() {
        let src = [2.0, 4.0];
        let tap = BilinearTap {
            idx: [0, 1, OUTSIDE, OUTSIDE],
            weight: [0.25, 0.25, 0.25, 0.25],
        };
        let mut out = [0.0];
        bilinear_max_pool_row(&src, 1, &[tap], 1, &mut out).unwrap();
        assert_eq!(out, [1.5]);
    }
}
