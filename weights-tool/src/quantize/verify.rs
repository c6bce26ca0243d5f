//! `verify`: how far an int8 network is from its float original, layer by
//! layer (signal-to-quantization-noise ratio) and at the descriptor.

use std::collections::HashMap;

use anyhow::{anyhow, Result};
use panoloc::format::Precision;
use serde::Serialize;

use crate::emit::blob_writer::{write_blob, BlobStats};
use crate::import::network::{DenseOutput, Layer, Network, Value};
use crate::io::aligned_bytes::AlignedBytes;

/// Agreement of one layer's output.
#[derive(Clone, Debug, Serialize)]
pub struct LayerAgreement {
    /// Layer name (the reference's module path).
    pub name: String,
    /// Op kind in the int8 network.
    pub kind: String,
    /// `10 log10(sum x^2 / sum (x - x_int8)^2)` over all inputs, in dB.
    pub sqnr_db: f64,
}

/// The whole comparison.
#[derive(Clone, Debug, Serialize)]
pub struct Verification {
    /// Per layer, in execution order.
    pub layers: Vec<LayerAgreement>,
    /// Mean cosine similarity of the descriptors.
    pub cosine_mean: f32,
    /// Smallest cosine similarity of the descriptors.
    pub cosine_min: f32,
    /// Largest relative L2 error of the descriptors.
    pub max_rel_l2: f32,
    /// Cosine similarity of each input's descriptors, in input order.
    pub cosines: Vec<f32>,
    /// Retrieval among the inputs: the fraction of inputs whose nearest other
    /// input (largest descriptor dot product) is the same with the int8 as
    /// with the float descriptors (1 with fewer than 3 inputs).
    pub top1_agreement: f32,
}

/// For each descriptor (rows of `d` floats), the index of the nearest other one.
fn nearest_others(descriptors: &[Vec<f32>]) -> Vec<usize> {
    (0..descriptors.len())
        .map(|i| {
            (0..descriptors.len())
                .filter(|&j| j != i)
                .map(|j| {
                    let dot: f32 = descriptors[i]
                        .iter()
                        .zip(&descriptors[j])
                        .map(|(a, b)| a * b)
                        .sum();
                    (j, dot)
                })
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map_or(i, |(j, _)| j)
        })
        .collect()
}

fn read_f32(arena: &[u8], at: usize, len: usize) -> Vec<f32> {
    arena[at..at + 4 * len]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect()
}

/// How an int8 value is dequantized.
#[derive(Clone, Debug)]
enum Dequant {
    /// `scale * (q - zero_point)`.
    Tensor(f32, i32),
    /// `scale * q + offset` per channel, the channels cycling along a row.
    Channels(Vec<(f32, f32)>),
}

/// The quantization of every int8 value of `net`.
fn int8_params(net: &Network) -> HashMap<Value, Dequant> {
    let mut q = HashMap::new();
    for node in &net.layers {
        match &node.layer {
            Layer::Quantize { dst, q: p, .. }
            | Layer::MaxPoolI8 { dst, q: p, .. }
            | Layer::ConvI8 { dst, output: p, .. }
            | Layer::DenseI8 {
                dst,
                output: DenseOutput::Tensor(p),
                ..
            } => {
                q.insert(*dst, Dequant::Tensor(p.scale, p.zero_point));
            }
            Layer::DenseI8 {
                dst,
                output: DenseOutput::Channels(ch),
                ..
            } => {
                q.insert(*dst, Dequant::Channels(ch.clone()));
            }
            Layer::MaxRowsI8 { src, dst, .. } => {
                if let Some(p) = q.get(src).cloned() {
                    q.insert(*dst, p);
                }
            }
            _ => {}
        }
    }
    q
}

struct Runner {
    blob: AlignedBytes,
    stats: BlobStats,
}

impl Runner {
    fn new(net: &Network, precision: Precision) -> Result<Self> {
        let (blob, stats) = write_blob(net, precision)?;
        Ok(Runner {
            blob: AlignedBytes::new(&blob),
            stats,
        })
    }

    /// Runs `input` (as raw RGB if the blob takes u8 input), calling `seen(op, arena)` after each op; returns the descriptor.
    fn run(
        &self,
        input: &[f32],
        mut seen: impl FnMut(usize, &[u8], &BlobStats),
    ) -> Result<Vec<f32>> {
        let model = self.blob.model()?;
        let mut arena = vec![0u8; model.arena_bytes()];
        let mut out = vec![0.0; model.descriptor_len()];
        let seen = |i, a: &[u8]| seen(i, a, &self.stats);
        if model.header().u8_input {
            let norm = model
                .normalisation()
                .ok_or_else(|| anyhow!("a u8-input blob without its normalisation"))?;
            let rgb = crate::io::inputs::denormalize_rgb(input, &norm);
            model.embed_image_u8_traced(&rgb, &mut arena, &mut out, seen)
        } else {
            model.embed_traced(input, &mut arena, &mut out, seen)
        }
        .map_err(|e| anyhow!("{e}"))?;
        Ok(out)
    }
}

/// Compares `int8` (built by [`crate::quantize::lower::quantize_network`] from
/// `float`) with `float` on `inputs`. Layers are matched by name.
pub fn verify(float: &Network, int8: &Network, inputs: &[Vec<f32>]) -> Result<Verification> {
    let (fr, qr) = (
        Runner::new(float, Precision::F32)?,
        Runner::new(int8, Precision::Int8)?,
    );
    let qparams = int8_params(int8);
    let mut energy: HashMap<&str, (f64, f64)> = HashMap::new();
    let (mut cosines, mut max_rel) = (Vec::new(), 0.0f32);
    let (mut wants, mut gots) = (Vec::new(), Vec::new());
    for input in inputs {
        let mut reference: HashMap<&str, Vec<f32>> = HashMap::new();
        let want = fr.run(input, |i, arena, stats| {
            let node = &float.layers[i];
            let v = node.layer.writes();
            reference.insert(
                node.name.as_str(),
                read_f32(arena, stats.value_offsets[v], float.values[v]),
            );
        })?;
        let got = qr.run(input, |i, arena, stats| {
            let node = &int8.layers[i];
            let Some(want) = reference.get(node.name.as_str()) else {
                return;
            };
            let v = node.layer.writes();
            let at = stats.value_offsets[v];
            let bytes = &arena[at..at + int8.values[v]];
            let have: Vec<f32> = match qparams.get(&v) {
                Some(Dequant::Tensor(scale, zp)) if int8.int8[v] => bytes
                    .iter()
                    .map(|&b| scale * (b as i8 as i32 - zp) as f32)
                    .collect(),
                Some(Dequant::Channels(ch)) if int8.int8[v] => bytes
                    .iter()
                    .zip(ch.iter().cycle())
                    .map(|(&b, &(scale, offset))| scale * f32::from(b as i8) + offset)
                    .collect(),
                _ => read_f32(arena, at, int8.values[v]),
            };
            let e = energy.entry(node.name.as_str()).or_default();
            for (x, y) in want.iter().zip(&have) {
                e.0 += (*x as f64).powi(2);
                e.1 += (*x as f64 - *y as f64).powi(2);
            }
        })?;
        let dot: f32 = want.iter().zip(&got).map(|(a, b)| a * b).sum();
        let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        let cos = dot / (norm(&want) * norm(&got));
        let err: f32 = want
            .iter()
            .zip(&got)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt();
        cosines.push(cos);
        max_rel = max_rel.max(err / norm(&want));
        wants.push(want);
        gots.push(got);
    }
    let top1_agreement = if inputs.len() < 3 {
        1.0
    } else {
        let (a, b) = (nearest_others(&wants), nearest_others(&gots));
        a.iter().zip(&b).filter(|(x, y)| x == y).count() as f32 / inputs.len() as f32
    };
    let layers = int8
        .layers
        .iter()
        .filter_map(|n| {
            let (s, e) = energy.get(n.name.as_str())?;
            Some(LayerAgreement {
                name: n.name.clone(),
                kind: n.layer.kind().into(),
                sqnr_db: 10.0 * (s / e.max(1e-30)).log10(),
            })
        })
        .collect();
    Ok(Verification {
        layers,
        cosine_mean: cosines.iter().sum::<f32>() / inputs.len() as f32,
        cosine_min: cosines.iter().copied().fold(f32::INFINITY, f32::min),
        max_rel_l2: max_rel,
        cosines,
        top1_agreement,
    })
}
