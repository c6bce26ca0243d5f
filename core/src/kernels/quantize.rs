//! Per-tensor int8 quantization and dequantization (TFLite's rounding).

use crate::error::{Error, Result};

/// Quantizes `out[i] = clamp(round(x[i] / scale) + zero_point, -128, 127)`
/// as TFLite does (`f32` division, `round` half away from zero); NaN maps to
/// `zero_point`, infinities saturate. `scale` must be finite and positive and
/// `zero_point` in `-128 ..= 127`; lengths must match, else
/// [`Error::BadGraph`].
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn quantize(x: &[f32], scale: f32, zero_point: i32, out: &mut [i8]) -> Result<()> {
    if x.len() != out.len()
        || !(scale.is_finite() && scale > 0.0)
        || !(-128..=127).contains(&zero_point)
    {
        return Err(Error::BadGraph);
    }
    for (o, &v) in out.iter_mut().zip(x) {
        let q = round_half_away_clamped(v / scale, -128 - zero_point, 127 - zero_point);
        *o = (q + zero_point) as i8;
    }
    Ok(())
}

/// `libm::roundf(y) as i32` (half away from zero, saturating, NaN to 0)
/// without a call, so that loops over it vectorise: `as` truncates toward
/// zero, the remainder `y - t` is exact, and a remainder of at least one half
/// moves one step away from zero.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn round_half_away(y: f32) -> i32 {
    let t = y as i32;
    let frac = y - t as f32;
    t.saturating_add(i32::from(frac >= 0.5) - i32::from(frac <= -0.5))
}

/// `round_half_away(y).max(lo).min(hi)`, exact for `|lo|, |hi| <= 2^24`,
/// with a plain float-to-integer conversion, which vectorises where the
/// saturating `as` of [`round_half_away`] does not (x86-64 converts that
/// lane by lane): `y` is first limited to `[lo - 1, hi + 1]` (NaN to 0),
/// which leaves the result unchanged since rounding is monotonic.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn round_half_away_clamped(y: f32, lo: i32, hi: i32) -> i32 {
    // Within +-2^30 whatever the bounds, so the conversion below is sound.
    const LIMIT: f32 = 1_073_741_824.0;
    let below = (lo as f32 - 1.0).max(-LIMIT);
    let above = (hi as f32 + 1.0).min(LIMIT);
    let y = if y.is_nan() {
        0.0
    } else {
        y.max(below).min(above)
    };
    // SAFETY: `y` is finite and within +-2^30, so it is representable in
    // `i32` (the condition of `to_int_unchecked`).
    let t: i32 = unsafe { y.to_int_unchecked() };
    let frac = y - t as f32;
    (t + i32::from(frac >= 0.5) - i32::from(frac <= -0.5))
        .max(lo)
        .min(hi)
}

/// Dequantizes `out[i] = scale * (q[i] - zero_point)` (one `f32` rounding).
/// Lengths must match, else [`Error::BadGraph`].
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn dequantize(q: &[i8], scale: f32, zero_point: i32, out: &mut [f32]) -> Result<()> {
    if q.len() != out.len() {
        return Err(Error::BadGraph);
    }
    for (o, &v) in out.iter_mut().zip(q) {
        *o = scale * (i32::from(v).wrapping_sub(zero_point)) as f32;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn int8_quantize_round_trip_and_saturation() {
        let x = [
            0.0f32,
            0.25,
            -0.25,
            0.75,
            1e9,
            -1e9,
            f32::NAN,
            f32::INFINITY,
            12.7,
            -12.8,
            0.05,
        ];
        let mut q = [0i8; 11];
        quantize(&x, 0.5, -1, &mut q).unwrap();
        // 0.25 / 0.5 = 0.5 -> 1 (away from zero); -0.5 -> -1; 1.5 -> 2.
        assert_eq!(q, [-1, 0, -2, 1, 127, -128, -1, 127, 24, -27, -1]);
        quantize(&x, 0.1, 0, &mut q).unwrap();
        assert_eq!(&q[8..], &[127, -128, 1]);
        let mut back = [0.0f32; 11];
        dequantize(&q, 0.1, 0, &mut back).unwrap();
        assert_eq!(back[8], 0.1 * 127.0);
        assert_eq!(back[9], -0.1 * 128.0);
        let bad = Err(Error::BadGraph);
        assert_eq!(quantize(&x, 0.5, 0, &mut q[..10]), bad);
        assert_eq!(quantize(&x, 0.0, 0, &mut q), bad);
        assert_eq!(quantize(&x, -1.0, 0, &mut q), bad);
        assert_eq!(quantize(&x, f32::NAN, 0, &mut q), bad);
        assert_eq!(quantize(&x, f32::INFINITY, 0, &mut q), bad);
        assert_eq!(quantize(&x, 1.0, 128, &mut q), bad);
        assert_eq!(dequantize(&q, 0.1, 0, &mut back[..3]), bad);
        // Every code round-trips.
        let all: Vec<i8> = (-128..=127).collect();
        let mut f = vec![0.0f32; 256];
        dequantize(&all, 0.037, 5, &mut f).unwrap();
        let mut again = vec![0i8; 256];
        quantize(&f, 0.037, 5, &mut again).unwrap();
        let want: Vec<i8> = all
            .iter()
            .map(|&v| (i32::from(v)).clamp(-128, 127) as i8)
            .collect();
        assert_eq!(again, want);
    }

    #[test]
    fn round_half_away_equals_libm_roundf() {
        let mut seed = 0x1234_5678u32;
        let mut specials = [
            0.5f32,
            -0.5,
            1.5,
            -1.5,
            2.5,
            0.49999997,
            -0.49999997,
            8388607.5,
            2147483648.0,
            -2147483904.0,
            1e30,
            -1e30,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            0.0,
            -0.0,
        ]
        .to_vec();
        for _ in 0..200_000 {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            specials.push(f32::from_bits(seed));
        }
        for y in specials {
            assert_eq!(round_half_away(y), libm::roundf(y) as i32, "{y}");
        }
    }

    #[test]
    fn round_half_away_clamped_equals_round_then_clamp() {
        let mut seed = 0x9e37_79b9u32;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 17;
            seed ^= seed << 5;
            seed
        };
        let bounds = [
            (-128, 127),
            (-255, 0),
            (0, 255),
            (-32767, 32767),
            (0, 65535),
            (-(1 << 24), 1 << 24),
            (5, 5),
        ];
        for (lo, hi) in bounds {
            for i in 0..100_000 {
                let y = match i % 3 {
                    0 => f32::from_bits(next()),
                    1 => (next() as i32 >> 12) as f32 * 0.25,
                    _ => (next() as i32 >> 20) as f32 + 0.5,
                };
                let want = round_half_away(y).clamp(lo, hi);
                assert_eq!(
                    round_half_away_clamped(y, lo, hi),
                    want,
                    "{y} in {lo}..={hi}"
                );
            }
            for y in [
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
                lo as f32 - 0.5,
                hi as f32 + 0.5,
            ] {
                assert_eq!(
                    round_half_away_clamped(y, lo, hi),
                    round_half_away(y).clamp(lo, hi)
                );
            }
        }
        // Bounds beyond the exact range never make it unsound.
        assert_eq!(round_half_away_clamped(3e9, i32::MIN, i32::MAX), 1 << 30);
    }
}
