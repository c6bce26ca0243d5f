//! Folding eval-mode BatchNorm into the layer before it, and re-laying weights
//! out for the kernels (`[in][out]`, output channels contiguous).

/// BatchNorm epsilon of the reference.
pub const BN_EPS: f64 = 1e-5;

/// The affine map of an eval-mode BatchNorm: `y = x * scale + shift`.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    /// Per-channel multiplier `weight / sqrt(var + eps)`.
    pub scale: Vec<f32>,
    /// Per-channel offset `bias - mean * scale`.
    pub shift: Vec<f32>,
}

impl Affine {
    /// From BatchNorm parameters (computed in f64, rounded once).
    pub fn batch_norm(weight: &[f32], bias: &[f32], mean: &[f32], var: &[f32]) -> Self {
        let scales: Vec<f64> = weight
            .iter()
            .zip(var)
            .map(|(&g, &v)| g as f64 / (v as f64 + BN_EPS).sqrt())
            .collect();
        let shift = scales
            .iter()
            .zip(bias.iter().zip(mean))
            .map(|(s, (&b, &m))| (b as f64 - m as f64 * s) as f32)
            .collect();
        Affine {
            scale: scales.iter().map(|&s| s as f32).collect(),
            shift,
        }
    }
}

/// Transposes a PyTorch `[out][in]` matrix to `[in][out]`.
pub fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// A conv weight `[out][in][k][k]` (optionally with bias `[out]`) followed by
/// `bn`, as the kernels' `[(i * k + j) * in + c][out]` matrix and an f32 bias.
pub fn fold_conv(
    w: &[f32],
    bias: Option<&[f32]>,
    cout: usize,
    cin: usize,
    k: usize,
    bn: &Affine,
) -> (Vec<f32>, Vec<f32>) {
    let taps = k * k;
    let mut out = vec![0.0; taps * cin * cout];
    for o in 0..cout {
        for c in 0..cin {
            for t in 0..taps {
                let v = w[(o * cin + c) * taps + t] as f64 * bn.scale[o] as f64;
                out[(t * cin + c) * cout + o] = v as f32;
            }
        }
    }
    let b = (0..cout)
        .map(|o| {
            (bias.map_or(0.0, |b| b[o] as f64) * bn.scale[o] as f64 + bn.shift[o] as f64) as f32
        })
        .collect();
    (out, b)
}

/// Scales the columns of an `[in][out]` matrix by `bn.scale` and returns the
/// folded bias `bias * scale + shift`.
pub fn fold_columns(w: &mut [f32], out: usize, bias: Option<&[f32]>, bn: &Affine) -> Vec<f32> {
    for row in w.chunks_exact_mut(out) {
        for (v, &s) in row.iter_mut().zip(&bn.scale) {
            *v = (*v as f64 * s as f64) as f32;
        }
    }
    (0..out)
        .map(|o| {
            (bias.map_or(0.0, |b| b[o] as f64) * bn.scale[o] as f64 + bn.shift[o] as f64) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folded_conv_equals_conv_then_bn() {
        // 1x1 conv, 2 in, 2 out, then BN.
        let w = [1.0, 2.0, 3.0, 4.0];
        let bn = Affine::batch_norm(&[2.0, 1.0], &[0.5, -1.0], &[1.0, 0.0], &[3.0, 0.0]);
        let (fw, fb) = fold_conv(&w, None, 2, 2, 1, &bn);
        let x = [0.3f32, -0.7];
        for o in 0..2 {
            let conv = w[o * 2] * x[0] + w[o * 2 + 1] * x[1];
            let expected = conv * bn.scale[o] + bn.shift[o];
            let got = fw[o] * x[0] + fw[2 + o] * x[1] + fb[o];
            assert!((got - expected).abs() < 1e-6);
        }
        assert!((bn.scale[0] - 2.0 / (3.0f32 + 1e-5).sqrt()).abs() < 1e-7);
    }

    #[test]
    fn transpose_swaps_axes() {
        assert_eq!(
            transpose(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3),
            [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]
        );
    }
}
