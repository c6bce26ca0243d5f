//! Small vector operations: normalisation, softmax, sigmoid, reductions.

use crate::error::{Error, Result};

/// `F.normalize`: `v / max(||v||_2, 1e-12)`, in place.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn l2_normalize(v: &mut [f32]) {
    let norm = libm::sqrtf(v.iter().map(|x| x * x).sum::<f32>());
    let scale = 1.0 / norm.max(1e-12);
    v.iter_mut().for_each(|x| *x *= scale);
}

/// Numerically stable softmax of `v`, in place.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn softmax(v: &mut [f32]) {
    let max = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for x in v.iter_mut() {
        *x = libm::expf(*x - max);
        sum += *x;
    }
    v.iter_mut().for_each(|x| *x /= sum);
}

/// The logistic function `1 / (1 + e^-x)`.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// `out[c]` = maximum over rows of `src[row][c]`; `src` is `[rows][c]`.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn max_rows(src: &[f32], c: usize, out: &mut [f32]) -> Result<()> {
    if c == 0 || out.len() != c || !src.len().is_multiple_of(c) || src.is_empty() {
        return Err(Error::BadGraph);
    }
    out.fill(f32::NEG_INFINITY);
    for row in src.chunks_exact(c) {
        out.iter_mut().zip(row).for_each(|(o, &x)| *o = o.max(x));
    }
    Ok(())
}

/// `out[c]` = mean over rows of `src[row][c]`; `src` is `[rows][c]`.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn mean_rows(src: &[f32], c: usize, out: &mut [f32]) -> Result<()> {
    if c == 0 || out.len() != c || !src.len().is_multiple_of(c) || src.is_empty() {
        return Err(Error::BadGraph);
    }
    out.fill(0.0);
    for row in src.chunks_exact(c) {
        out.iter_mut().zip(row).for_each(|(o, &x)| *o += x);
    }
    let rows = (src.len() / c) as f32;
    out.iter_mut().for_each(|o| *o /= rows);
    Ok(())
}

/// Scales every row of `x` (`[rows][c]`) channel-wise by `s` (`[c]`).
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn scale_rows(x: &mut [f32], s: &[f32]) -> Result<()> {
    if s.is_empty() || !x.len().is_multiple_of(s.len()) {
        return Err(Error::BadGraph);
    }
    for row in x.chunks_exact_mut(s.len()) {
        row.iter_mut().zip(s).for_each(|(v, &g)| *v *= g);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_softmax_and_reductions() {
        let mut v = [3.0, 4.0];
        l2_normalize(&mut v);
        assert_eq!(v, [0.6, 0.8]);
        let mut z = [0.0f32; 3];
        l2_normalize(&mut z);
        assert_eq!(z, [0.0; 3]);
        let mut p = [1.0, 1.0, 1000.0];
        softmax(&mut p);
        assert!((p[2] - 1.0).abs() < 1e-6 && p[0] >= 0.0);
        let mut m = [0.0; 2];
        max_rows(&[1.0, 5.0, 3.0, -1.0], 2, &mut m).unwrap();
        assert_eq!(m, [3.0, 5.0]);
        mean_rows(&[1.0, 5.0, 3.0, -1.0], 2, &mut m).unwrap();
        assert_eq!(m, [2.0, 2.0]);
        assert!(max_rows(&[1.0], 2, &mut m).is_err());
        assert!((sigmoid(0.0) - 0.5).abs() < 1e-7);
    }
}
