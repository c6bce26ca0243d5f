//! Per-channel ranges of the point branch's NetVLAD features, which int8
//! blobs quantize per channel ([`crate::network::DenseOutput::Channels`]):
//! the 1024 channels of the last per-point layer have ranges far apart, and
//! one scale for all of them would spend most of its 256 steps on the widest.

use std::collections::HashMap;

use anyhow::{anyhow, Result};
use panoloc::format::Precision;

use crate::blob_file::AlignedBytes;
use crate::network::{Layer, Network, Value};
use crate::write::write_blob;

/// Per NetVLAD feature value, the `(min, max)` of each channel seen in
/// calibration.
pub type FeatureRanges = HashMap<Value, Vec<(f32, f32)>>;

/// How much wider than its calibrated range a channel's quantization
/// reaches: half the range again (a quarter on each side), so that values a
/// little beyond the calibration set are not clipped.
pub const MARGIN: f32 = 1.5;

/// The per-channel ranges of the features of every NetVLAD without input
/// normalisation in `net` (`[rows][c]` values, as the layer producing them
/// writes them, before any squeeze-and-excitation in place), over `inputs`
/// run in f32 by `panoloc` with the [`crate::calibrate::reproducible`]
/// kernels. Empty, without running anything, if `net` has no such NetVLAD.
pub fn feature_ranges(net: &Network, inputs: &[Vec<f32>]) -> Result<FeatureRanges> {
    feature_ranges_with(net, inputs, panoloc::Kernels::detect())
}

/// [`feature_ranges`] asked to run kernel variant `kernels` (it runs the
/// [`crate::calibrate::reproducible`] one).
pub fn feature_ranges_with(
    net: &Network,
    inputs: &[Vec<f32>],
    kernels: panoloc::Kernels,
) -> Result<FeatureRanges> {
    let mut ranges: FeatureRanges = net
        .layers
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
        .collect();
    if ranges.is_empty() {
        return Ok(ranges);
    }
    let (blob, stats) = write_blob(net, Precision::F32)?;
    let blob = AlignedBytes::new(&blob);
    let model =
        panoloc::Model::from_blob_with(blob.bytes(), crate::calibrate::reproducible(kernels))
            .map_err(|e| anyhow!("{e}"))?;
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut out = vec![0.0; model.descriptor_len()];
    for input in inputs {
        model
            .embed_traced(input, &mut arena, &mut out, |i, arena| {
                let layer = &net.layers[i].layer;
                let v = layer.writes();
                let Some(per) = ranges.get_mut(&v) else {
                    return;
                };
                if matches!(layer, Layer::SqueezeExcite { .. }) {
                    return;
                }
                let start = stats.value_offsets[v];
                let bytes = &arena[start..start + 4 * net.values[v]];
                for row in bytes.chunks_exact(4 * per.len()) {
                    for (r, b) in per.iter_mut().zip(row.chunks_exact(4)) {
                        let x = f32::from_le_bytes(b.try_into().expect("4 bytes"));
                        *r = (r.0.min(x), r.1.max(x));
                    }
                }
            })
            .map_err(|e| anyhow!("feature calibration run failed: {e}"))?;
    }
    Ok(ranges)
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
