//! One op record of the op list: its 16 words by name ([`word`]), the
//! values of its opcode ([`opcode`]) and flags ([`flag`]) words (see the
//! tables of [`crate::graph`]).

use crate::error::{Error, Result};
use crate::format::{Section, OP_RECORD_BYTES};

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

    /// The flags op `code` may carry (any other bit set is `BadGraph`).
    pub const fn allowed(code: u32) -> u32 {
        use super::opcode::*;
        match code {
            CONV | CONV_I8 => RELU | SPHERICAL | RESIDUAL,
            MAX_POOL | MAX_POOL_I8 => SPHERICAL,
            DENSE => RELU | SIGMOID,
            DENSE_I8 => RELU | SIGMOID | OUTPUT_F32,
            NETVLAD => NORMALIZE_INPUT,
            _ => 0,
        }
    }
}

/// One op record as 16 words; the writer builds these, the loader reads them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OpRecord(pub [u32; 16]);

impl OpRecord {
    /// Reads record `index` of the op section.
    pub fn read(ops: &Section<'_>, index: usize) -> Result<Self> {
        let start = index.checked_mul(OP_RECORD_BYTES).ok_or(Error::BadGraph)?;
        let end = start.checked_add(OP_RECORD_BYTES).ok_or(Error::BadGraph)?;
        let bytes = ops.bytes.get(start..end).ok_or(Error::BadGraph)?;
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

    /// Dim `d_i` (word `DIMS + i`), non-zero and at most [`MAX_DIM`].
    pub(super) fn dim(&self, i: usize) -> Result<usize> {
        let d = self.0[word::DIMS + i] as usize;
        if d == 0 || d > MAX_DIM {
            return Err(Error::BadGraph);
        }
        Ok(d)
    }
}
