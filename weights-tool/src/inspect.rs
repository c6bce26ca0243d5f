//! `inspect`: what a blob holds, layer by layer, and what it costs.

use anyhow::{anyhow, Result};
use panoloc::format::{Blob, DType};
use panoloc::graph::{flag, opcode, Graph, NONE};
use serde::Serialize;

/// One op of a blob.
#[derive(Clone, Debug, Serialize)]
pub struct OpInfo {
    /// Position in the op list.
    pub index: usize,
    /// Op kind.
    pub op: String,
    /// Input shape.
    pub input: Vec<usize>,
    /// Output shape.
    pub output: Vec<usize>,
    /// Stored parameters (weights and biases).
    pub params: usize,
    /// Multiply-accumulates per inference.
    pub macs: u64,
    /// Int8 ops: scale of the int8 tensor the op writes (or reads, for
    /// dequantize).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale: Option<f32>,
    /// Int8 ops: zero point of that tensor.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub zero_point: Option<i32>,
}

/// An image normalisation, `(v / 255 - mean) / std` per RGB channel.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct NormalisationReport {
    /// Per-channel mean (R, G, B).
    pub mean: [f32; 3],
    /// Per-channel standard deviation (R, G, B).
    pub std: [f32; 3],
}

/// A whole blob.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// "image" or "points".
    pub branch: String,
    /// Variant name.
    pub variant: String,
    /// "f32" or "f16".
    pub precision: String,
    /// Input shape.
    pub input_shape: Vec<usize>,
    /// Whether the input is raw u8 RGB, HWC (`H * W * 3` bytes,
    /// `Model::embed_image_u8`) rather than f32.
    pub u8_input: bool,
    /// Input length: bytes for a u8-input blob, floats otherwise.
    pub input_len: usize,
    /// Descriptor length.
    pub descriptor_len: usize,
    /// What the input must be, as `embed` prepares it.
    pub preprocessing: String,
    /// The image normalisation the blob records (`None` for point blobs and
    /// image blobs older than format version 3).
    pub normalisation: Option<NormalisationReport>,
    /// Blob format version.
    pub format_version: u32,
    /// Ops.
    pub ops: Vec<OpInfo>,
    /// Bytes of weights, biases and int8 parameters.
    pub weight_bytes: usize,
    /// Bytes of spherical sampling tables (u32 rows, u16 exceptions).
    pub table_bytes: usize,
    /// Whole blob bytes (flash).
    pub flash_bytes: usize,
    /// Arena bytes the plan needs.
    pub arena_bytes: usize,
    /// Total multiply-accumulates.
    pub macs: u64,
}

/// Describes a blob (which must be valid).
pub fn inspect(bytes: &[u8]) -> Result<Report> {
    let blob = Blob::parse(bytes).map_err(|e| anyhow!("invalid blob: {e}"))?;
    let graph = Graph::new(blob).map_err(|e| anyhow!("invalid blob: {e}"))?;
    let h = *blob.header();
    let mut weight_bytes = 0;
    let mut table_bytes = 0;
    for i in 1..h.section_count {
        let s = blob.section(i).map_err(|e| anyhow!("{e}"))?;
        match s.dtype {
            DType::F32 | DType::F16 | DType::I8 | DType::I32 => weight_bytes += s.bytes.len(),
            _ => table_bytes += s.bytes.len(),
        }
    }
    let mut ops = Vec::new();
    for index in 0..graph.len() {
        let r = graph.record(index).map_err(|e| anyhow!("{e}"))?.0;
        let d = |i: usize| r[6 + i] as usize;
        let elems = |s: u32| {
            if s == NONE {
                0
            } else {
                blob.section(s as usize).map_or(0, |s| s.elems)
            }
        };
        let params = elems(r[11])
            + elems(r[12])
            + if r[0] == opcode::NETVLAD || r[0] == opcode::NETVLAD_I8 {
                elems(r[13])
            } else {
                0
            };
        let (k, stride, pad) = (
            (r[10] & 0xFF) as usize,
            ((r[10] >> 8) & 0xFF) as usize,
            ((r[10] >> 16) & 0xFF) as usize,
        );
        let out_hw = |n: usize| {
            if r[1] & flag::SPHERICAL != 0 {
                n.div_ceil(stride)
            } else {
                (n + 2 * pad - k) / stride + 1
            }
        };
        let spherical = if r[1] & flag::SPHERICAL != 0 {
            "spherical "
        } else {
            ""
        };
        let (op, input, output, macs) = match r[0] {
            opcode::CONV => {
                let (oh, ow) = (out_hw(d(0)), out_hw(d(1)));
                (
                    format!("{spherical}conv {k}x{k}/{stride}"),
                    vec![d(0), d(1), d(2)],
                    vec![oh, ow, d(3)],
                    (oh * ow * d(3) * d(2) * k * k) as u64,
                )
            }
            opcode::MAX_POOL => {
                let (oh, ow) = (out_hw(d(0)), out_hw(d(1)));
                let macs = if spherical.is_empty() {
                    0
                } else {
                    4 * oh * ow * d(2) * k * k
                };
                (
                    format!("{spherical}max_pool {k}x{k}/{stride}"),
                    vec![d(0), d(1), d(2)],
                    vec![oh, ow, d(2)],
                    macs as u64,
                )
            }
            opcode::DENSE => (
                "dense".into(),
                vec![d(0), d(1)],
                vec![d(0), d(2)],
                (d(0) * d(1) * d(2)) as u64,
            ),
            opcode::TRANSFORM => (
                "transform".into(),
                vec![d(0), d(1)],
                vec![d(0), d(1)],
                (d(0) * d(1) * d(1)) as u64,
            ),
            opcode::MAX_ROWS => ("max_rows".into(), vec![d(0), d(1)], vec![d(1)], 0),
            opcode::SQUEEZE_EXCITE => (
                "squeeze_excite".into(),
                vec![d(0), d(1)],
                vec![d(0), d(1)],
                (2 * d(1) * d(2) + 2 * d(0) * d(1)) as u64,
            ),
            opcode::NETVLAD => (
                "netvlad".into(),
                vec![d(0), d(1)],
                vec![d(2) * d(1)],
                (2 * d(0) * d(1) * d(2)) as u64,
            ),
            opcode::GATING => (
                "context_gating".into(),
                vec![d(0)],
                vec![d(0)],
                (d(0) * d(0)) as u64,
            ),
            opcode::CONV_I8 => {
                let (oh, ow) = (out_hw(d(0)), out_hw(d(1)));
                let macs = (oh * ow * d(3) * d(2) * k * k) as u64;
                (
                    format!("{spherical}conv_i8 {k}x{k}/{stride}"),
                    vec![d(0), d(1), d(2)],
                    vec![oh, ow, d(3)],
                    macs,
                )
            }
            opcode::MAX_POOL_I8 => {
                let (oh, ow) = (out_hw(d(0)), out_hw(d(1)));
                (
                    format!("{spherical}max_pool_i8 {k}x{k}/{stride}"),
                    vec![d(0), d(1), d(2)],
                    vec![oh, ow, d(2)],
                    0,
                )
            }
            opcode::DENSE_I8 => (
                "dense_i8".into(),
                vec![d(0), d(1)],
                vec![d(0), d(2)],
                (d(0) * d(1) * d(2)) as u64,
            ),
            opcode::MAX_ROWS_I8 => ("max_rows_i8".into(), vec![d(0), d(1)], vec![d(1)], 0),
            opcode::QUANTIZE => ("quantize".into(), vec![d(0)], vec![d(0)], 0),
            opcode::DEQUANTIZE => ("dequantize".into(), vec![d(0)], vec![d(0)], 0),
            opcode::GATING_I8 => (
                "context_gating_i8".into(),
                vec![d(0)],
                vec![d(0)],
                (d(0) * d(0)) as u64,
            ),
            opcode::SQUEEZE_EXCITE_I8 => (
                "squeeze_excite_i8 gates".into(),
                vec![d(0), d(1)],
                vec![d(1)],
                (2 * d(1) * d(2) + d(0) * d(1)) as u64,
            ),
            opcode::NETVLAD_I8 => (
                "netvlad_i8".into(),
                vec![d(0), d(1)],
                vec![d(2) * d(1)],
                (2 * d(0) * d(1) * d(2)) as u64,
            ),
            other => (format!("op {other}"), vec![], vec![], 0),
        };
        let (scale, zero_point) = int8_output(&blob, &r);
        ops.push(OpInfo {
            index,
            op,
            input,
            output,
            params,
            macs,
            scale,
            zero_point,
        });
    }
    Ok(Report {
        branch: match h.branch {
            panoloc::Branch::Image => "image".into(),
            panoloc::Branch::Points => "points".into(),
        },
        variant: crate::import::Variant::of_blob(&h).name().into(),
        precision: format!("{:?}", h.precision).to_lowercase(),
        input_shape: match h.branch {
            panoloc::Branch::Image => h.input_dims.to_vec(),
            panoloc::Branch::Points => h.input_dims[..2].to_vec(),
        },
        u8_input: h.u8_input,
        input_len: h.input_dims.iter().map(|&d| d.max(1)).product(),
        descriptor_len: h.descriptor_len,
        preprocessing: preprocessing(&h, blob.normalisation()),
        normalisation: blob.normalisation().map(|n| NormalisationReport {
            mean: n.mean,
            std: n.std,
        }),
        format_version: h.version,
        macs: ops.iter().map(|o| o.macs).sum(),
        ops,
        weight_bytes,
        table_bytes,
        flash_bytes: bytes.len(),
        arena_bytes: h.arena_bytes,
    })
}

/// Scale and zero point of the int8 tensor an int8 op writes (or, for
/// dequantize, reads), from its parameter section.
fn int8_output(blob: &Blob<'_>, r: &[u32; 16]) -> (Option<f32>, Option<i32>) {
    let head = |i: usize| -> Option<i32> {
        let s = blob.section(r[15] as usize).ok()?;
        (s.dtype == DType::I32)
            .then(|| i32::from_le_bytes(s.bytes[4 * i..4 * i + 4].try_into().expect("4 bytes")))
    };
    let scale = |i: usize| {
        head(i)
            .map(|b| f32::from_bits(b as u32))
            .filter(|s| *s > 0.0)
    };
    match r[0] {
        opcode::CONV_I8 => (scale(7), head(1)),
        // A zero scale word: quantized per channel (no one scale or zero point).
        opcode::DENSE_I8 if r[1] & flag::OUTPUT_F32 == 0 => match scale(4) {
            Some(s) => (Some(s), head(1)),
            None => (None, None),
        },
        opcode::QUANTIZE | opcode::DEQUANTIZE => (scale(1), head(0)),
        opcode::MAX_POOL_I8 => (None, head(0)),
        _ => (None, None),
    }
}

/// The input preprocessing a blob expects.
fn preprocessing(h: &panoloc::Header, norm: Option<panoloc::format::Normalisation>) -> String {
    let stats = match norm {
        Some(n) => format!("mean {:?}, std {:?}", n.mean, n.std),
        None => {
            let n = crate::io::inputs::REFERENCE_NORMALISATION;
            format!(
                "not recorded (format v{} blob), taken as the reference's mean {:?}, std {:?}",
                h.version, n.mean, n.std
            )
        }
    };
    match h.branch {
        panoloc::Branch::Image if h.u8_input => format!(
            "raw u8 RGB, HWC; the normalisation (v / 255 - mean) / std is folded into the first layer, {stats}"
        ),
        panoloc::Branch::Image => format!(
            "RGB as f32 CHW, (v / 255 - mean) / std per channel, {stats}{}",
            if norm.is_some() {
                " (or raw u8 RGB, HWC, which panoloc normalises so)"
            } else {
                ""
            }
        ),
        panoloc::Branch::Points => format!(
            "{} points (x, y, z) as the network was trained on them (the reference: metres, as the sensor gives them; the demo models: demo-world's normalised sub-maps), used as given, not centred or scaled; KITTI scans: a seeded random subset of {} without replacement, intensity dropped",
            h.input_dims[0], h.input_dims[0]
        ),
    }
}

/// The report as an aligned text table.
pub fn render(r: &Report) -> String {
    let mut s = format!(
        "{} branch, {}, {} weights\ninput {:?} ({} {}), descriptor {}\ninput preprocessing: {}\n\n{:>3}  {:<26} {:<18} {:<18} {:>10} {:>14}  {}\n",
        r.branch, r.variant, r.precision, r.input_shape, r.input_len,
        if r.u8_input { "bytes of u8 RGB, HWC" } else { "f32" },
        r.descriptor_len, r.preprocessing, "#", "op", "input", "output", "params", "MACs", "int8 scale / zp"
    );
    for o in &r.ops {
        s += &format!(
            "{:>3}  {:<26} {:<18} {:<18} {:>10} {:>14}  {}\n",
            o.index,
            o.op,
            format!("{:?}", o.input),
            format!("{:?}", o.output),
            o.params,
            o.macs,
            match (o.scale, o.zero_point) {
                (Some(s), Some(z)) => format!("{s:.4e} / {z}"),
                (None, Some(z)) => format!("zp {z}"),
                _ => String::new(),
            }
        );
    }
    s += &format!(
        "\ntotal MACs {}\nflash bytes: weights {}, tables {}, total {}\narena bytes {}\n",
        r.macs, r.weight_bytes, r.table_bytes, r.flash_bytes, r.arena_bytes
    );
    s
}
