//! The op list of a blob (section 0) and the loop that runs it.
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

use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::format::{Blob, DType, Precision, Section, ALIGN, OP_RECORD_BYTES};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::gather::{gather_patches, plain_row_indices};
use crate::kernels::gemm::{gemm, Act};
#[cfg(target_arch = "x86_64")]
use crate::kernels::isa::Isa;
use crate::kernels::isa::Kernels;
use crate::kernels::pool::{bilinear_max_pool_row, max_pool_row};
use crate::kernels::rows::{nonzero, rows_mut};
use crate::kernels::vector::{max_rows, mean_rows, scale_rows};
use crate::kernels::vlad::{netvlad, VladWeights};
use crate::sphere::{BilinearTable, BilinearTap, NearestTable, SphereGeom};

mod int8;
mod op_set;
pub use int8::QPARAM_HEAD;

/// Word value meaning "no offset" / "no section".
pub const NONE: u32 = u32::MAX;
/// Largest dimension accepted in an op record (products are checked too).
pub const MAX_DIM: usize = 1 << 26;

/// The words of an op record, by index (the table above): the loader and
/// the writer name them only through these.
pub mod word {
    /// Opcode ([`super::opcode`]).
    pub const OPCODE: usize = 0;
    /// Flags ([`super::flag`]).
    pub const FLAGS: usize = 1;
    /// Arena byte offset of the source tensor.
    pub const SRC: usize = 2;
    /// Arena byte offset of the destination tensor.
    pub const DST: usize = 3;
    /// Arena byte offset of the op's scratch, or [`super::NONE`].
    pub const SCRATCH: usize = 4;
    /// Arena byte offset of the extra input (residual, transform matrix), or [`super::NONE`].
    pub const AUX: usize = 5;
    /// The first of the four dims `d0..d3` (`DIMS + i` is `d_i`).
    pub const DIMS: usize = 6;
    /// The number of dims words.
    pub const DIM_COUNT: usize = 4;
    /// Geometry: `k | stride << 8 | pad << 16` (conv, pool).
    pub const GEOMETRY: usize = 10;
    /// Section index `s0` (the weights, mostly).
    pub const S0: usize = 11;
    /// Section index `s1` (the bias, mostly).
    pub const S1: usize = 12;
    /// Section index `s2` (a rows table, centroids or a fill).
    pub const S2: usize = 13;
    /// Section index `s3` (exceptions table).
    pub const S3: usize = 14;
    /// Int8 ops: the parameter section; float ops: reserved, 0.
    pub const QPARAMS: usize = 15;
}

/// Op codes (word 0).
pub mod opcode {
    /// Convolution.
    pub const CONV: u32 = 1;
    /// Max-pool.
    pub const MAX_POOL: u32 = 2;
    /// Per-row dense layer.
    pub const DENSE: u32 = 3;
    /// Per-row product with a matrix computed at run time.
    pub const TRANSFORM: u32 = 4;
    /// Max over rows.
    pub const MAX_ROWS: u32 = 5;
    /// Squeeze-and-excitation.
    pub const SQUEEZE_EXCITE: u32 = 6;
    /// NetVLAD aggregation.
    pub const NETVLAD: u32 = 7;
    /// Context gating.
    pub const GATING: u32 = 8;
    /// Int8 convolution.
    pub const CONV_I8: u32 = 9;
    /// Int8 max-pool.
    pub const MAX_POOL_I8: u32 = 10;
    /// Int8 per-row dense layer.
    pub const DENSE_I8: u32 = 11;
    /// Int8 max over rows.
    pub const MAX_ROWS_I8: u32 = 12;
    /// f32 to int8.
    pub const QUANTIZE: u32 = 13;
    /// int8 to f32.
    pub const DEQUANTIZE: u32 = 14;
    /// Context gating with int8 weights.
    pub const GATING_I8: u32 = 15;
    /// Squeeze-and-excitation gates of int8 features (format version 2).
    pub const SQUEEZE_EXCITE_I8: u32 = 16;
    /// NetVLAD over int8 features (format version 2).
    pub const NETVLAD_I8: u32 = 17;

    /// The first format version ([`crate::format`]) that has op `code`, or
    /// `u32::MAX` for an unknown code.
    pub const fn since(code: u32) -> u32 {
        match code {
            CONV..=GATING_I8 => 1,
            SQUEEZE_EXCITE_I8 | NETVLAD_I8 => 2,
            _ => u32::MAX,
        }
    }
}

/// Flag bits (word 1).
pub mod flag {
    /// Activation ReLU (CONV, DENSE).
    pub const RELU: u32 = 1;
    /// Activation sigmoid (DENSE).
    pub const SIGMOID: u32 = 2;
    /// Spherical sampling from tables (CONV, MAX_POOL).
    pub const SPHERICAL: u32 = 4;
    /// Add the extra input before the activation (CONV).
    pub const RESIDUAL: u32 = 8;
    /// L2-normalise each input row first (NETVLAD).
    pub const NORMALIZE_INPUT: u32 = 16;
    /// f32 output from int8 inputs (DENSE_I8).
    pub const OUTPUT_F32: u32 = 32;
}

/// One op record as 16 words; the writer builds these, the loader reads them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OpRecord(pub [u32; 16]);

impl OpRecord {
    /// Reads record `index` of the op section.
    pub fn read(ops: &Section<'_>, index: usize) -> Result<Self> {
        let start = index.checked_mul(OP_RECORD_BYTES).ok_or(Error::BadGraph)?;
        let bytes = ops
            .bytes
            .get(start..start + OP_RECORD_BYTES)
            .ok_or(Error::BadGraph)?;
        let mut words = [0u32; 16];
        for (w, b) in words.iter_mut().zip(bytes.chunks_exact(4)) {
            *w = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        Ok(OpRecord(words))
    }

    /// The record as little-endian bytes.
    pub fn to_bytes(&self) -> [u8; OP_RECORD_BYTES] {
        let mut out = [0u8; OP_RECORD_BYTES];
        for (chunk, w) in out.chunks_exact_mut(4).zip(self.0) {
            chunk.copy_from_slice(&w.to_le_bytes());
        }
        out
    }

    fn dim(&self, i: usize) -> Result<usize> {
        let d = self.0[word::DIMS + i] as usize;
        if d == 0 || d > MAX_DIM {
            return Err(Error::BadGraph);
        }
        Ok(d)
    }
}

/// Weights as stored in the blob.
#[derive(Clone, Copy, Debug)]
pub enum Weights<'a> {
    /// f32 weights.
    F32(&'a [f32]),
    /// f16 weights.
    F16(&'a [half::f16]),
}

impl Weights<'_> {
    fn len(&self) -> usize {
        match self {
            Weights::F32(w) => w.len(),
            Weights::F16(w) => w.len(),
        }
    }
}

/// Runs `$body` with `$w` bound to the typed weight slice.
#[cfg(feature = "f16")]
macro_rules! with_weights {
    ($weights:expr, $w:ident => $body:expr) => {
        match $weights {
            Weights::F32($w) => $body,
            Weights::F16($w) => $body,
        }
    };
}

/// Runs `$body` with `$w` bound to the f32 weights (f16 weights are
/// rejected at load time without the `f16` feature).
#[cfg(not(feature = "f16"))]
macro_rules! with_weights {
    ($weights:expr, $w:ident => $body:expr) => {
        match $weights {
            Weights::F32($w) => $body,
            Weights::F16(_) => Err(Error::Unsupported),
        }
    };
}

/// How a conv or pool finds its input samples.
#[derive(Clone, Copy, Debug)]
enum Sampler<'a> {
    Plain { pad: usize },
    Nearest(NearestTable<'a>),
    Bilinear(BilinearTable<'a>),
}

impl Sampler<'_> {
    /// Output height and width of a conv or pool over `geom`.
    fn out_size(&self, geom: SphereGeom) -> Result<(usize, usize)> {
        match *self {
            Sampler::Plain { pad } => plain_out(geom, pad),
            _ => Ok((geom.out_h(), geom.out_w())),
        }
    }

    /// The input pixel of every tap of output row `ho` of a conv
    /// (`idx[t * out_w + wo]`).
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    fn conv_row(&self, geom: SphereGeom, ho: usize, out_w: usize, idx: &mut [u32]) -> Result<()> {
        match *self {
            Sampler::Plain { pad } => {
                plain_row_indices(geom.h, geom.w, geom.k, geom.stride, pad, ho, out_w, idx)
            }
            Sampler::Nearest(table) => table.fill_row(ho, idx),
            Sampler::Bilinear(_) => Err(Error::BadGraph),
        }
    }

    /// The taps of output row `ho` of a max-pool, decoded into `scratch`.
    /// The caller runs the pool itself: a closure passed in here would be
    /// compiled apart from [`run_op`]'s per-CPU code (closures do not inherit
    /// `target_feature`), which cost the int8 bilinear pool 5x on x86-64.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    fn pool_row<'s>(
        &self,
        geom: SphereGeom,
        ho: usize,
        out_w: usize,
        scratch: &'s mut [u8],
    ) -> Result<PoolTaps<'s>> {
        match *self {
            Sampler::Plain { pad } => {
                let idx: &mut [u32] = cast_mut(scratch)?;
                plain_row_indices(geom.h, geom.w, geom.k, geom.stride, pad, ho, out_w, idx)?;
                Ok(PoolTaps::Plain(idx))
            }
            Sampler::Bilinear(table) => {
                let samples: &mut [BilinearTap] = cast_mut(scratch)?;
                table.fill_row(ho, samples)?;
                Ok(PoolTaps::Bilinear(samples))
            }
            Sampler::Nearest(_) => Err(Error::BadGraph),
        }
    }
}

/// The decoded taps of one max-pool output row ([`Sampler::pool_row`]).
enum PoolTaps<'s> {
    /// The input pixel of every tap (`idx[t * out_w + wo]`).
    Plain(&'s [u32]),
    /// The bilinear samples of every tap, in the same order.
    Bilinear(&'s [BilinearTap]),
}

/// A decoded, validated op.
#[derive(Clone, Copy, Debug)]
#[cfg_attr(
    not(all(feature = "f32", feature = "int8", feature = "points")),
    allow(dead_code)
)]
enum Op<'a> {
    Conv {
        src: Region,
        dst: Region,
        idx: Region,
        patch: Region,
        residual: Option<Region>,
        geom: SphereGeom,
        cin: usize,
        cout: usize,
        sampler: Sampler<'a>,
        weight: Weights<'a>,
        bias: &'a [f32],
        act: Act,
    },
    MaxPool {
        src: Region,
        dst: Region,
        scratch: Region,
        geom: SphereGeom,
        c: usize,
        sampler: Sampler<'a>,
    },
    Dense {
        src: Region,
        dst: Region,
        rows: usize,
        inp: usize,
        out: usize,
        weight: Weights<'a>,
        bias: Option<&'a [f32]>,
        act: Act,
    },
    Transform {
        src: Region,
        matrix: Region,
        dst: Region,
        rows: usize,
        d: usize,
    },
    MaxRows {
        src: Region,
        dst: Region,
        c: usize,
    },
    SqueezeExcite {
        x: Region,
        scratch: Region,
        c: usize,
        hidden: usize,
        fc1: Weights<'a>,
        fc2: Weights<'a>,
    },
    NetVlad {
        src: Region,
        dst: Region,
        scratch: Region,
        n: usize,
        c: usize,
        k: usize,
        normalize: bool,
        weights: VladWeights<'a>,
    },
    Gating {
        src: Region,
        dst: Region,
        scratch: Region,
        d: usize,
        weight: Weights<'a>,
        bias: &'a [f32],
    },
    Int8(int8::QOp<'a>),
}

/// The validated op list of a blob.
#[derive(Clone, Copy, Debug)]
pub struct Graph<'a> {
    blob: Blob<'a>,
    ops: Section<'a>,
    kernels: Kernels,
}

fn f32_bytes(elems: usize) -> Result<usize> {
    elems.checked_mul(4).ok_or(Error::BadGraph)
}

/// The product of `dims`, or `BadGraph` on overflow (usize is 32 bits on
/// Cortex-M).
fn prod(dims: &[usize]) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or(Error::BadGraph)
}

fn align_up(bytes: usize) -> usize {
    bytes.div_ceil(ALIGN) * ALIGN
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
        let kernels = Self::kernels_for(blob, kernels);
        let ops = blob.section(0)?;
        if ops.dtype != DType::Ops || ops.elems == 0 {
            return Err(Error::BadGraph);
        }
        let graph = Graph { blob, ops, kernels };
        let mut first_src = None;
        let mut last_dst = None;
        for i in 0..ops.elems {
            let (src, dst) = graph.op(i)?.io();
            first_src = first_src.or(Some(src));
            last_dst = Some(dst);
        }
        // The header's input and output must be what the first op reads and
        // the last op writes.
        let h = blob.header();
        let input = (h.input_offset, h.input_bytes());
        let output = (h.output_offset, prod(&[h.descriptor_len, 4])?);
        if first_src != Some(input) || last_dst != Some(output) {
            return Err(Error::BadHeader);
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
        run_op(self.op(index)?, self.kernels, arena)
    }

    fn region(&self, offset: u32, bytes: usize) -> Result<Region> {
        let offset = offset as usize;
        let end = offset.checked_add(bytes).ok_or(Error::BadGraph)?;
        if !offset.is_multiple_of(ALIGN) || end > self.blob.header().arena_bytes || bytes == 0 {
            return Err(Error::BadGraph);
        }
        Ok((offset, bytes))
    }

    fn section(&self, index: u32) -> Result<Section<'a>> {
        self.blob.section(index as usize)
    }

    fn weights(&self, index: u32, elems: usize) -> Result<Weights<'a>> {
        let s = self.section(index)?;
        let w = match s.dtype {
            DType::F32 => Weights::F32(cast(s.bytes)?),
            DType::F16 if op_set::F16 => Weights::F16(cast(s.bytes)?),
            DType::F16 => return Err(Error::Unsupported),
            _ => return Err(Error::BadGraph),
        };
        if w.len() != elems {
            return Err(Error::BadGraph);
        }
        Ok(w)
    }

    fn f32s(&self, index: u32, elems: usize) -> Result<&'a [f32]> {
        let s = self.section(index)?;
        if s.dtype != DType::F32 || s.elems != elems {
            return Err(Error::BadGraph);
        }
        cast(s.bytes)
    }

    fn opt_f32s(&self, index: u32, elems: usize) -> Result<Option<&'a [f32]>> {
        if index == NONE {
            return Ok(None);
        }
        self.f32s(index, elems).map(Some)
    }

    fn typed<T: crate::kernels::bytes::Plain>(&self, index: u32, dtype: DType) -> Result<&'a [T]> {
        let s = self.section(index)?;
        if s.dtype != dtype {
            return Err(Error::BadGraph);
        }
        cast(s.bytes)
    }

    fn geom(&self, r: &OpRecord) -> Result<SphereGeom> {
        let g = r.0[word::GEOMETRY];
        let geom = SphereGeom {
            h: r.dim(0)?,
            w: r.dim(1)?,
            k: (g & 0xFF) as usize,
            stride: ((g >> 8) & 0xFF) as usize,
        };
        if geom.k == 0 || geom.stride == 0 || geom.k.is_multiple_of(2) || g >> 24 != 0 {
            return Err(Error::BadGraph);
        }
        Ok(geom)
    }

    fn sampler(&self, r: &OpRecord, geom: SphereGeom, nearest: bool) -> Result<Sampler<'a>> {
        let pad = ((r.0[word::GEOMETRY] >> 16) & 0xFF) as usize;
        if r.0[word::FLAGS] & flag::SPHERICAL == 0 {
            if pad >= geom.k || r.0[word::S2] != NONE || r.0[word::S3] != NONE {
                return Err(Error::BadGraph);
            }
            return Ok(Sampler::Plain { pad });
        }
        if pad != 0 {
            return Err(Error::BadGraph);
        }
        let rows = self.typed::<u32>(r.0[word::S2], DType::U32)?;
        if nearest {
            let exceptions = self.typed::<u16>(r.0[word::S3], DType::U16)?;
            Ok(Sampler::Nearest(NearestTable::new(geom, rows, exceptions)?))
        } else {
            if r.0[word::S3] != NONE {
                return Err(Error::BadGraph);
            }
            Ok(Sampler::Bilinear(BilinearTable::new(geom, rows)?))
        }
    }

    /// Decodes and validates op `index`.
    fn op(&self, index: usize) -> Result<Op<'a>> {
        let r = self.record(index)?;
        let [code, flags, src, dst, scratch, aux, ..] = r.0;
        if opcode::since(code) > self.blob.header().version {
            return Err(Error::BadGraph);
        }
        if code <= opcode::GATING && r.0[word::QPARAMS] != 0 {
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
        let op = match code {
            opcode::CONV => {
                let geom = self.geom(&r)?;
                let (cin, cout) = (r.dim(2)?, r.dim(3)?);
                let sampler = self.sampler(&r, geom, true)?;
                let (oh, ow) = sampler.out_size(geom)?;
                let taps = geom.taps();
                let idx_bytes = align_up(f32_bytes(prod(&[taps, ow])?)?);
                let scratch = self.region(scratch, scratch_bytes(&r)?)?;
                let patch_bytes = scratch.1 - idx_bytes;
                let residual = if flags & flag::RESIDUAL != 0 {
                    Some(self.region(aux, f32_bytes(prod(&[oh, ow, cout])?)?)?)
                } else if aux != NONE {
                    return Err(Error::BadGraph);
                } else {
                    None
                };
                if act == Act::Sigmoid || flags & flag::NORMALIZE_INPUT != 0 {
                    return Err(Error::BadGraph);
                }
                Op::Conv {
                    src: self.region(src, f32_bytes(prod(&[geom.h, geom.w, cin])?)?)?,
                    dst: self.region(dst, f32_bytes(prod(&[oh, ow, cout])?)?)?,
                    idx: (scratch.0, idx_bytes),
                    patch: (scratch.0 + idx_bytes, patch_bytes),
                    residual,
                    geom,
                    cin,
                    cout,
                    sampler,
                    weight: self.weights(r.0[word::S0], prod(&[taps, cin, cout])?)?,
                    bias: self.f32s(r.0[word::S1], cout)?,
                    act,
                }
            }
            opcode::MAX_POOL => {
                let geom = self.geom(&r)?;
                let c = r.dim(2)?;
                let sampler = self.sampler(&r, geom, false)?;
                let (oh, ow) = sampler.out_size(geom)?;
                if flags & !flag::SPHERICAL != 0 || aux != NONE {
                    return Err(Error::BadGraph);
                }
                Op::MaxPool {
                    src: self.region(src, f32_bytes(prod(&[geom.h, geom.w, c])?)?)?,
                    dst: self.region(dst, f32_bytes(prod(&[oh, ow, c])?)?)?,
                    scratch: self.region(scratch, scratch_bytes(&r)?)?,
                    geom,
                    c,
                    sampler,
                }
            }
            opcode::DENSE => {
                let (rows, inp, out) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
                Op::Dense {
                    src: self.region(src, f32_bytes(prod(&[rows, inp])?)?)?,
                    dst: self.region(dst, f32_bytes(prod(&[rows, out])?)?)?,
                    rows,
                    inp,
                    out,
                    weight: self.weights(r.0[word::S0], prod(&[inp, out])?)?,
                    bias: self.opt_f32s(r.0[word::S1], out)?,
                    act,
                }
            }
            opcode::TRANSFORM => {
                let (rows, d) = (r.dim(0)?, r.dim(1)?);
                Op::Transform {
                    src: self.region(src, f32_bytes(prod(&[rows, d])?)?)?,
                    matrix: self.region(aux, f32_bytes(prod(&[d, d])?)?)?,
                    dst: self.region(dst, f32_bytes(prod(&[rows, d])?)?)?,
                    rows,
                    d,
                }
            }
            opcode::MAX_ROWS => {
                let (rows, c) = (r.dim(0)?, r.dim(1)?);
                Op::MaxRows {
                    src: self.region(src, f32_bytes(prod(&[rows, c])?)?)?,
                    dst: self.region(dst, f32_bytes(c)?)?,
                    c,
                }
            }
            opcode::SQUEEZE_EXCITE => {
                let (rows, c, hidden) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
                if dst != src {
                    return Err(Error::BadGraph);
                }
                Op::SqueezeExcite {
                    x: self.region(src, f32_bytes(prod(&[rows, c])?)?)?,
                    scratch: self.region(scratch, scratch_bytes(&r)?)?,
                    c,
                    hidden,
                    fc1: self.weights(r.0[word::S0], prod(&[c, hidden])?)?,
                    fc2: self.weights(r.0[word::S1], prod(&[hidden, c])?)?,
                }
            }
            opcode::NETVLAD => {
                let (n, c, k) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
                Op::NetVlad {
                    src: self.region(src, f32_bytes(prod(&[n, c])?)?)?,
                    dst: self.region(dst, f32_bytes(prod(&[k, c])?)?)?,
                    scratch: self.region(scratch, scratch_bytes(&r)?)?,
                    n,
                    c,
                    k,
                    normalize: flags & flag::NORMALIZE_INPUT != 0,
                    weights: VladWeights {
                        assign: self.f32s(r.0[word::S0], prod(&[c, k])?)?,
                        assign_bias: self.opt_f32s(r.0[word::S1], k)?,
                        centroids: self.f32s(r.0[word::S2], prod(&[k, c])?)?,
                    },
                }
            }
            opcode::GATING => {
                let d = r.dim(0)?;
                Op::Gating {
                    src: self.region(src, f32_bytes(d)?)?,
                    dst: self.region(dst, f32_bytes(d)?)?,
                    scratch: self.region(scratch, scratch_bytes(&r)?)?,
                    d,
                    weight: self.weights(r.0[word::S0], prod(&[d, d])?)?,
                    bias: self.f32s(r.0[word::S1], d)?,
                }
            }
            _ => Op::Int8(self.int8_op(&r, act)?),
        };
        check_disjoint(&op)?;
        Ok(op)
    }
}

/// Bytes of scratch that the op described by `r` needs (0 if none). The
/// host-side planner and the loader both use this, so they cannot disagree.
pub fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    let words = &r.0;
    let geom = || -> Result<(usize, usize)> {
        let g = words[word::GEOMETRY];
        let (w, k, stride, pad) = (
            r.dim(1)?,
            (g & 0xFF) as usize,
            ((g >> 8) & 0xFF) as usize,
            ((g >> 16) & 0xFF) as usize,
        );
        if k == 0 || stride == 0 {
            return Err(Error::BadGraph);
        }
        let out_w = if words[word::FLAGS] & flag::SPHERICAL != 0 {
            w.div_ceil(stride)
        } else {
            (w + 2 * pad).checked_sub(k).ok_or(Error::BadGraph)? / stride + 1
        };
        Ok((k * k, out_w))
    };
    match words[word::OPCODE] {
        opcode::CONV => {
            let (taps, out_w) = geom()?;
            Ok(align_up(f32_bytes(prod(&[taps, out_w])?)?)
                + f32_bytes(prod(&[out_w, taps, r.dim(2)?])?)?)
        }
        opcode::MAX_POOL => {
            let (taps, out_w) = geom()?;
            let per_tap = if words[word::FLAGS] & flag::SPHERICAL != 0 {
                core::mem::size_of::<BilinearTap>()
            } else {
                4
            };
            prod(&[taps, out_w, per_tap])
        }
        opcode::SQUEEZE_EXCITE => f32_bytes(r.dim(1)? + r.dim(2)?),
        opcode::NETVLAD => f32_bytes(prod(&[2 * r.dim(0)? + 1, r.dim(2)?])?),
        opcode::GATING => f32_bytes(r.dim(0)?),
        opcode::DENSE | opcode::TRANSFORM | opcode::MAX_ROWS => Ok(0),
        _ => int8::scratch_bytes(r, geom),
    }
}

impl Op<'_> {
    /// The regions of the op's main input and output.
    fn io(&self) -> (Region, Region) {
        match *self {
            Op::Conv { src, dst, .. }
            | Op::MaxPool { src, dst, .. }
            | Op::Dense { src, dst, .. }
            | Op::Transform { src, dst, .. }
            | Op::MaxRows { src, dst, .. }
            | Op::NetVlad { src, dst, .. }
            | Op::Gating { src, dst, .. } => (src, dst),
            Op::SqueezeExcite { x, .. } => (x, x),
            Op::Int8(q) => q.io(),
        }
    }
}

/// Pixels per output row of an `[out_h][out_w][c]` output of `dst_len`
/// elements, and the row's width `out_w * c` (non-zero), or `BadGraph`.
fn output_rows(dst_len: usize, c: usize, out_h: usize) -> Result<(usize, core::num::NonZeroUsize)> {
    let out_w = dst_len
        .checked_div(c)
        .and_then(|v| v.checked_div(out_h))
        .ok_or(Error::BadGraph)?;
    let width = out_w.checked_mul(c).ok_or(Error::BadGraph)?;
    Ok((out_w, nonzero(width, Error::BadGraph)?))
}

/// Output size of a plain (zero-padded) k x k conv or pool.
fn plain_out(g: SphereGeom, pad: usize) -> Result<(usize, usize)> {
    let out = |n: usize| {
        (n + 2 * pad)
            .checked_sub(g.k)
            .and_then(|v| v.checked_div(g.stride))
            .map(|v| v + 1)
            .ok_or(Error::BadGraph)
    };
    Ok((out(g.h)?, out(g.w)?))
}

fn overlaps(a: Region, b: Region) -> bool {
    a.0 < b.0 + b.1 && b.0 < a.0 + a.1
}

fn check_disjoint(op: &Op<'_>) -> Result<()> {
    let mut regions: heapless::Vec<Region, 5> = heapless::Vec::new();
    let mut push = |r: Region| regions.push(r).map_err(|_| Error::BadGraph);
    match *op {
        Op::Conv {
            src,
            dst,
            idx,
            patch,
            residual,
            ..
        } => {
            push(src)?;
            push(dst)?;
            push(idx)?;
            push(patch)?;
            if let Some(r) = residual {
                push(r)?;
            }
        }
        Op::MaxPool {
            src, dst, scratch, ..
        }
        | Op::NetVlad {
            src, dst, scratch, ..
        }
        | Op::Gating {
            src, dst, scratch, ..
        } => {
            push(src)?;
            push(dst)?;
            push(scratch)?;
        }
        Op::Dense { src, dst, .. } | Op::MaxRows { src, dst, .. } => {
            push(src)?;
            push(dst)?;
        }
        Op::Transform {
            src, matrix, dst, ..
        } => {
            push(src)?;
            push(matrix)?;
            push(dst)?;
        }
        Op::Int8(q) => {
            for r in q.regions() {
                push(r)?;
            }
        }
        Op::SqueezeExcite { x, scratch, .. } => {
            push(x)?;
            push(scratch)?;
        }
    }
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
/// loops (without a CPU's tuning) measured 2.8x slower than its 256-bit one.
/// The results do not change (no float contraction; integer code exact).
fn run_op(op: Op<'_>, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
    match kernels.isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 | Isa::Avx512Vnni => {
            // SAFETY: `kernels` proves that the CPU supports AVX2 and FMA
            // (every one of these variants includes them).
            unsafe { run_op_avx2(op, kernels, arena) }
        }
        _ => run_op_body(op, kernels, arena),
    }
}

/// [`run_op_body`] compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,avx2,fma")]
fn run_op_avx2(op: Op<'_>, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
    run_op_body(op, kernels, arena)
}

#[cfg_attr(target_arch = "x86_64", inline(always))]
fn run_op_body(op: Op<'_>, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
    match op {
        #[cfg(feature = "int8")]
        Op::Int8(q) => q.run(kernels, arena),
        #[cfg(feature = "f32")]
        Op::Conv {
            src,
            dst,
            idx,
            patch,
            residual,
            geom,
            cin,
            cout,
            sampler,
            weight,
            bias,
            act,
        } => {
            let res_region = residual.unwrap_or((patch.0 + patch.1, 0));
            let [src, dst, idx, patch, res] = carve(arena, [src, dst, idx, patch, res_region])?;
            let (src, dst): (&[f32], &mut [f32]) = (cast(src)?, cast_mut(dst)?);
            let idx: &mut [u32] = cast_mut(idx)?;
            let patch: &mut [f32] = cast_mut(patch)?;
            let res: &[f32] = cast(res)?;
            let taps = geom.taps();
            let (out_w, row_width) = output_rows(dst.len(), cout, sampler.out_size(geom)?.0)?;
            let idx = idx.get_mut(..taps * out_w).ok_or(Error::BadGraph)?;
            for (ho, out_row) in rows_mut(dst, row_width).enumerate() {
                sampler.conv_row(geom, ho, out_w, idx)?;
                gather_patches(src, cin, idx, taps, patch)?;
                let residual = match residual {
                    Some(_) => Some(
                        res.get(ho * out_w * cout..(ho + 1) * out_w * cout)
                            .ok_or(Error::BadGraph)?,
                    ),
                    None => None,
                };
                with_weights!(weight, w => gemm(kernels, out_w, taps * cin, cout, patch, w, Some(bias), residual, act, out_row))?;
            }
            Ok(())
        }
        #[cfg(feature = "f32")]
        Op::MaxPool {
            src,
            dst,
            scratch,
            geom,
            c,
            sampler,
        } => {
            let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
            let (src, dst): (&[f32], &mut [f32]) = (cast(src)?, cast_mut(dst)?);
            let taps = geom.taps();
            let (out_w, row_width) = output_rows(dst.len(), c, sampler.out_size(geom)?.0)?;
            for (ho, out_row) in rows_mut(dst, row_width).enumerate() {
                match sampler.pool_row(geom, ho, out_w, scratch)? {
                    PoolTaps::Plain(idx) => max_pool_row(src, c, idx, taps, out_row)?,
                    PoolTaps::Bilinear(samples) => {
                        bilinear_max_pool_row(src, c, samples, taps, out_row)?
                    }
                }
            }
            Ok(())
        }
        #[cfg(feature = "f32")]
        Op::Dense {
            src,
            dst,
            rows,
            inp,
            out,
            weight,
            bias,
            act,
        } => {
            let [src, dst] = carve(arena, [src, dst])?;
            let (src, dst): (&[f32], &mut [f32]) = (cast(src)?, cast_mut(dst)?);
            with_weights!(weight, w => gemm(kernels, rows, inp, out, src, w, bias, None, act, dst))
        }
        #[cfg(feature = "points")]
        Op::Transform {
            src,
            matrix,
            dst,
            rows,
            d,
        } => {
            let [src, matrix, dst] = carve(arena, [src, matrix, dst])?;
            let (src, matrix, dst): (&[f32], &[f32], &mut [f32]) =
                (cast(src)?, cast(matrix)?, cast_mut(dst)?);
            gemm(kernels, rows, d, d, src, matrix, None, None, Act::None, dst)
        }
        #[cfg(feature = "points")]
        Op::MaxRows { src, dst, c } => {
            let [src, dst] = carve(arena, [src, dst])?;
            max_rows(cast(src)?, c, cast_mut(dst)?)
        }
        Op::SqueezeExcite {
            x,
            scratch,
            c,
            hidden,
            fc1,
            fc2,
        } => {
            let [x, scratch] = carve(arena, [x, scratch])?;
            let x: &mut [f32] = cast_mut(x)?;
            let (z, h) = cast_mut::<f32>(scratch)?
                .split_at_mut_checked(c)
                .ok_or(Error::BadGraph)?;
            mean_rows(x, c, z)?;
            with_weights!(fc1, w => gemm(kernels, 1, c, hidden, z, w, None, None, Act::Relu, h))?;
            with_weights!(fc2, w => gemm(kernels, 1, hidden, c, h, w, None, None, Act::Sigmoid, z))?;
            scale_rows(x, z)
        }
        Op::NetVlad {
            src,
            dst,
            scratch,
            n,
            c,
            k,
            normalize,
            weights,
        } => {
            let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
            netvlad(
                kernels,
                cast_mut(src)?,
                n,
                c,
                k,
                normalize,
                weights,
                cast_mut(scratch)?,
                cast_mut(dst)?,
            )
        }
        Op::Gating {
            src,
            dst,
            scratch,
            d,
            weight,
            bias,
        } => {
            let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
            let (y, out, g): (&[f32], &mut [f32], &mut [f32]) =
                (cast(src)?, cast_mut(dst)?, cast_mut(scratch)?);
            with_weights!(weight, w => gemm(kernels, 1, d, d, y, w, Some(bias), None, Act::Sigmoid, g))?;
            for ((o, &v), &gate) in out.iter_mut().zip(y).zip(g.iter()) {
                *o = v * gate;
            }
            Ok(())
        }
        // Ops this build leaves out (never decoded: `op_set`).
        #[allow(unreachable_patterns)]
        _ => Err(Error::Unsupported),
    }
}
