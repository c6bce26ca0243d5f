//! Post-training int8 quantization arithmetic (TFLite's scheme): symmetric
//! per-output-channel weights, asymmetric per-tensor activations from
//! calibration ranges, int32 biases, fixed-point requantization multipliers.

/// A real multiplier as TFLite's `QuantizeMultiplier` encodes it:
/// `real ~= multiplier * 2^(shift - 31)`, `multiplier` in `[2^30, 2^31)` (or 0).
pub fn quantize_multiplier(real: f64) -> (i32, i32) {
    if real == 0.0 || !real.is_finite() {
        return (0, 0);
    }
    // frexp: real = q * 2^shift with q in [0.5, 1).
    let mut shift = real.abs().log2().floor() as i32 + 1;
    let mut q = real / 2f64.powi(shift);
    while q.abs() >= 1.0 {
        q /= 2.0;
        shift += 1;
    }
    while q.abs() < 0.5 {
        q *= 2.0;
        shift -= 1;
    }
    let mut q_fixed = (q * (1i64 << 31) as f64).round() as i64;
    if q_fixed == 1i64 << 31 {
        q_fixed /= 2;
        shift += 1;
    }
    if shift < -31 {
        return (0, 0);
    }
    (q_fixed as i32, shift.min(30))
}

/// Symmetric int8 quantization per output channel of an `[inp][out]` matrix
/// (output channels contiguous). Returns the int8 weights laid out `[out][inp]`
/// (each output channel's weights contiguous, as the int8 kernels read them)
/// and the per-channel scales (`w ~= scale[o] * q`, q in [-127, 127]).
pub fn quantize_weights(w: &[f32], inp: usize, out: usize) -> (Vec<i8>, Vec<f32>) {
    let mut scales = vec![0.0f32; out];
    for row in w.chunks_exact(out) {
        for (s, &v) in scales.iter_mut().zip(row) {
            *s = s.max(v.abs());
        }
    }
    for s in &mut scales {
        *s = if *s > 0.0 { *s / 127.0 } else { 1.0 };
    }
    let mut q = vec![0i8; inp * out];
    for (i, row) in w.chunks_exact(out).enumerate() {
        for (o, &v) in row.iter().enumerate() {
            q[o * inp + i] = (v / scales[o]).round().clamp(-127.0, 127.0) as i8;
        }
    }
    (q, scales)
}

/// The range of a tensor seen during calibration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    /// Smallest value seen.
    pub min: f32,
    /// Largest value seen.
    pub max: f32,
}

impl Default for Range {
    fn default() -> Self {
        Range {
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
        }
    }
}

impl Range {
    /// Widens the range to cover `values`.
    pub fn observe(&mut self, values: &[f32]) {
        for &v in values {
            self.min = self.min.min(v);
            self.max = self.max.max(v);
        }
    }

    /// Asymmetric int8 parameters `(scale, zero_point)` covering the range and
    /// zero (real 0 is exactly representable, as padding and ReLU need).
    pub fn params(&self) -> (f32, i32) {
        let (lo, hi) = (self.min.min(0.0), self.max.max(0.0));
        if hi <= lo || !(hi - lo).is_finite() {
            return (1.0, 0);
        }
        let scale = (hi - lo) / 255.0;
        let zero_point = (-128.0 - lo / scale).round().clamp(-128.0, 127.0) as i32;
        (scale, zero_point)
    }
}

/// Int32 bias of a layer: `round(bias / (s_in * s_w[o])) - z_in * sum_i q_w[o][i]`,
/// so that the kernel can multiply raw int8 activations.
pub fn quantize_bias(
    bias: &[f32],
    s_in: f32,
    z_in: i32,
    w_scales: &[f32],
    qw: &[i8],
    inp: usize,
) -> Vec<i32> {
    bias.iter()
        .zip(w_scales)
        .enumerate()
        .map(|(o, (&b, &sw))| {
            let col_sum: i64 = qw[o * inp..(o + 1) * inp].iter().map(|&q| q as i64).sum();
            let q = (b as f64 / (s_in as f64 * sw as f64)).round() as i64 - z_in as i64 * col_sum;
            q.clamp(i32::MIN as i64, i32::MAX as i64) as i32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multiplier_encodes_real_values() {
        for real in [0.5, 0.25, 1e-3, 0.7312, 1.0, 3.9, 1e-9] {
            let (m, shift) = quantize_multiplier(real);
            assert!((1 << 30..=i32::MAX).contains(&m), "{real}: {m}");
            let back = m as f64 * 2f64.powi(shift - 31);
            assert!((back - real).abs() <= real * 1e-9, "{real} -> {back}");
        }
        assert_eq!(quantize_multiplier(0.0), (0, 0));
        assert_eq!(quantize_multiplier(0.5), (1 << 30, 0));
    }

    #[test]
    fn weights_are_symmetric_per_channel() {
        // [inp = 2][out = 2]: channel 0 max 2.0, channel 1 max 0.5
        let (q, s) = quantize_weights(&[2.0, 0.5, -1.0, -0.25], 2, 2);
        assert_eq!(s, [2.0 / 127.0, 0.5 / 127.0]);
        assert_eq!(q, [127, -64, 127, -64]);
    }

    #[test]
    fn activation_params_cover_zero_exactly() {
        let mut r = Range::default();
        r.observe(&[0.5, 3.0]);
        let (s, z) = r.params();
        assert_eq!(z, -128);
        assert!((s - 3.0 / 255.0).abs() < 1e-9);
        let mut r = Range::default();
        r.observe(&[-1.0, 1.0]);
        let (s, z) = r.params();
        assert!(
            s * (-128 - z) as f32 <= -1.0 + s && s * (127 - z) as f32 >= 1.0 - s,
            "{s} {z}"
        );
    }

    #[test]
    fn bias_absorbs_the_input_zero_point() {
        let qw = [1i8, 2, 3, 4]; // [out = 2][inp = 2]
        let b = quantize_bias(&[1.0, 2.0], 0.5, 3, &[0.25, 0.5], &qw, 2);
        assert_eq!(b, [8 - 3 * 3, 8 - 3 * 7]);
    }
}
