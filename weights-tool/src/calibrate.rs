//! Calibration: running the float network on sample inputs and recording the
//! range of every activation, from which int8 scales are chosen.

use anyhow::{anyhow, ensure, Result};
use indicatif::{ProgressBar, ProgressStyle};
use panoloc::format::Precision;

use crate::blob_file::AlignedBytes;
use crate::network::Network;
use crate::quantize::Range;
use crate::write::write_blob;

/// The range of every value of `net` over `inputs` (with the spread of its
/// per-input extremes), run in f32 by `panoloc`.
/// Shows a progress bar on a terminal.
pub fn calibrate(net: &Network, inputs: &[Vec<f32>]) -> Result<Vec<Range>> {
    ensure!(!inputs.is_empty(), "calibration needs at least one input");
    let (blob, stats) = write_blob(net, Precision::F32)?;
    let blob = AlignedBytes::new(&blob);
    let model = panoloc::Model::from_blob(blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut out = vec![0.0; model.descriptor_len()];
    let mut ranges = vec![Range::default(); net.values.len()];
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
        let mut widen = |v: usize, values: Vec<f32>| {
            let (lo, hi) = seen[v].unwrap_or((f32::INFINITY, f32::NEG_INFINITY));
            seen[v] = Some(
                values
                    .iter()
                    .fold((lo, hi), |(lo, hi), &x| (lo.min(x), hi.max(x))),
            );
        };
        model
            .embed_traced(input, &mut arena, &mut out, |i, arena| {
                if i == 0 {
                    widen(net.input, read(arena, net.input));
                }
                let v = net.layers[i].layer.writes();
                widen(v, read(arena, v));
            })
            .map_err(|e| anyhow!("calibration run failed: {e}"))?;
        for (range, extremes) in ranges.iter_mut().zip(seen) {
            if let Some((lo, hi)) = extremes {
                range.observe(lo, hi);
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(ranges)
}
