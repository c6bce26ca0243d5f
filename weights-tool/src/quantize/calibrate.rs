//! Calibration: running the float network once on each sample input and
//! recording, in that one pass, the range of every activation, from which
//! int8 scales are chosen, the channel means of the inputs of weighted
//! layers, from which their biases are corrected, and the per-channel ranges
//! of the NetVLAD features ([`crate::quantize::feature_ranges`]).

use std::collections::HashMap;

use anyhow::{anyhow, ensure, Result};
use indicatif::{ProgressBar, ProgressStyle};
use panoloc::format::Precision;

use crate::emit::blob_writer::write_blob;
use crate::import::network::{Layer, Network, Value};
use crate::io::aligned_bytes::AlignedBytes;
use crate::quantize::feature_ranges::{self, FeatureRanges};
use crate::quantize::scheme::Range;

/// What calibration measured of the float network.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// The range of every value (with the spread of its per-input extremes).
    pub ranges: Vec<Range>,
    /// For every value that a weighted layer (conv, dense, gating) reads, the
    /// mean of each of its channels (channels innermost) over all inputs and
    /// positions.
    pub means: HashMap<Value, Vec<f64>>,
    /// The per-channel ranges of the features of every NetVLAD without input
    /// normalisation (see [`feature_ranges::observe`]).
    pub features: FeatureRanges,
}

#[cfg(test)]
thread_local! {
    /// Float inferences run by calibration on this thread (tests count them).
    pub static FLOAT_RUNS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// The value a weighted layer reads and its channel count.
fn weighted_input(layer: &Layer) -> Option<(Value, usize)> {
    match *layer {
        Layer::Conv { src, cin, .. } => Some((src, cin)),
        Layer::Dense { src, inp, .. } => Some((src, inp)),
        Layer::Gating { src, d, .. } => Some((src, d)),
        _ => None,
    }
}

/// The kernels of every float run of a conversion: `requested` made
/// [reproducible](panoloc::Kernels::reproducible), whose f32 results are the
/// same bits in every variant, on every host and build (separate multiply
/// and add in the reference's order; fused multiply-adds round
/// differently, which moved scales, biases and multipliers of int8 blobs
/// between hosts).
pub fn reproducible(requested: panoloc::Kernels) -> panoloc::Kernels {
    requested.reproducible()
}

/// Calibrates `net` on `inputs`, run in f32 by `panoloc` with the
/// [`reproducible`] kernels. Shows a progress bar on a terminal.
pub fn calibrate(net: &Network, inputs: &[Vec<f32>]) -> Result<Calibration> {
    calibrate_with(net, inputs, panoloc::Kernels::detect())
}

/// [`calibrate`] asked to run kernel variant `kernels` (it runs the
/// [`reproducible`] one).
pub fn calibrate_with(
    net: &Network,
    inputs: &[Vec<f32>],
    kernels: panoloc::Kernels,
) -> Result<Calibration> {
    ensure!(!inputs.is_empty(), "calibration needs at least one input");
    let (blob, stats) = write_blob(net, Precision::F32)?;
    let blob = AlignedBytes::new(&blob);
    let model = panoloc::Model::from_blob_with(blob.bytes(), reproducible(kernels))
        .map_err(|e| anyhow!("{e}"))?;
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut out = vec![0.0; model.descriptor_len()];
    let mut ranges = vec![Range::default(); net.values.len()];
    let channels: HashMap<Value, usize> = net
        .layers
        .iter()
        .filter_map(|n| weighted_input(&n.layer))
        .collect();
    let mut sums: HashMap<Value, Vec<f64>> =
        channels.iter().map(|(&v, &c)| (v, vec![0.0; c])).collect();
    let mut feature_ranges = feature_ranges::unseen(net);
    let read = |arena: &[u8], v: usize| -> Vec<f32> {
        let start = stats.value_offsets[v];
        arena[start..start + 4 * net.values[v]]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect()
    };
    let bar = ProgressBar::new(inputs.len() as u64).with_style(
        ProgressStyle::with_template("calibrating {bar:30} {pos}/{len} inputs ({eta})")
            .expect("valid template"),
    );
    for input in inputs {
        // this input's extremes of every value (an in-place layer writes a value twice)
        let mut seen: Vec<Option<(f32, f32)>> = vec![None; net.values.len()];
        // and the channel sums of the inputs of weighted layers, as last written
        let mut written: HashMap<Value, Vec<f64>> = HashMap::new();
        let mut widen = |v: usize, values: Vec<f32>| {
            let (lo, hi) = seen[v].unwrap_or((f32::INFINITY, f32::NEG_INFINITY));
            seen[v] = Some(
                values
                    .iter()
                    .fold((lo, hi), |(lo, hi), &x| (lo.min(x), hi.max(x))),
            );
            if let Some(&c) = channels.get(&v) {
                let mut sum = vec![0.0; c];
                for (i, &x) in values.iter().enumerate() {
                    sum[i % c] += f64::from(x);
                }
                written.insert(v, sum);
            }
        };
        model
            .embed_traced(input, &mut arena, &mut out, |i, arena| {
                if i == 0 {
                    widen(net.input, read(arena, net.input));
                }
                let layer = &net.layers[i].layer;
                let v = layer.writes();
                let values = read(arena, v);
                feature_ranges::observe(&mut feature_ranges, layer, &values);
                widen(v, values);
            })
            .map_err(|e| anyhow!("calibration run failed: {e}"))?;
        #[cfg(test)]
        FLOAT_RUNS.with(|n| n.set(n.get() + 1));
        for (range, extremes) in ranges.iter_mut().zip(seen) {
            if let Some((lo, hi)) = extremes {
                range.observe(lo, hi);
            }
        }
        for (v, sum) in written {
            for (total, s) in sums.get_mut(&v).into_iter().flatten().zip(sum) {
                *total += s;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let means = sums
        .into_iter()
        .map(|(v, sum)| {
            let count = (inputs.len() * net.values[v] / channels[&v]).max(1) as f64;
            (v, sum.into_iter().map(|s| s / count).collect())
        })
        .collect();
    Ok(Calibration {
        ranges,
        means,
        features: feature_ranges,
    })
}
