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
/// and the per-channel scales (`w ~= scale[o] * q`, q in [-127, 127]), each
/// chosen to minimise its channel's squared error.
pub fn quantize_weights(w: &[f32], inp: usize, out: usize) -> (Vec<i8>, Vec<f32>) {
    let mut max = vec![0.0f32; out];
    for row in w.chunks_exact(out) {
        for (m, &v) in max.iter_mut().zip(row) {
            *m = m.max(v.abs());
        }
    }
    let scales: Vec<f32> = (0..out)
        .map(|o| {
            let column = || w.iter().skip(o).step_by(out).copied();
            mse_scale(column, max[o])
        })
        .collect();
    let mut q = vec![0i8; inp * out];
    for (i, row) in w.chunks_exact(out).enumerate() {
        for (o, &v) in row.iter().enumerate() {
            q[o * inp + i] = (v / scales[o]).round().clamp(-127.0, 127.0) as i8;
        }
    }
    (q, scales)
}

/// The scale of one output channel's symmetric int8 weights that minimises
/// the squared rounding and clipping error, searched over clipping the
/// largest magnitude `max` by 0 to 30 % in 1 % steps (1.0 if all are zero).
fn mse_scale<I: Iterator<Item = f32>>(column: impl Fn() -> I, max: f32) -> f32 {
    if max <= 0.0 {
        return 1.0;
    }
    let error = |scale: f32| -> f64 {
        column()
            .map(|v| {
                let e = v - scale * (v / scale).round().clamp(-127.0, 127.0);
                f64::from(e * e)
            })
            .sum()
    };
    (70..=100)
        .map(|pct| max * pct as f32 / 100.0 / 127.0)
        .map(|scale| (error(scale), scale))
        .min_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)))
        .map_or(max / 127.0, |(_, scale)| scale)
}

/// The f32 bias of a layer with weights `w` (`[inp][out]`) quantized to `q`
/// (`[out][inp]`, `scales` per output channel), corrected for the error the
/// quantized weights make on average: `bias[o] - sum_i (scales[o] q[o][i] -
/// w[i][o]) mean[i % c]`, where `mean` holds the `c` channel means of the
/// layer's input (input channels cycle along `inp`, as conv taps do). The
/// analytic bias correction of Nagel et al. ("Data-Free Quantization",
/// 2019), with the input means taken from calibration.
pub fn corrected_bias(bias: &[f32], w: &[f32], q: &[i8], scales: &[f32], mean: &[f64]) -> Vec<f32> {
    let out = bias.len();
    if out == 0 || mean.is_empty() {
        return bias.to_vec();
    }
    let inp = w.len() / out;
    bias.iter()
        .zip(scales)
        .enumerate()
        .map(|(o, (&b, &scale))| {
            let error: f64 = q[o * inp..(o + 1) * inp]
                .iter()
                .enumerate()
                .map(|(i, &q)| {
                    let e = f64::from(scale) * f64::from(q) - f64::from(w[i * out + o]);
                    e * mean[i % mean.len()]
                })
                .sum();
            (f64::from(b) - error) as f32
        })
        .collect()
}

/// The range of a tensor over the calibration inputs, and the spread of its
/// per-input extremes, from which the quantization range is chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Range {
    /// Smallest value seen.
    pub min: f32,
    /// Largest value seen.
    pub max: f32,
    /// Inputs observed.
    inputs: u32,
    /// Sums of the per-input minima and of their squares.
    min_sums: (f64, f64),
    /// Sums of the per-input maxima and of their squares.
    max_sums: (f64, f64),
}

/// How many standard deviations of the per-input extremes beyond their mean
/// the quantization range reaches, when that is wider than what calibration
/// saw: unseen inputs exceed the calibration maximum (with 24 inputs, 10-40 %
/// in the deep layers of the golden models, saturating those inputs).
const SPREAD_MARGIN: f64 = 3.0;

impl Range {
    /// Records one input's smallest and largest value of the tensor.
    pub fn observe(&mut self, lo: f32, hi: f32) {
        if self.inputs == 0 {
            (self.min, self.max) = (lo, hi);
        }
        self.min = self.min.min(lo);
        self.max = self.max.max(hi);
        self.inputs += 1;
        let add = |sums: &mut (f64, f64), v: f32| {
            sums.0 += f64::from(v);
            sums.1 += f64::from(v) * f64::from(v);
        };
        add(&mut self.min_sums, lo);
        add(&mut self.max_sums, hi);
    }

    /// The range to quantize to: what calibration saw, widened to the mean
    /// per-input extreme plus `SPREAD_MARGIN` standard deviations.
    pub fn quantized(&self) -> (f32, f32) {
        if self.inputs == 0 {
            return (0.0, 0.0);
        }
        let n = f64::from(self.inputs);
        let reach = |(sum, sum2): (f64, f64)| {
            let mean = sum / n;
            (
                mean,
                SPREAD_MARGIN * (sum2 / n - mean * mean).max(0.0).sqrt(),
            )
        };
        let (mean_min, spread_min) = reach(self.min_sums);
        let (mean_max, spread_max) = reach(self.max_sums);
        let lo = self.min.min((mean_min - spread_min) as f32);
        let hi = self.max.max((mean_max + spread_max) as f32);
        (lo, hi)
    }

    /// Asymmetric int8 parameters `(scale, zero_point)` covering the
    /// quantized range and zero (real 0 is exactly representable, as padding
    /// and ReLU need).
    pub fn params(&self) -> (f32, i32) {
        let (lo, hi) = self.quantized();
        let (lo, hi) = (lo.min(0.0), hi.max(0.0));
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
    fn a_lone_outlier_is_clipped_when_that_lowers_the_error() {
        // one output channel: 2,000 weights spread over +-0.5 and one at 1.0
        let mut w: Vec<f32> = (0..2000)
            .map(|i| (i * 7919 % 2000) as f32 / 2000.0 - 0.5)
            .collect();
        w.push(1.0);
        let (q, s) = quantize_weights(&w, w.len(), 1);
        let error = |scale: f32, q: &[i8]| -> f32 {
            w.iter()
                .zip(q)
                .map(|(&v, &q)| (v - scale * f32::from(q)).powi(2))
                .sum()
        };
        let plain: Vec<i8> = w.iter().map(|&v| (v * 127.0).round() as i8).collect();
        assert!(s[0] < 1.0 / 127.0, "the outlier is clipped: {}", s[0]);
        assert!(error(s[0], &q) < error(1.0 / 127.0, &plain));
    }

    #[test]
    fn corrected_bias_makes_the_mean_input_exact() {
        // [inp = 3][out = 2]; inputs cycle over c = 1 channel here and 3 below
        let w = [0.013, -0.71, 0.4, 0.0302, -0.9, 0.2];
        let (q, scales) = quantize_weights(&w, 3, 2);
        let bias = [0.5, -0.25];
        for mean in [vec![0.8], vec![0.8, -1.5, 2.0]] {
            let b = corrected_bias(&bias, &w, &q, &scales, &mean);
            for o in 0..2 {
                let x = |i: usize| mean[i % mean.len()];
                let exact: f64 = (0..3).map(|i| f64::from(w[i * 2 + o]) * x(i)).sum::<f64>()
                    + f64::from(bias[o]);
                let quantized: f64 = (0..3)
                    .map(|i| f64::from(scales[o]) * f64::from(q[o * 3 + i]) * x(i))
                    .sum::<f64>()
                    + f64::from(b[o]);
                assert!((exact - quantized).abs() < 1e-6, "{o}: {exact} {quantized}");
            }
        }
        assert_eq!(corrected_bias(&bias, &w, &q, &scales, &[]), bias);
    }

    #[test]
    fn ranges_reach_beyond_what_calibration_saw_when_inputs_vary() {
        let mut steady = Range::default();
        let mut varying = Range::default();
        for i in 0..10 {
            steady.observe(0.0, 2.0);
            varying.observe(0.0, 1.0 + (i % 2) as f32);
        }
        assert_eq!(steady.quantized(), (0.0, 2.0));
        // per-input maxima 1 and 2: mean 1.5, deviation 0.5
        let (lo, hi) = varying.quantized();
        assert_eq!(lo, 0.0);
        assert!((hi - 3.0).abs() < 1e-6, "{hi}");
    }

    #[test]
    fn activation_params_cover_zero_exactly() {
        let mut r = Range::default();
        r.observe(0.5, 3.0);
        let (s, z) = r.params();
        assert_eq!(z, -128);
        assert!((s - 3.0 / 255.0).abs() < 1e-9);
        let mut r = Range::default();
        r.observe(-1.0, 1.0);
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
