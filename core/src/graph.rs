//! The op list of a blob (section 0) and the loop that runs it.
//!
//! This file holds what every op shares: the decode loop, the check that
//! each op's arena regions are disjoint and the dispatch that runs an op;
//! `dataflow` proves, as the loop decodes, that each op reads what an
//! earlier op wrote, as it was written ([`Graph::check`]).
//! `record` names the record's words ([`word`], [`opcode`], [`flag`]; used
//! from here). Each op family keeps its decode, scratch size, regions and
//! run, float and int8 side by side, in a file of its own: `conv`, `pool`
//! (spherical bilinear and plain max-pool), `dense` (dense layers and the
//! point transform), `max_rows`, `squeeze_excite`, `netvlad`, `gating` and
//! `quantize`. The families share `sampler` (how a conv or pool finds its
//! input pixels), `operands` (an op's arena regions and weight sections)
//! and `qparams` (an int8 op's parameter section).
//!
//! Each op is a record of 16 little-endian `u32` words:
//!
//! | word | meaning |
//! | --- | --- |
//! | 0 | opcode ([`opcode`]) |
//! | 1 | flags ([`flag`]) |
//! | 2, 3 | arena byte offsets of the source and destination tensors |
//! | 4 | arena byte offset of the op's scratch ([`NONE`] if it needs none) |
//! | 5 | arena byte offset of an extra input (residual, transform matrix) or [`NONE`] |
//! | 6..=9 | dims `d0..d3`, meaning per opcode (below) |
//! | 10 | geometry: `k | stride << 8 | pad << 16` (conv, pool) |
//! | 11..=14 | section indices `s0..s3` ([`NONE`] if absent) |
//! | 15 | reserved, 0 |
//!
//! | opcode | dims | sections | what it computes |
//! | --- | --- | --- | --- |
//! | CONV | h, w, cin, cout | weight `[k*k*cin][cout]`, bias `[cout]` f32, rows table, exceptions | conv (spherical nearest gather or zero-padded), + bias (+ residual), optional ReLU |
//! | MAX_POOL | h, w, c | -, -, rows table | spherical bilinear or plain (-inf padded) max-pool |
//! | DENSE | rows, in, out | weight `[in][out]`, bias `[out]` f32 | `act(x . W + b)` for every row |
//! | TRANSFORM | rows, d | - | `x[rows][d] . T[d][d]`, T from the extra input |
//! | MAX_ROWS | rows, c | - | max over rows |
//! | SQUEEZE_EXCITE | rows, c, hidden | fc1 `[c][hidden]`, fc2 `[hidden][c]` | in place: `x * sigmoid(relu(mean(x) . fc1) . fc2)` |
//! | NETVLAD | n, c, k | assign `[c][k]`, assign bias `[k]`, centroids `[k][c]`, all f32 | [`crate::kernels::vlad::netvlad`] |
//! | GATING | d | weight `[d][d]`, bias `[d]` f32 | `y * sigmoid(y . W + b)` |
//!
//! Weights are f32 or f16 sections (the blob's precision); biases are f32.
//! Every tensor is an f32 row-major matrix in the arena; images are HWC.
//! The int8 ops (codes 9 to 17), whose int8 tensors take one byte per
//! element, are described under [Int8 ops](#int8-ops) below. An op whose
//! code is newer than the blob's format version ([`opcode::since`]) is
//! rejected.
//!
//! # Int8 ops
//!
//! Every int8 op's word 15 names a parameter section (i32) of
//! [`QPARAM_HEAD`] header words followed by one pair of words per output (or
//! feature) channel: `(multiplier, shift)` for int8 outputs, `(f32 scale
//! bits, 0)` for f32 outputs, and `(f32 scale bits, f32 offset bits)`
//! ([`crate::kernels::vlad::int8::ChannelAffine`], scale finite and positive,
//! offset finite) for the feature channels the point tail reads:
//!
//! | opcode | dims | sections | header words |
//! | --- | --- | --- | --- |
//! | CONV_I8 | h, w, cin, cout | weight i8 `[cout][k*k*cin]`, bias i32, rows table (plain: per-channel padding fill, i8 `[cin]`, optional), exceptions | in zp, out zp, min, max, residual zp, residual multiplier, residual shift |
//! | MAX_POOL_I8 | h, w, c | -, -, rows table | zp |
//! | DENSE_I8 | rows, in, out | weight i8 `[out][in]`, bias i32 | in zp, out zp, min, max (flag OUTPUT_F32: f32 output, then the activation in f32) |
//! | MAX_ROWS_I8 | rows, c | - | (no parameter section) |
//! | QUANTIZE, DEQUANTIZE | len | - | zp, scale bits |
//! | GATING_I8 | d | weight i8 `[d][d]`, bias i32 | zp, scale bits of the quantized `y` |
//! | SQUEEZE_EXCITE_I8 | rows, c, hidden | fc1 f32 `[c][hidden]`, fc2 f32 `[hidden][c]` | - (pairs: the features' channels) |
//! | NETVLAD_I8 | n, c, k | assign f32 `[k][c]`, assign bias f32 `[k]` (optional), centroids f32 `[k][c]` | - (pairs: the features' channels) |
//!
//! SQUEEZE_EXCITE_I8 reads int8 features `[rows][c]` and writes the f32
//! gates `[c]` ([`crate::kernels::vlad::int8::squeeze_excite_gates_i8`],
//! `rows <= SE_MAX_ROWS`). NETVLAD_I8 reads int8 features `[n][c]` and,
//! when word 5 is not [`NONE`], the f32 gates `[c]` of a SQUEEZE_EXCITE_I8 as
//! its extra input, and writes the f32 `[k][c]` of
//! [`crate::kernels::vlad::int8::netvlad_i8`] (`n <= VLAD_MAX_POINTS`). Both
//! take no flags.

use crate::arena::Region;
use crate::error::{Error, Result};
use crate::format::{Blob, Branch, DType, Header, Precision, Section};
use crate::kernels::gemm::Act;
#[cfg(target_arch = "x86_64")]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;

mod conv;
mod dataflow;
mod dense;
mod gating;
mod max_rows;
mod netvlad;
mod op_set;
mod operands;
mod pool;
mod qparams;
mod quantize;
mod record;
mod sampler;
mod squeeze_excite;

use conv::{Conv, ConvI8};
pub use dataflow::Fault;
use dataflow::{overlaps, Dataflow, Shape, Tensor};
use dense::{Dense, DenseI8, Transform};
use gating::{Gating, GatingI8};
use max_rows::MaxRows;
use netvlad::{NetVlad, NetVladI8};
pub use operands::Weights;
use operands::{prod, Operands};
use pool::{MaxPool, MaxPoolI8};
pub use qparams::QPARAM_HEAD;
use quantize::Quantization;
pub use record::{flag, opcode, word, OpRecord, MAX_DIM, NONE};
use squeeze_excite::{SqueezeExcite, SqueezeExciteI8};

/// A decoded, validated op: one variant per opcode, each op's own type in
/// the file of its family.
#[derive(Clone, Copy, Debug)]
#[cfg_attr(
    not(all(feature = "f32", feature = "int8", feature = "points")),
    allow(dead_code)
)]
enum Op<'a> {
    Conv(Conv<'a>),
    MaxPool(MaxPool<'a>),
    Dense(Dense<'a>),
    Transform(Transform),
    MaxRows(MaxRows),
    SqueezeExcite(SqueezeExcite<'a>),
    NetVlad(NetVlad<'a>),
    Gating(Gating<'a>),
    ConvI8(ConvI8<'a>),
    MaxPoolI8(MaxPoolI8<'a>),
    DenseI8(DenseI8<'a>),
    MaxRowsI8(MaxRows),
    Quantize(Quantization),
    Dequantize(Quantization),
    GatingI8(GatingI8<'a>),
    SqueezeExciteI8(SqueezeExciteI8<'a>),
    NetVladI8(NetVladI8<'a>),
}

/// Evaluates `$body` with `$op` bound to the op's own type, whichever op
/// `$value` is (for the methods every op type has alike).
macro_rules! each_op {
    ($value:expr, $op:ident => $body:expr) => {
        match $value {
            Op::Conv($op) => $body,
            Op::MaxPool($op) => $body,
            Op::Dense($op) => $body,
            Op::Transform($op) => $body,
            Op::MaxRows($op) => $body,
            Op::SqueezeExcite($op) => $body,
            Op::NetVlad($op) => $body,
            Op::Gating($op) => $body,
            Op::ConvI8($op) => $body,
            Op::MaxPoolI8($op) => $body,
            Op::DenseI8($op) => $body,
            Op::MaxRowsI8($op) => $body,
            Op::Quantize($op) => $body,
            Op::Dequantize($op) => $body,
            Op::GatingI8($op) => $body,
            Op::SqueezeExciteI8($op) => $body,
            Op::NetVladI8($op) => $body,
        }
    };
}

/// The validated op list of a blob.
#[derive(Clone, Copy, Debug)]
pub struct Graph<'a> {
    blob: Blob<'a>,
    ops: Section<'a>,
    kernels: Kernels,
}

impl<'a> Graph<'a> {
    /// Reads and validates every op of `blob` against its arena size; the
    /// ops will run the fastest kernels of this CPU ([`Kernels::detect`]).
    pub fn new(blob: Blob<'a>) -> Result<Self> {
        Self::with_kernels(blob, Kernels::detect())
    }

    /// [`Graph::new`], running the given kernel variant (an int8 blob runs
    /// its float ops [reproducibly](Kernels::reproducible), so that its
    /// descriptors are the same bits in every variant).
    pub fn with_kernels(blob: Blob<'a>, kernels: Kernels) -> Result<Self> {
        Self::check(blob, kernels).map_err(|r| r.error)
    }

    /// [`Graph::with_kernels`], saying why a blob is refused: which op, and
    /// for a break of the dataflow, what the op reads wrong.
    ///
    /// Every op must decode (its operands, sizes and ranges valid) and read
    /// only tensors that the input or an earlier op wrote, with the element
    /// type and shape written, not overwritten since (an op's regions are
    /// disjoint; one that works in place says so). The first op reads the
    /// header's input, the last op writes its descriptor (f32), and the
    /// header's arena is the plan's size: no byte more.
    pub fn check(blob: Blob<'a>, kernels: Kernels) -> core::result::Result<Self, Refusal> {
        let kernels = Self::kernels_for(blob, kernels);
        let whole = |error| Refusal {
            op: None,
            error,
            fault: None,
        };
        let ops = blob.section(0).map_err(whole)?;
        if ops.dtype != DType::Ops || ops.elems == 0 {
            return Err(whole(Error::BadGraph));
        }
        let graph = Graph { blob, ops, kernels };
        let h = blob.header();
        let input = (h.input_offset, h.input_bytes());
        let output = (
            h.output_offset,
            prod(&[h.descriptor_len, 4]).map_err(whole)?,
        );
        let mut flow = Dataflow::new(input_tensor(h, input));
        for i in 0..ops.elems {
            let at = |error| Refusal {
                op: Some(i),
                error,
                fault: None,
            };
            let op = graph.op(i, true).map_err(at)?;
            let (src, dst) = op.io();
            // The header's input and output must be what the first op reads
            // and the last op writes.
            if (i == 0 && src != input) || (i + 1 == ops.elems && dst != output) {
                return Err(at(Error::BadHeader));
            }
            let (op_flow, regions) = each_op!(op, op => (op.flow(), op.regions()));
            flow.apply(&op_flow.map_err(at)?, &regions.map_err(at)?)
                .map_err(|fault| Refusal {
                    fault: Some(fault),
                    ..at(Error::BadGraph)
                })?;
        }
        if !flow.ends_with(output, h.arena_bytes) {
            return Err(whole(Error::BadHeader));
        }
        Ok(graph)
    }

    /// The kernel variant the ops run.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// This graph, running kernel variant `kernels` (as
    /// [`Graph::with_kernels`]).
    pub fn set_kernels(self, kernels: Kernels) -> Self {
        Graph {
            kernels: Self::kernels_for(self.blob, kernels),
            ..self
        }
    }

    /// `kernels`, or its reproducible form for an int8 blob.
    fn kernels_for(blob: Blob<'a>, kernels: Kernels) -> Kernels {
        if blob.header().precision == Precision::Int8 {
            kernels.reproducible()
        } else {
            kernels
        }
    }

    /// Number of ops.
    pub fn len(&self) -> usize {
        self.ops.elems
    }

    /// Always false: a valid graph has at least one op.
    pub fn is_empty(&self) -> bool {
        self.ops.elems == 0
    }

    /// The raw record of op `index`.
    pub fn record(&self, index: usize) -> Result<OpRecord> {
        OpRecord::read(&self.ops, index)
    }

    /// Runs every op on `arena` (16-byte aligned, at least the plan's size).
    pub fn run(&self, arena: &mut [u8]) -> Result<()> {
        for i in 0..self.len() {
            self.run_op(i, arena)?;
        }
        Ok(())
    }

    /// Runs op `index` alone (for calibration and per-layer checks on the host).
    pub fn run_op(&self, index: usize, arena: &mut [u8]) -> Result<()> {
        run_op(self.op(index, false)?, self.kernels, arena)
    }

    /// Decodes and validates op `index`; with `check_values` (once, at
    /// load) also every float constant it reads.
    fn op(&self, index: usize, check_values: bool) -> Result<Op<'a>> {
        let r = self.record(index)?;
        let [code, flags, ..] = r.0;
        if opcode::since(code) > self.blob.header().version {
            return Err(Error::BadGraph);
        }
        if (code <= opcode::GATING && r.0[word::QPARAMS] != 0) || flags & !flag::allowed(code) != 0
        {
            return Err(Error::BadGraph);
        }
        let act = match flags & (flag::RELU | flag::SIGMOID) {
            0 => Act::None,
            flag::RELU => Act::Relu,
            flag::SIGMOID => Act::Sigmoid,
            _ => return Err(Error::BadGraph),
        };
        if !op_set::enabled(code) {
            return Err(Error::Unsupported);
        }
        // Each family's `decode` is `inline(always)`: merged into this one
        // match, the decoders make a smaller Cortex-M image (about 1 KB of
        // .text) than as functions of their own.
        let g = &Operands {
            blob: self.blob,
            check_values,
        };
        let op = match code {
            opcode::CONV => Op::Conv(Conv::decode(g, &r, act)?),
            opcode::MAX_POOL => Op::MaxPool(MaxPool::decode(g, &r)?),
            opcode::DENSE => Op::Dense(Dense::decode(g, &r, act)?),
            opcode::TRANSFORM => Op::Transform(Transform::decode(g, &r)?),
            opcode::MAX_ROWS => Op::MaxRows(MaxRows::decode(g, &r)?),
            opcode::SQUEEZE_EXCITE => Op::SqueezeExcite(SqueezeExcite::decode(g, &r)?),
            opcode::NETVLAD => Op::NetVlad(NetVlad::decode(g, &r)?),
            opcode::GATING => Op::Gating(Gating::decode(g, &r)?),
            opcode::CONV_I8 => Op::ConvI8(ConvI8::decode(g, &r, act)?),
            opcode::MAX_POOL_I8 => Op::MaxPoolI8(MaxPoolI8::decode(g, &r)?),
            opcode::DENSE_I8 => Op::DenseI8(DenseI8::decode(g, &r, act)?),
            opcode::MAX_ROWS_I8 => Op::MaxRowsI8(MaxRows::decode_i8(g, &r)?),
            opcode::QUANTIZE => Op::Quantize(Quantization::decode(g, &r, true)?),
            opcode::DEQUANTIZE => Op::Dequantize(Quantization::decode(g, &r, false)?),
            opcode::GATING_I8 => Op::GatingI8(GatingI8::decode(g, &r)?),
            opcode::SQUEEZE_EXCITE_I8 => Op::SqueezeExciteI8(SqueezeExciteI8::decode(g, &r)?),
            opcode::NETVLAD_I8 => Op::NetVladI8(NetVladI8::decode(g, &r)?),
            _ => return Err(Error::BadGraph),
        };
        check_disjoint(&op)?;
        Ok(op)
    }
}

/// Why [`Graph::check`] refused a blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Refusal {
    /// The op refused (`None`: the op list as a whole, its input, output or
    /// arena size).
    pub op: Option<usize>,
    /// The error [`Graph::with_kernels`] returns.
    pub error: Error,
    /// What the op reads wrong, when it breaks the dataflow.
    pub fault: Option<Fault>,
}

/// The input tensor a blob with header `h` starts from, at `region`: an
/// image `[H][W][3]` (f32, or int8 from u8 pixels) or points `[N][3]`.
fn input_tensor(h: &Header, region: Region) -> Tensor {
    let [a, b, _] = h.input_dims;
    match (h.branch, h.u8_input) {
        (Branch::Image, true) => Tensor::i8(region, Shape::Image(b, h.input_dims[2], 3)),
        (Branch::Image, false) => Tensor::f32(region, Shape::Image(b, h.input_dims[2], 3)),
        (Branch::Points, _) => Tensor::f32(region, Shape::Matrix(a, 3)),
    }
}

/// Bytes of scratch that the op described by `r` needs (0 if none). The
/// host-side planner and the loader both use this, so they cannot disagree.
pub fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    match r.0[word::OPCODE] {
        opcode::CONV => conv::scratch_bytes(r),
        opcode::MAX_POOL | opcode::MAX_POOL_I8 => pool::scratch_bytes(r),
        opcode::SQUEEZE_EXCITE => squeeze_excite::scratch_bytes(r),
        opcode::NETVLAD => netvlad::scratch_bytes(r),
        opcode::GATING => gating::scratch_bytes(r),
        opcode::CONV_I8 => conv::scratch_bytes_i8(r),
        opcode::GATING_I8 => gating::scratch_bytes_i8(r),
        opcode::SQUEEZE_EXCITE_I8 => squeeze_excite::scratch_bytes_i8(r),
        opcode::NETVLAD_I8 => netvlad::scratch_bytes_i8(r),
        opcode::DENSE
        | opcode::TRANSFORM
        | opcode::MAX_ROWS
        | opcode::DENSE_I8
        | opcode::MAX_ROWS_I8
        | opcode::QUANTIZE
        | opcode::DEQUANTIZE => Ok(0),
        _ => Err(Error::BadGraph),
    }
}

impl Op<'_> {
    /// The regions of the op's main input and output.
    fn io(&self) -> (Region, Region) {
        each_op!(self, op => op.io())
    }
}

/// `BadGraph` unless the arena regions that `op` touches are disjoint.
fn check_disjoint(op: &Op<'_>) -> Result<()> {
    let regions = each_op!(op, op => op.regions())?;
    for (i, &a) in regions.iter().enumerate() {
        if regions.iter().skip(i + 1).any(|&b| overlaps(a, b)) {
            return Err(Error::BadGraph);
        }
    }
    Ok(())
}

/// Runs `op` with `kernels`: on x86-64 with AVX2 or AVX-512 the whole op
/// (im2col gathers, pools, (de)quantization, vector steps and the loops
/// around the GEMMs, all inlined here) is compiled for AVX2 + FMA, as a
/// `-C target-cpu` build would compile it, while its GEMMs still run the
/// variant's own kernels (`kernels` goes with them). AVX2 rather than
/// AVX-512 for this code: LLVM's 512-bit autovectorisation of the pool
/// loops (without a CPU's tuning) is slower than its 256-bit one.
/// The results do not change (no float contraction; integer code exact).
fn run_op(op: Op<'_>, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
    match (kernels.isa(), op) {
        #[cfg(all(target_arch = "x86_64", feature = "int8"))]
        (Isa::Avx512 | Isa::Avx512Vnni, Op::Quantize(op)) => {
            // SAFETY: both variants include AVX-512 F and BW.
            unsafe { quantize_avx512(op, arena) }
        }
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx2Fma | Isa::Avx512 | Isa::Avx512Vnni, op) => {
            // SAFETY: `kernels` proves that the CPU supports AVX2 and FMA
            // (every one of these variants includes them).
            unsafe { run_op_avx2(op, kernels, arena) }
        }
        (_, op) => run_op_body(op, kernels, arena),
    }
}

/// A QUANTIZE compiled for AVX-512 (F and BW): its division and rounding
/// loop runs 16 lanes wide (the AVX2 form's other ops gain nothing from
/// AVX-512).
#[cfg(all(target_arch = "x86_64", feature = "int8"))]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw")]
fn quantize_avx512(op: Quantization, arena: &mut [u8]) -> Result<()> {
    op.run_quantize(arena)
}

/// [`run_op_body`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma")]
fn run_op_avx2(op: Op<'_>, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
    run_op_body(op, kernels, arena)
}

/// Runs `op` on `arena` with `kernels` (the ops a build leaves out,
/// never decoded: [`op_set`], give `Unsupported`).
#[cfg_attr(target_arch = "x86_64", inline(always))]
fn run_op_body(op: Op<'_>, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
    match op {
        #[cfg(feature = "f32")]
        Op::Conv(op) => op.run(kernels, arena),
        #[cfg(feature = "f32")]
        Op::MaxPool(op) => op.run(arena),
        #[cfg(feature = "f32")]
        Op::Dense(op) => op.run(kernels, arena),
        #[cfg(feature = "points")]
        Op::Transform(op) => op.run(kernels, arena),
        #[cfg(feature = "points")]
        Op::MaxRows(op) => op.run(arena),
        Op::SqueezeExcite(op) => op.run(kernels, arena),
        Op::NetVlad(op) => op.run(kernels, arena),
        Op::Gating(op) => op.run(kernels, arena),
        #[cfg(feature = "int8")]
        Op::ConvI8(op) => op.run(kernels, arena),
        #[cfg(feature = "int8")]
        Op::MaxPoolI8(op) => op.run(arena),
        #[cfg(feature = "int8")]
        Op::DenseI8(op) => op.run(kernels, arena),
        #[cfg(all(feature = "int8", feature = "points"))]
        Op::MaxRowsI8(op) => op.run_i8(arena),
        #[cfg(feature = "int8")]
        Op::Quantize(op) => op.run_quantize(arena),
        #[cfg(feature = "int8")]
        Op::Dequantize(op) => op.run_dequantize(arena),
        #[cfg(feature = "int8")]
        Op::GatingI8(op) => op.run(kernels, arena),
        #[cfg(feature = "int8")]
        Op::SqueezeExciteI8(op) => op.run(arena),
        #[cfg(feature = "int8")]
        Op::NetVladI8(op) => op.run(kernels, arena),
        // Ops this build leaves out (never decoded: `op_set`).
        #[allow(unreachable_patterns)]
        _ => Err(Error::Unsupported),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The planner's entry point takes records not yet validated: extreme
    /// dims and geometry give an error or a size, never a panic (this runs
    /// with overflow checks).
    #[test]
    fn scratch_bytes_of_any_record_never_panics() {
        let extremes = [0, 1, 3, 255, MAX_DIM as u32, MAX_DIM as u32 + 1, u32::MAX];
        for code in 0..=opcode::NETVLAD_I8 + 1 {
            for &d in &extremes {
                for &g in &[0, 0x0003_0107, 0x00FF_FFFF, u32::MAX] {
                    for flags in [0, flag::SPHERICAL] {
                        let mut r = OpRecord([0; 16]);
                        r.0[word::OPCODE] = code;
                        r.0[word::FLAGS] = flags;
                        r.0[word::DIMS..word::DIMS + word::DIM_COUNT].fill(d);
                        r.0[word::GEOMETRY] = g;
                        let _ = scratch_bytes(&r);
                    }
                }
            }
        }
    }
}
