//! Per-channel ranges of the point branch's NetVLAD features, which int8
//! blobs quantize per channel ([`crate::import::network::DenseOutput::Channels`]):
//! the 1024 channels of the last per-point layer have ranges far apart, and
//! one scale for all of them would spend most of its 256 steps on the widest.

use std::collections::HashMap;

use crate::import::network::{Layer, Network, Value};

/// Per NetVLAD feature value, the `(min, max)` of each channel seen in
/// calibration.
pub type FeatureRanges = HashMap<Value, Vec<(f32, f32)>>;

/// How much wider than its calibrated range a channel's quantization
/// reaches: half the range again (a quarter on each side), so that values a
/// little beyond the calibration set are not clipped.
pub const MARGIN: f32 = 1.5;

/// The features of every NetVLAD without input normalisation in `net`
/// (`[rows][c]` values), each channel not yet seen (`(inf, -inf)`): what
/// [`observe`] widens during calibration ([`crate::quantize::calibrate::calibrate`]).
pub fn unseen(net: &Network) -> FeatureRanges {
    net.layers
        .iter()
        .filter_map(|node| match node.layer {
            Layer::NetVlad {
                src,
                c,
                normalize: false,
                ..
            } => Some((src, vec![(f32::INFINITY, f32::NEG_INFINITY); c])),
            _ => None,
        })
        .collect()
}

/// Widens `ranges` by the `values` that `layer` wrote, if they are NetVLAD
/// features, as the layer producing them writes them (a
/// squeeze-and-excitation in place rewrites them afterwards and is skipped).
pub fn observe(ranges: &mut FeatureRanges, layer: &Layer, values: &[f32]) {
    if matches!(layer, Layer::SqueezeExcite { .. }) {
        return;
    }
    let Some(per) = ranges.get_mut(&layer.writes()) else {
        return;
    };
    for row in values.chunks_exact(per.len()) {
        for (r, &x) in per.iter_mut().zip(row) {
            *r = (r.0.min(x), r.1.max(x));
        }
    }
}

/// The symmetric int8 quantization of a channel seen in `(min, max)`,
/// centred on the middle of the range: `(scale, offset)` with the real value
/// `scale * q + offset`, `q` in `-127 ..= 127` covering [`MARGIN`] times the
/// range (scale 1 around the value for a constant channel, around 0 for one
/// never seen or not finite).
pub fn channel_quantization((min, max): (f32, f32)) -> (f32, f32) {
    let span = max - min;
    if span.is_finite() && span > 0.0 {
        (span * MARGIN / 254.0, min + span / 2.0)
    } else if min.is_finite() && min == max {
        (1.0, min)
    } else {
        (1.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_quantization_covers_the_range_with_margin() {
        let (s, o) = channel_quantization((-1.0, 3.0));
        assert_eq!(o, 1.0);
        assert!((s * 127.0 - 2.0 * MARGIN).abs() < 1e-6);
        assert_eq!(channel_quantization((2.5, 2.5)), (1.0, 2.5));
        assert_eq!(
            channel_quantization((f32::INFINITY, f32::NEG_INFINITY)),
            (1.0, 0.0)
        );
        assert_eq!(channel_quantization((f32::NAN, 1.0)), (1.0, 0.0));
    }
}
