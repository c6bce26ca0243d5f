//! Building the int8 network from the float one and its calibration ranges:
//! the backbone and the per-point layers become int8 ops, the large matrices
//! (hidden1, gating, transform-net FCs) int8 weights, and the small,
//! precision-sensitive tail (normalisations, softmax, SE, the transforms)
//! stays f32, with quantize / dequantize ops where the two meet. The point
//! branch's NetVLAD (and the SE before it) read the int8 per-point features
//! directly ([`Layer::NetVladI8`], [`Layer::SqueezeExciteI8`]), so that the
//! `n x c` features are never widened to f32.

use std::collections::{HashMap, HashSet};

use anyhow::{ensure, Result};
use panoloc::format::Normalisation;
use panoloc::kernels::gemm::Act;
use panoloc::kernels::vlad::int8::VLAD_MAX_POINTS;

use crate::import::network::{DenseOutput, Layer, Network, QParams, QWeights, Value};
use crate::io::inputs::REFERENCE_NORMALISATION;
use crate::quantize::calibrate::Calibration;
use crate::quantize::feature_ranges::channel_quantization;
use crate::quantize::scheme::{corrected_bias, quantize_weights};

/// Maps values of the float network to their twins in the int8 one.
struct Builder<'a> {
    net: Network,
    calibration: &'a Calibration,
    old: &'a Network,
    int8: HashMap<Value, (Value, QParams)>,
    float: HashMap<Value, Value>,
    /// Old values squeeze-excited in place, whose int8 twin still holds the
    /// features before the SE: the value of the SE's gates.
    gates: HashMap<Value, Value>,
    /// Int8 twins quantized per channel: value and channels.
    channels: HashMap<Value, (Value, Vec<(f32, f32)>)>,
    /// Old values that stay int8 into the NetVLAD (see [`int8_tail_values`]).
    int8_tail: HashSet<Value>,
    /// Old values that float ops read (see [`float_read_values`]).
    float_readers: HashSet<Value>,
}

fn qweights(w: &[f32], inp: usize, out: usize) -> QWeights {
    let (values, scales) = quantize_weights(w, inp, out);
    QWeights { values, scales }
}

impl Builder<'_> {
    fn params(&self, v: Value) -> QParams {
        let (scale, zero_point) = self.calibration.ranges[v].params();
        QParams { scale, zero_point }
    }

    /// The int8 twin of old value `v` and its quantization, quantizing its
    /// f32 twin if needed.
    fn int8_params(&mut self, v: Value) -> (Value, QParams) {
        if let Some(&q) = self.int8.get(&v) {
            return q;
        }
        let src = self.float[&v];
        let q = self.params(v);
        let len = self.old.values[v];
        let dst = self.net.value_i8(len);
        self.net
            .push("quantize", Layer::Quantize { src, dst, len, q });
        self.int8.insert(v, (dst, q));
        (dst, q)
    }

    /// The f32 twin of old value `v`, dequantizing its int8 twin if needed.
    fn float(&mut self, v: Value) -> Value {
        if let Some(&f) = self.float.get(&v) {
            return f;
        }
        let (src, q) = self.int8[&v];
        let len = self.old.values[v];
        let dst = self.net.value(len);
        self.net
            .push("dequantize", Layer::Dequantize { src, dst, len, q });
        self.float.insert(v, dst);
        dst
    }

    fn new_int8(&mut self, old: Value) -> (Value, QParams) {
        let q = self.params(old);
        let v = self.net.value_i8(self.old.values[old]);
        self.int8.insert(old, (v, q));
        (v, q)
    }

    /// The int8 twin of the `c`-channel features `v` and the `(scale,
    /// offset)` of each channel (`x = scale * q + offset`): per channel if
    /// its producer quantized it so, else per tensor.
    fn features(&mut self, v: Value, c: usize) -> (Value, Vec<(f32, f32)>) {
        if let Some(f) = self.channels.get(&v) {
            return f.clone();
        }
        let (q, p) = self.int8_params(v);
        let offset = -(p.scale as f64 * p.zero_point as f64) as f32;
        (q, vec![(p.scale, offset); c])
    }

    /// Int8 weights of a layer reading old value `src`, and its bias
    /// corrected for their average error on `src`'s channel means (taken as
    /// raw RGB in [0, 1] when the layer reads `rgb`).
    fn weights(
        &self,
        src: Value,
        rgb: bool,
        weight: &[f32],
        bias: &[f32],
        inp: usize,
    ) -> (QWeights, Vec<f32>) {
        let q = qweights(weight, inp, bias.len());
        let mut mean = self
            .calibration
            .means
            .get(&src)
            .cloned()
            .unwrap_or_default();
        if rgb {
            // Reading `rgb` implies an image network, which has its normalisation.
            let n = self.old.normalisation.unwrap_or(REFERENCE_NORMALISATION);
            for (c, m) in mean.iter_mut().enumerate() {
                *m = *m * f64::from(n.std[c]) + f64::from(n.mean[c]);
            }
        }
        let bias = corrected_bias(bias, weight, &q.values, &q.scales, &mean);
        (q, bias)
    }

    fn new_float(&mut self, old: Value) -> Value {
        let v = self.net.value(self.old.values[old]);
        self.float.insert(old, v);
        v
    }
}

/// Folds the normalisation `(x - mean) / std` of an input in [0, 1] into a
/// conv weight `[taps * cin + c][cout]` and bias, and gives the int8 value
/// (of `v - 128`) closest to each channel's real zero, which padding taps
/// must read.
fn fold_normalization(
    weight: &[f32],
    bias: &[f32],
    cin: usize,
    cout: usize,
    norm: &Normalisation,
) -> (Vec<f32>, Vec<f32>, Option<Vec<i8>>) {
    let (mean, std) = (norm.mean, norm.std);
    let mut w = weight.to_vec();
    let mut b: Vec<f64> = bias.iter().map(|&v| v as f64).collect();
    for (p, row) in w.chunks_exact_mut(cout).enumerate() {
        let c = p % cin;
        for (o, v) in row.iter_mut().enumerate() {
            b[o] -= *v as f64 * mean[c] as f64 / std[c] as f64;
            *v = (*v as f64 / std[c] as f64) as f32;
        }
    }
    let fill = (0..cin)
        .map(|c| ((255.0 * mean[c]).round().clamp(0.0, 255.0) - 128.0) as i8)
        .collect();
    (w, b.iter().map(|&v| v as f32).collect(), Some(fill))
}

/// The int8 network of `net`, with activation scales and bias corrections
/// from `calibration` (see [`crate::quantize::calibrate::calibrate`]); the NetVLAD
/// features whose ranges it holds ([`crate::quantize::feature_ranges`]) are
/// quantized per channel when a dense layer without activation produces
/// them. With `u8_input` (image branch), the network takes raw u8 RGB and
/// the network's normalisation is folded into the first convolution.
pub fn quantize_network(
    net: &Network,
    calibration: &Calibration,
    u8_input: bool,
) -> Result<Network> {
    ensure!(
        !u8_input || net.branch == panoloc::Branch::Image,
        "u8 input is for the image branch"
    );
    ensure!(
        !u8_input || net.normalisation.is_some(),
        "u8 input needs the image normalisation to fold into the first layer"
    );
    ensure!(
        calibration.ranges.len() == net.values.len(),
        "one calibration range per value needed"
    );
    let int8_tail = int8_tail_values(net);
    let float_readers = float_read_values(net, &int8_tail);
    let mut b = Builder::new(net, calibration, int8_tail, float_readers);
    if u8_input {
        b.take_u8_input();
    }
    for node in &net.layers {
        b.quantize_layer(node.name.clone(), &node.layer)?;
    }
    b.net.output = b.float(net.output);
    Ok(b.net)
}

/// Features that only a NetVLAD without input normalisation reads (after an
/// optional SE in place): they stay int8, and the NetVLAD reads them so (up
/// to the point count the int8 NetVLAD takes).
fn int8_tail_values(net: &Network) -> HashSet<Value> {
    net.layers
        .iter()
        .filter_map(|node| match &node.layer {
            Layer::NetVlad {
                src,
                normalize: false,
                n,
                ..
            } if *n <= VLAD_MAX_POINTS => Some(*src),
            _ => None,
        })
        .filter(|&v| {
            net.layers.iter().all(|node| match &node.layer {
                // An SE of `v` (in place) becomes the gates of the NetVLAD.
                Layer::SqueezeExcite { .. } => true,
                Layer::NetVlad { src, normalize, .. } if *src == v => !normalize,
                other => !other.reads().contains(&v),
            })
        })
        .collect()
}

/// Values read by float ops (and the output): layers producing them give
/// f32 outputs.
fn float_read_values(net: &Network, int8_tail: &HashSet<Value>) -> HashSet<Value> {
    let mut float_readers: HashSet<Value> = HashSet::from([net.output]);
    for node in &net.layers {
        match &node.layer {
            Layer::Transform { src, matrix, .. } => float_readers.extend([*src, *matrix]),
            Layer::SqueezeExcite { x, .. } if !int8_tail.contains(x) => {
                float_readers.insert(*x);
            }
            Layer::NetVlad { src, .. } if !int8_tail.contains(src) => {
                float_readers.insert(*src);
            }
            Layer::Gating { src, .. } => {
                float_readers.insert(*src);
            }
            _ => {}
        }
    }
    float_readers
}

impl<'a> Builder<'a> {
    /// An int8 network to be built from `net`, its input still f32.
    fn new(
        net: &'a Network,
        calibration: &'a Calibration,
        int8_tail: HashSet<Value>,
        float_readers: HashSet<Value>,
    ) -> Self {
        let mut b = Builder {
            net: Network::new(net.branch, net.input_dims, net.values[net.input]),
            calibration,
            old: net,
            int8: HashMap::new(),
            float: HashMap::from([(net.input, 0)]),
            gates: HashMap::new(),
            channels: HashMap::new(),
            int8_tail,
            float_readers,
        };
        b.net.spherical = net.spherical;
        b.net.attention = net.attention;
        b.net.normalisation = net.normalisation;
        b
    }

    /// Makes the input raw u8 RGB: held as int8 (v - 128), real v / 255.
    fn take_u8_input(&mut self) {
        self.net.u8_input = true;
        self.net.int8[0] = true;
        self.float.clear();
        self.int8.insert(
            self.old.input,
            (
                0,
                QParams {
                    scale: 1.0 / 255.0,
                    zero_point: -128,
                },
            ),
        );
    }

    /// Appends the int8 (or, where it stays float, f32) twin of `layer`.
    fn quantize_layer(&mut self, name: String, layer: &Layer) -> Result<()> {
        let calibration = self.calibration;
        match layer {
            Layer::Conv {
                src,
                dst,
                residual,
                win,
                cin,
                cout,
                weight,
                bias,
                relu,
            } => {
                let reads_rgb = self.net.u8_input && *src == self.old.input;
                let (weight, bias, fill) = if reads_rgb {
                    let norm = self.old.normalisation.unwrap_or(REFERENCE_NORMALISATION);
                    fold_normalization(weight, bias, *cin, *cout, &norm)
                } else {
                    (weight.clone(), bias.clone(), None)
                };
                let fill =
                    fill.filter(|_| win.sampling != crate::import::network::Sampling::Spherical);
                let (weight, bias) =
                    self.weights(*src, reads_rgb, &weight, &bias, win.k * win.k * cin);
                let (src, input) = self.int8_params(*src);
                let residual = residual.map(|r| self.int8_params(r));
                let (dst, output) = self.new_int8(*dst);
                let layer = Layer::ConvI8 {
                    src,
                    dst,
                    residual,
                    win: *win,
                    cin: *cin,
                    cout: *cout,
                    weight,
                    bias,
                    input,
                    output,
                    relu: *relu,
                    fill,
                };
                self.net.push(name, layer);
            }
            Layer::MaxPool { src, dst, win, c } => {
                let (src, q) = self.int8_params(*src);
                let out = self.net.value_i8(self.old.values[*dst]);
                self.int8.insert(*dst, (out, q));
                self.net.push(
                    name,
                    Layer::MaxPoolI8 {
                        src,
                        dst: out,
                        win: *win,
                        c: *c,
                        q,
                    },
                );
            }
            Layer::Dense {
                src,
                dst,
                rows,
                inp,
                out,
                weight,
                bias,
                act,
            } if *inp <= 3 => {
                // Layers reading raw coordinates stay f32 (points come as f32).
                let src = self.float(*src);
                let dst = self.new_float(*dst);
                let layer = Layer::Dense {
                    src,
                    dst,
                    rows: *rows,
                    inp: *inp,
                    out: *out,
                    weight: weight.clone(),
                    bias: bias.clone(),
                    act: *act,
                };
                self.net.push(name, layer);
            }
            Layer::Dense {
                src,
                dst,
                rows,
                inp,
                out,
                weight,
                bias,
                act,
            } => {
                // the correction gives a layer without bias one
                let bias = bias.clone().unwrap_or_else(|| vec![0.0; *out]);
                let (weight, bias) = self.weights(*src, false, weight, &bias, *inp);
                let (src, input) = self.int8_params(*src);
                let f32_out = self.float_readers.contains(dst) || *act == Act::Sigmoid;
                let per_channel = calibration.features.get(dst).filter(|r| {
                    self.int8_tail.contains(dst) && *act == Act::None && r.len() == *out
                });
                let (new_dst, output) = if f32_out {
                    (self.new_float(*dst), DenseOutput::F32)
                } else if let Some(r) = per_channel {
                    let pairs: Vec<(f32, f32)> =
                        r.iter().map(|&r| channel_quantization(r)).collect();
                    let v = self.net.value_i8(rows * out);
                    self.channels.insert(*dst, (v, pairs.clone()));
                    (v, DenseOutput::Channels(pairs))
                } else {
                    let (v, q) = self.new_int8(*dst);
                    (v, DenseOutput::Tensor(q))
                };
                let layer = Layer::DenseI8 {
                    src,
                    dst: new_dst,
                    rows: *rows,
                    inp: *inp,
                    out: *out,
                    weight,
                    bias: Some(bias),
                    input,
                    output,
                    act: *act,
                };
                self.net.push(name, layer);
            }
            Layer::Transform {
                src,
                matrix,
                dst,
                rows,
                d,
            } => {
                let (src, matrix) = (self.float(*src), self.float(*matrix));
                let dst = self.new_float(*dst);
                self.net.push(
                    name,
                    Layer::Transform {
                        src,
                        matrix,
                        dst,
                        rows: *rows,
                        d: *d,
                    },
                );
            }
            Layer::MaxRows { src, dst, rows, c } => {
                if let Some(&(src, q)) = self.int8.get(src) {
                    let out = self.net.value_i8(*c);
                    self.int8.insert(*dst, (out, q));
                    self.net.push(
                        name,
                        Layer::MaxRowsI8 {
                            src,
                            dst: out,
                            rows: *rows,
                            c: *c,
                        },
                    );
                } else {
                    let src = self.float(*src);
                    let dst = self.new_float(*dst);
                    self.net.push(
                        name,
                        Layer::MaxRows {
                            src,
                            dst,
                            rows: *rows,
                            c: *c,
                        },
                    );
                }
            }
            Layer::SqueezeExcite {
                x,
                rows,
                c,
                hidden,
                fc1,
                fc2,
            } if self.int8_tail.contains(x) => {
                let (src, features) = self.features(*x, *c);
                let dst = self.net.value(*c);
                self.gates.insert(*x, dst);
                self.net.push(
                    format!("{name}.gates"),
                    Layer::SqueezeExciteI8 {
                        src,
                        dst,
                        rows: *rows,
                        c: *c,
                        hidden: *hidden,
                        fc1: fc1.clone(),
                        fc2: fc2.clone(),
                        features,
                    },
                );
            }
            Layer::SqueezeExcite {
                x,
                rows,
                c,
                hidden,
                fc1,
                fc2,
            } => {
                let fx = self.float(*x);
                self.int8.remove(x); // the SE rescales x in place: its int8 twin is stale
                self.net.push(
                    name,
                    Layer::SqueezeExcite {
                        x: fx,
                        rows: *rows,
                        c: *c,
                        hidden: *hidden,
                        fc1: fc1.clone(),
                        fc2: fc2.clone(),
                    },
                );
            }
            Layer::NetVlad {
                src,
                dst,
                n,
                c,
                k,
                assign,
                bias,
                centroids,
                ..
            } if self.int8_tail.contains(src) => {
                let gates = self.gates.get(src).copied();
                let (q, features) = self.features(*src, *c);
                let dst = self.new_float(*dst);
                let layer = Layer::NetVladI8 {
                    src: q,
                    gates,
                    dst,
                    n: *n,
                    c: *c,
                    k: *k,
                    assign: assign.clone(),
                    bias: bias.clone(),
                    centroids: centroids.clone(),
                    features,
                };
                self.net.push(name, layer);
            }
            Layer::NetVlad {
                src,
                dst,
                n,
                c,
                k,
                normalize,
                assign,
                bias,
                centroids,
            } => {
                let src = self.float(*src);
                let dst = self.new_float(*dst);
                let layer = Layer::NetVlad {
                    src,
                    dst,
                    n: *n,
                    c: *c,
                    k: *k,
                    normalize: *normalize,
                    assign: assign.clone(),
                    bias: bias.clone(),
                    centroids: centroids.clone(),
                };
                self.net.push(name, layer);
            }
            Layer::Gating {
                src,
                dst,
                d,
                weight,
                bias,
            } => {
                let (weight, bias) = self.weights(*src, false, weight, bias, *d);
                let input = self.params(*src);
                let src = self.float(*src);
                let dst = self.new_float(*dst);
                let layer = Layer::GatingI8 {
                    src,
                    dst,
                    d: *d,
                    weight,
                    bias,
                    input,
                };
                self.net.push(name, layer);
            }
            other => anyhow::bail!("layer `{name}` ({}) is already quantized", other.kind()),
        }
        Ok(())
    }
}
