//! Writing a planned [`Network`] as a blob in the layout of [`panoloc::format`].

use std::collections::HashMap;

use anyhow::{Context, Result};
use panoloc::format::{self, field, DType, Precision, ALIGN, HEADER_BYTES, SECTION_ENTRY_BYTES};

/// Alignment of every section in a written blob: `panoloc`'s one alignment
/// of blobs and arenas in memory, a cache line (a multiple of the format's
/// `ALIGN`).
const SECTION_ALIGN: usize = panoloc::aligned::ALIGN;
const _: () = assert!(SECTION_ALIGN.is_multiple_of(ALIGN));
use panoloc::graph::{flag, opcode, scratch_bytes, word, OpRecord, NONE, QPARAM_HEAD};
use panoloc::kernels::gemm::Act;

use crate::emit::plan::{peak_live_bytes, plan, Buffer};
use crate::emit::sphere_grid::{build_bilinear, build_nearest};
use crate::import::network::{DenseOutput, Layer, Network, QParams, QWeights, Sampling, Window};
use crate::quantize::scheme::quantize_multiplier;

/// Sizes and layout of a written blob.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct BlobStats {
    /// Arena byte offset of every value of the network.
    pub value_offsets: Vec<usize>,
    /// Arena bytes of the plan.
    pub arena_bytes: usize,
    /// Largest sum of buffers alive during one op (a lower bound of the plan).
    pub peak_live_bytes: usize,
    /// Total blob bytes.
    pub blob_bytes: usize,
}

/// Collects sections, sharing identical spherical tables between layers.
struct Sections {
    list: Vec<(DType, Vec<u8>, usize)>,
    tables: HashMap<(Window, bool), (u32, u32)>,
    precision: Precision,
}

impl Sections {
    fn add(&mut self, dtype: DType, bytes: Vec<u8>, elems: usize) -> u32 {
        self.list.push((dtype, bytes, elems));
        // Section ids are checked against MAX_SECTIONS before the blob is laid out.
        (self.list.len() - 1) as u32
    }

    fn f32s(&mut self, v: &[f32]) -> u32 {
        self.add(
            DType::F32,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            v.len(),
        )
    }

    fn weights(&mut self, v: &[f32]) -> u32 {
        match self.precision {
            // Int8 blobs keep the weights of their float layers (the tail) in f32.
            Precision::F32 | Precision::Int8 => self.f32s(v),
            Precision::F16 => {
                let bytes = v
                    .iter()
                    .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
                    .collect();
                self.add(DType::F16, bytes, v.len())
            }
        }
    }

    fn i8s(&mut self, v: &[i8]) -> u32 {
        self.add(DType::I8, v.iter().map(|&x| x as u8).collect(), v.len())
    }

    fn i32s(&mut self, v: &[i32]) -> u32 {
        self.add(
            DType::I32,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            v.len(),
        )
    }

    /// The parameter section of an int8 op: 8 header words, then one
    /// `(multiplier, shift)` (or `(scale bits, 0)`) pair per channel.
    fn params(&mut self, head: &[i32], channels: &[(i32, i32)]) -> u32 {
        let mut words = [0i32; QPARAM_HEAD].to_vec();
        words[..head.len()].copy_from_slice(head);
        words.extend(channels.iter().flat_map(|&(a, b)| [a, b]));
        self.i32s(&words)
    }

    fn opt_f32s(&mut self, v: &Option<Vec<f32>>) -> u32 {
        v.as_ref().map_or(NONE, |v| self.f32s(v))
    }

    /// (rows, exceptions) sections of a spherical layer (exceptions NONE for pools).
    fn tables(&mut self, win: &Window, nearest: bool) -> Result<(u32, u32)> {
        let key = (*win, nearest);
        if let Some(&ids) = self.tables.get(&key) {
            return Ok(ids);
        }
        let ids = if nearest {
            let t = build_nearest(win.h, win.w, win.k, win.stride)?;
            let rows = self.add(
                DType::U32,
                t.rows.iter().flat_map(|x| x.to_le_bytes()).collect(),
                t.rows.len(),
            );
            let ex = self.add(
                DType::U16,
                t.exceptions.iter().flat_map(|x| x.to_le_bytes()).collect(),
                t.exceptions.len(),
            );
            (rows, ex)
        } else {
            let rows = build_bilinear(win.h, win.w, win.k, win.stride)?;
            (
                self.add(
                    DType::U32,
                    rows.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    rows.len(),
                ),
                NONE,
            )
        };
        self.tables.insert(key, ids);
        Ok(ids)
    }
}

/// Clamp bounds of an int8 output: ReLU clamps at the zero point.
fn clamp(relu: bool, q: &QParams) -> (i32, i32) {
    (if relu { q.zero_point.max(-128) } else { -128 }, 127)
}

/// Per-channel output stage: requantization `s_in * s_w / s_out` for int8
/// outputs, or the dequantization scale `s_in * s_w` (as f32 bits, shift 0)
/// for f32 outputs.
fn requants(input: QParams, weight: &QWeights, output: Option<QParams>) -> Vec<(i32, i32)> {
    weight
        .scales
        .iter()
        .map(|&sw| {
            let acc_scale = input.scale as f64 * sw as f64;
            match output {
                Some(o) => quantize_multiplier(acc_scale / o.scale as f64),
                None => ((acc_scale as f32).to_bits() as i32, 0),
            }
        })
        .collect()
}

fn quantize_bias(bias: &[f32], input: QParams, weight: &QWeights, inp: usize) -> Vec<i32> {
    crate::quantize::scheme::quantize_bias(
        bias,
        input.scale,
        input.zero_point,
        &weight.scales,
        &weight.values,
        inp,
    )
}

fn act_flags(act: Act) -> u32 {
    match act {
        Act::None => 0,
        Act::Relu => flag::RELU,
        Act::Sigmoid => flag::SIGMOID,
    }
}

/// The packed kernel, stride and padding word (8 bits each).
fn geometry(win: &Window) -> Result<u32> {
    let pad = match win.sampling {
        Sampling::Plain { pad } => pad,
        Sampling::Spherical => 0,
    };
    anyhow::ensure!(
        win.k <= 255 && win.stride <= 255 && pad <= 255,
        "kernel {}, stride {} or padding {pad} exceeds the format's limit of 255",
        win.k,
        win.stride
    );
    Ok((win.k | win.stride << 8 | pad << 16) as u32)
}

/// `v` as a 32-bit blob field, or an error naming `what` and the limit.
fn u32_field(v: usize, what: &str) -> Result<u32> {
    u32::try_from(v).map_err(|_| {
        anyhow::anyhow!(
            "{what} of {v} exceeds the blob format's 32-bit limit of {}",
            u32::MAX
        )
    })
}

fn spherical(win: &Window) -> bool {
    win.sampling == Sampling::Spherical
}

/// Sets the dims words 6..=9 of an op record (unused ones 0).
fn dims(w: &mut [u32; 16], d: &[usize]) -> Result<()> {
    for (i, &v) in d.iter().enumerate() {
        w[word::DIMS + i] = u32_field(v, "an op dimension")?;
    }
    for slot in w
        .iter_mut()
        .take(word::DIMS + word::DIM_COUNT)
        .skip(word::DIMS + d.len())
    {
        *slot = 0;
    }
    Ok(())
}

/// One op record without arena offsets (words 2..=5 are filled by the planner).
fn record(layer: &Layer, s: &mut Sections) -> Result<OpRecord> {
    let mut w = [NONE; 16];
    w[word::QPARAMS] = 0;
    w[word::GEOMETRY] = 0;
    let int8 = matches!(
        layer,
        Layer::ConvI8 { .. }
            | Layer::MaxPoolI8 { .. }
            | Layer::DenseI8 { .. }
            | Layer::MaxRowsI8 { .. }
            | Layer::GatingI8 { .. }
            | Layer::SqueezeExciteI8 { .. }
            | Layer::NetVladI8 { .. }
    );
    if int8 {
        int8_words(layer, s, &mut w)?;
    } else {
        float_words(layer, s, &mut w)?;
    }
    Ok(OpRecord(w))
}

/// The words of a float op, or of a conversion between f32 and int8.
fn float_words(layer: &Layer, s: &mut Sections, w: &mut [u32; 16]) -> Result<()> {
    match layer {
        Layer::Conv {
            win,
            cin,
            cout,
            weight,
            bias,
            relu,
            residual,
            ..
        } => {
            w[word::OPCODE] = opcode::CONV;
            w[word::FLAGS] = if *relu { flag::RELU } else { 0 }
                | if residual.is_some() {
                    flag::RESIDUAL
                } else {
                    0
                };
            dims(w, &[win.h, win.w, *cin, *cout])?;
            w[word::GEOMETRY] = geometry(win)?;
            w[word::S0] = s.weights(weight);
            w[word::S1] = s.f32s(bias);
            if spherical(win) {
                w[word::FLAGS] |= flag::SPHERICAL;
                (w[word::S2], w[word::S3]) = s.tables(win, true)?;
            }
        }
        Layer::MaxPool { win, c, .. } => {
            w[word::OPCODE] = opcode::MAX_POOL;
            w[word::FLAGS] = 0;
            dims(w, &[win.h, win.w, *c])?;
            w[word::GEOMETRY] = geometry(win)?;
            if spherical(win) {
                w[word::FLAGS] |= flag::SPHERICAL;
                (w[word::S2], _) = s.tables(win, false)?;
            }
        }
        Layer::Dense {
            rows,
            inp,
            out,
            weight,
            bias,
            act,
            ..
        } => {
            w[word::OPCODE] = opcode::DENSE;
            w[word::FLAGS] = act_flags(*act);
            dims(w, &[*rows, *inp, *out])?;
            w[word::S0] = s.weights(weight);
            w[word::S1] = s.opt_f32s(bias);
        }
        Layer::Transform { rows, d, .. } => {
            w[word::OPCODE] = opcode::TRANSFORM;
            w[word::FLAGS] = 0;
            dims(w, &[*rows, *d])?;
        }
        Layer::MaxRows { rows, c, .. } => {
            w[word::OPCODE] = opcode::MAX_ROWS;
            w[word::FLAGS] = 0;
            dims(w, &[*rows, *c])?;
        }
        Layer::SqueezeExcite {
            rows,
            c,
            hidden,
            fc1,
            fc2,
            ..
        } => {
            w[word::OPCODE] = opcode::SQUEEZE_EXCITE;
            w[word::FLAGS] = 0;
            dims(w, &[*rows, *c, *hidden])?;
            w[word::S0] = s.weights(fc1);
            w[word::S1] = s.weights(fc2);
        }
        Layer::NetVlad {
            n,
            c,
            k,
            normalize,
            assign,
            bias,
            centroids,
            ..
        } => {
            w[word::OPCODE] = opcode::NETVLAD;
            w[word::FLAGS] = if *normalize { flag::NORMALIZE_INPUT } else { 0 };
            dims(w, &[*n, *c, *k])?;
            // Soft assignment is sensitive to its (alpha-scaled) weights, and
            // they are small: NetVLAD keeps f32 at every precision.
            w[word::S0] = s.f32s(assign);
            w[word::S1] = s.opt_f32s(bias);
            w[word::S2] = s.f32s(centroids);
        }
        Layer::Gating {
            d, weight, bias, ..
        } => {
            w[word::OPCODE] = opcode::GATING;
            w[word::FLAGS] = 0;
            dims(w, &[*d])?;
            w[word::S0] = s.weights(weight);
            w[word::S1] = s.f32s(bias);
        }
        Layer::Quantize { len, q, .. } | Layer::Dequantize { len, q, .. } => {
            w[word::OPCODE] = if matches!(layer, Layer::Quantize { .. }) {
                opcode::QUANTIZE
            } else {
                opcode::DEQUANTIZE
            };
            w[word::FLAGS] = 0;
            dims(w, &[*len])?;
            w[word::QPARAMS] = s.params(&[q.zero_point, q.scale.to_bits() as i32], &[]);
        }
        other => anyhow::bail!("`{}` is an int8 op", other.kind()),
    }
    Ok(())
}

/// The words of an int8 op.
fn int8_words(layer: &Layer, s: &mut Sections, w: &mut [u32; 16]) -> Result<()> {
    match layer {
        Layer::ConvI8 {
            fill,
            win,
            cin,
            cout,
            weight,
            bias,
            input,
            output,
            relu,
            residual,
            ..
        } => {
            w[word::OPCODE] = opcode::CONV_I8;
            w[word::FLAGS] = if *relu { flag::RELU } else { 0 }
                | if residual.is_some() {
                    flag::RESIDUAL
                } else {
                    0
                };
            dims(w, &[win.h, win.w, *cin, *cout])?;
            w[word::GEOMETRY] = geometry(win)?;
            w[word::S0] = s.i8s(&weight.values);
            w[word::S1] = s.i32s(&quantize_bias(bias, *input, weight, win.k * win.k * cin));
            if spherical(win) {
                w[word::FLAGS] |= flag::SPHERICAL;
                (w[word::S2], w[word::S3]) = s.tables(win, true)?;
            } else if let Some(fill) = fill {
                w[word::S2] = s.i8s(fill);
            }
            let (rz, rm, rs) = residual.map_or((0, 0, 0), |(_, r)| {
                let (m, shift) = quantize_multiplier(r.scale as f64 / output.scale as f64);
                (r.zero_point, m, shift)
            });
            let (min, max) = clamp(*relu, output);
            let requant = requants(*input, weight, Some(*output));
            // Word 7 (the output scale) is for `inspect`; the kernels do not read it.
            let out_scale = output.scale.to_bits() as i32;
            w[word::QPARAMS] = s.params(
                &[
                    input.zero_point,
                    output.zero_point,
                    min,
                    max,
                    rz,
                    rm,
                    rs,
                    out_scale,
                ],
                &requant,
            );
        }
        Layer::MaxPoolI8 { win, c, q, .. } => {
            w[word::OPCODE] = opcode::MAX_POOL_I8;
            w[word::FLAGS] = 0;
            dims(w, &[win.h, win.w, *c])?;
            w[word::GEOMETRY] = geometry(win)?;
            if spherical(win) {
                w[word::FLAGS] |= flag::SPHERICAL;
                (w[word::S2], _) = s.tables(win, false)?;
            }
            w[word::QPARAMS] = s.params(&[q.zero_point], &[]);
        }
        Layer::DenseI8 {
            rows,
            inp,
            out,
            weight,
            bias,
            input,
            output,
            act,
            ..
        } => {
            w[word::OPCODE] = opcode::DENSE_I8;
            w[word::FLAGS] = act_flags(*act)
                | if *output == DenseOutput::F32 {
                    flag::OUTPUT_F32
                } else {
                    0
                };
            dims(w, &[*rows, *inp, *out])?;
            w[word::S0] = s.i8s(&weight.values);
            let mut real_bias = bias.clone().unwrap_or_else(|| vec![0.0; *out]);
            if let DenseOutput::Channels(ch) = output {
                anyhow::ensure!(
                    *act == Act::None && ch.len() == *out,
                    "a per-channel output needs one quantization per channel and no activation"
                );
                // Each channel's int8 value is centred on its offset.
                real_bias
                    .iter_mut()
                    .zip(ch)
                    .for_each(|(b, &(_, offset))| *b -= offset);
            }
            w[word::S1] = s.i32s(&quantize_bias(&real_bias, *input, weight, *inp));
            let (out_zp, (min, max), requant, out_scale) = match output {
                DenseOutput::F32 => (0, (-128, 127), requants(*input, weight, None), 0),
                DenseOutput::Tensor(o) => (
                    o.zero_point,
                    clamp(*act == Act::Relu, o),
                    requants(*input, weight, Some(*o)),
                    o.scale.to_bits() as i32, // for `inspect`
                ),
                DenseOutput::Channels(ch) => {
                    let requant = weight
                        .scales
                        .iter()
                        .zip(ch)
                        .map(|(&sw, &(scale, _))| {
                            quantize_multiplier(input.scale as f64 * sw as f64 / scale as f64)
                        })
                        .collect();
                    (0, (-127, 127), requant, 0)
                }
            };
            w[word::QPARAMS] = s.params(&[input.zero_point, out_zp, min, max, out_scale], &requant);
        }
        Layer::MaxRowsI8 { rows, c, .. } => {
            w[word::OPCODE] = opcode::MAX_ROWS_I8;
            w[word::FLAGS] = 0;
            dims(w, &[*rows, *c])?;
        }
        Layer::GatingI8 {
            d,
            weight,
            bias,
            input,
            ..
        } => {
            w[word::OPCODE] = opcode::GATING_I8;
            w[word::FLAGS] = 0;
            dims(w, &[*d])?;
            w[word::S0] = s.i8s(&weight.values);
            w[word::S1] = s.i32s(&quantize_bias(bias, *input, weight, *d));
            let requant = requants(*input, weight, None);
            w[word::QPARAMS] =
                s.params(&[input.zero_point, input.scale.to_bits() as i32], &requant);
        }
        Layer::SqueezeExciteI8 {
            rows,
            c,
            hidden,
            fc1,
            fc2,
            features,
            ..
        } => {
            w[word::OPCODE] = opcode::SQUEEZE_EXCITE_I8;
            w[word::FLAGS] = 0;
            dims(w, &[*rows, *c, *hidden])?;
            w[word::S0] = s.f32s(fc1);
            w[word::S1] = s.f32s(fc2);
            w[word::QPARAMS] = s.params(&[], &channel_pairs(features, *c)?);
        }
        Layer::NetVladI8 {
            n,
            c,
            k,
            assign,
            bias,
            centroids,
            features,
            ..
        } => {
            w[word::OPCODE] = opcode::NETVLAD_I8;
            w[word::FLAGS] = 0;
            dims(w, &[*n, *c, *k])?;
            // The kernel reads the assignment cluster-major.
            let (c, k) = (*c, *k);
            let cluster_major: Vec<f32> = (0..k * c).map(|i| assign[(i % c) * k + i / c]).collect();
            w[word::S0] = s.f32s(&cluster_major);
            w[word::S1] = s.opt_f32s(bias);
            w[word::S2] = s.f32s(centroids);
            w[word::QPARAMS] = s.params(&[], &channel_pairs(features, c)?);
        }
        other => anyhow::bail!("`{}` is not an int8 op", other.kind()),
    }
    Ok(())
}

/// The `(scale bits, offset bits)` words of `c` feature channels.
fn channel_pairs(features: &[(f32, f32)], c: usize) -> Result<Vec<(i32, i32)>> {
    anyhow::ensure!(
        features.len() == c,
        "one quantization per feature channel needed"
    );
    Ok(features
        .iter()
        .map(|&(scale, offset)| (scale.to_bits() as i32, offset.to_bits() as i32))
        .collect())
}

/// Serialises `net` with weights in `precision`; returns the blob and its
/// sizes. The steps: the op records and their sections (`op_records`),
/// the arena plan of values and scratch (`plan_arena`), the records'
/// arena offsets (`place_ops`), the normalisation section
/// (`normalisation_section`), the section layout (`lay_out`) and the
/// header (`write_header`).
pub fn write_blob(net: &Network, precision: Precision) -> Result<(Vec<u8>, BlobStats)> {
    let (mut sections, mut records) = op_records(net, precision)?;
    let arena = plan_arena(net, &records)?;
    place_ops(net, &arena, &mut records);
    sections.list[0].1 = records.iter().flat_map(|r| r.to_bytes()).collect();
    let norm_section = normalisation_section(net, &mut sections)?;
    let mut blob = lay_out(&sections)?;
    // The lowest format version that has every op and field of the blob.
    let version = records
        .iter()
        .map(|r| opcode::since(r.0[word::OPCODE]))
        .fold(format::MIN_VERSION, u32::max)
        .max(if norm_section != 0 {
            format::NORMALISATION_VERSION
        } else {
            format::MIN_VERSION
        });
    anyhow::ensure!(version <= format::VERSION, "unknown op code");
    write_header(
        &mut blob,
        &HeaderFields {
            net,
            precision,
            version,
            section_count: sections.list.len(),
            arena: &arena,
            norm_section,
        },
    )?;
    let stats = BlobStats {
        value_offsets: arena.plan.offsets[..net.values.len()].to_vec(),
        arena_bytes: arena.plan.arena_bytes,
        peak_live_bytes: peak_live_bytes(&arena.buffers),
        blob_bytes: blob.len(),
    };
    Ok((blob, stats))
}

/// Step 1: the op record of every layer, its weights and tables collected
/// in sections (section 0 reserved for the records), arena offsets unset.
fn op_records(net: &Network, precision: Precision) -> Result<(Sections, Vec<OpRecord>)> {
    anyhow::ensure!(!net.layers.is_empty(), "a network without layers");
    let mut sections = Sections {
        list: Vec::new(),
        tables: HashMap::new(),
        precision,
    };
    sections.add(DType::Ops, Vec::new(), net.layers.len());
    let mut records = Vec::with_capacity(net.layers.len());
    for node in &net.layers {
        sections.precision = if node.keep_f32 {
            Precision::F32
        } else {
            precision
        };
        records.push(
            record(&node.layer, &mut sections).with_context(|| format!("layer `{}`", node.name))?,
        );
    }
    Ok((sections, records))
}

/// The arena of a network: a buffer per value (indices equal to the value
/// numbers), then one per op with scratch, and their placement.
struct Arena {
    buffers: Vec<Buffer>,
    /// For each op, its scratch buffer, if it needs one.
    scratch: Vec<Option<usize>>,
    plan: crate::emit::plan::Plan,
}

impl Arena {
    /// Arena offset of buffer `b` (below the arena size, which fits 32 bits).
    fn offset(&self, b: usize) -> u32 {
        self.plan.offsets[b] as u32
    }
}

/// Step 2: the lifetimes of values (from the op that writes them to the
/// last op that reads them; the input from op 0, the output to the end) and
/// of scratch (its op), planned into one arena that a 32-bit header field
/// can describe.
fn plan_arena(net: &Network, records: &[OpRecord]) -> Result<Arena> {
    let last_op = net.layers.len() - 1;
    let mut first = vec![usize::MAX; net.values.len()];
    let mut last = vec![0; net.values.len()];
    first[net.input] = 0;
    last[net.output] = last_op;
    for (i, layer) in net.layers.iter().map(|n| &n.layer).enumerate() {
        let v = layer.writes();
        first[v] = first[v].min(i);
        last[v] = last[v].max(i);
        for r in layer.reads() {
            last[r] = last[r].max(i);
        }
    }
    let mut buffers: Vec<Buffer> = (0..net.values.len())
        .map(|v| Buffer {
            bytes: net.value_bytes(v),
            first: first[v].min(last[v]),
            last: last[v],
        })
        .collect();
    let mut scratch = Vec::with_capacity(records.len());
    for (i, r) in records.iter().enumerate() {
        let bytes = scratch_bytes(r).map_err(|e| anyhow::anyhow!("op {i}: {e}"))?;
        scratch.push((bytes > 0).then(|| {
            buffers.push(Buffer {
                bytes,
                first: i,
                last: i,
            });
            buffers.len() - 1
        }));
    }
    let plan = plan(&buffers);
    u32_field(plan.arena_bytes, "the arena size in bytes")
        .context("the network's activations do not fit a blob's 4 GiB arena")?;
    Ok(Arena {
        buffers,
        scratch,
        plan,
    })
}

/// Step 3: the arena offsets of every record's input, output, scratch and
/// second input.
fn place_ops(net: &Network, arena: &Arena, records: &mut [OpRecord]) {
    for (i, (r, layer)) in records
        .iter_mut()
        .zip(net.layers.iter().map(|n| &n.layer))
        .enumerate()
    {
        let (src, aux) = match layer {
            Layer::Conv { src, residual, .. } => (*src, *residual),
            Layer::Transform { src, matrix, .. } => (*src, Some(*matrix)),
            Layer::ConvI8 { src, residual, .. } => (*src, residual.map(|r| r.0)),
            Layer::NetVladI8 { src, gates, .. } => (*src, *gates),
            other => (other.reads()[0], None),
        };
        r.0[word::SRC] = arena.offset(src);
        r.0[word::DST] = arena.offset(layer.writes());
        r.0[word::SCRATCH] = arena.scratch[i].map_or(NONE, |b| arena.offset(b));
        r.0[word::AUX] = aux.map_or(NONE, |b| arena.offset(b));
    }
}

/// Step 4: the section of the image normalisation (image blobs, format
/// version 3), or 0 for none.
fn normalisation_section(net: &Network, sections: &mut Sections) -> Result<u32> {
    Ok(match net.normalisation {
        Some(n) => {
            anyhow::ensure!(
                n.is_valid(),
                "invalid image normalisation {n:?}: means and stds must be finite, stds > 0"
            );
            sections.f32s(&n.to_array())
        }
        None => 0,
    })
}

/// Step 5: header space, the section table and the sections on cache lines
/// (the format needs 16 bytes; `SECTION_ALIGN` keeps the kernels' 64-byte
/// weight loads whole). The header is left zero.
fn lay_out(sections: &Sections) -> Result<Vec<u8>> {
    anyhow::ensure!(
        sections.list.len() <= format::MAX_SECTIONS,
        "the blob would have {} sections, more than the format's limit of {}",
        sections.list.len(),
        format::MAX_SECTIONS
    );
    let table_end = HEADER_BYTES + sections.list.len() * SECTION_ENTRY_BYTES;
    let mut blob = vec![0u8; table_end];
    for (i, (dtype, bytes, elems)) in sections.list.iter().enumerate() {
        blob.resize(blob.len().div_ceil(SECTION_ALIGN) * SECTION_ALIGN, 0);
        let entry = HEADER_BYTES + i * SECTION_ENTRY_BYTES;
        for (j, v) in [
            dtype.code(),
            u32_field(blob.len(), "a section offset").context("blob larger than 4 GiB")?,
            u32_field(bytes.len(), "a section length").context("blob larger than 4 GiB")?,
            u32_field(*elems, "a section's element count")?,
        ]
        .iter()
        .enumerate()
        {
            blob[entry + 4 * j..entry + 4 * j + 4].copy_from_slice(&v.to_le_bytes());
        }
        blob.extend_from_slice(bytes);
    }
    Ok(blob)
}

/// What the header records besides the layout.
struct HeaderFields<'a> {
    net: &'a Network,
    precision: Precision,
    version: u32,
    section_count: usize,
    arena: &'a Arena,
    norm_section: u32,
}

/// Step 6: the header fields, magic and checksum.
fn write_header(blob: &mut [u8], f: &HeaderFields<'_>) -> Result<()> {
    let net = f.net;
    let input_dims = net
        .input_dims
        .iter()
        .map(|&d| u32_field(d, "an input dimension"))
        .collect::<Result<Vec<_>>>()?;
    let descriptor_len = u32_field(net.descriptor_len(), "the descriptor length")?;
    let total = u32::try_from(blob.len()).context("blob larger than 4 GiB")?;
    let mut put = |at: usize, v: u32| blob[at..at + 4].copy_from_slice(&v.to_le_bytes());
    let flag = |on: bool, bit: u32| if on { bit } else { 0 };
    let flags = f.precision.code() << 8
        | flag(net.spherical, format::FLAG_SPHERICAL)
        | flag(net.attention, format::FLAG_ATTENTION)
        | flag(net.u8_input, format::FLAG_U8_INPUT);
    put(field::VERSION, f.version);
    put(field::TOTAL_BYTES, total);
    put(field::BRANCH, net.branch.code());
    put(field::FLAGS, flags);
    // At most MAX_SECTIONS (checked by `lay_out`).
    put(field::SECTION_COUNT, f.section_count as u32);
    put(field::ARENA_BYTES, f.arena.plan.arena_bytes as u32);
    put(field::INPUT_OFFSET, f.arena.offset(net.input));
    for (i, d) in input_dims.into_iter().enumerate() {
        put(field::INPUT_DIMS + 4 * i, d);
    }
    put(field::OUTPUT_OFFSET, f.arena.offset(net.output));
    put(field::DESCRIPTOR_LEN, descriptor_len);
    put(field::NORM_SECTION, f.norm_section);
    blob[..8].copy_from_slice(&format::MAGIC);
    let crc = format::crc32_skipping(blob, field::CRC);
    blob[field::CRC..field::CRC + 4].copy_from_slice(&crc.to_le_bytes());
    Ok(())
}
