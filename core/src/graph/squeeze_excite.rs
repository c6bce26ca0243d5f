//! Squeeze-and-excitation (SQUEEZE_EXCITE, SQUEEZE_EXCITE_I8): channel
//! gates `sigmoid(relu(mean(x) . fc1) . fc2)`, applied in place to f32
//! features, or written out as f32 gates of int8 features (which the
//! NETVLAD_I8 that follows applies).

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{f32_bytes, prod, regions, with_weights, Operands, Regions, Weights};
use super::record::{word, OpRecord, NONE};
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::gemm::{gemm, Act};
use crate::kernels::isa::Kernels;
use crate::kernels::vector::{mean_rows, scale_rows};
use crate::kernels::vlad::int8::{
    squeeze_excite_gates_i8, squeeze_excite_i8_scratch_bytes, ChannelAffine, SE_MAX_ROWS,
};

/// A decoded SQUEEZE_EXCITE: f32 `x[rows][c]` scaled in place by its gates.
#[derive(Clone, Copy, Debug)]
pub(super) struct SqueezeExcite<'a> {
    x: Region,
    scratch: Region,
    rows: usize,
    c: usize,
    hidden: usize,
    fc1: Weights<'a>,
    fc2: Weights<'a>,
}

/// A decoded SQUEEZE_EXCITE_I8: the f32 gates `[c]` of int8 features
/// `[rows][c]` ([`squeeze_excite_gates_i8`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct SqueezeExciteI8<'a> {
    src: Region,
    dst: Region,
    scratch: Region,
    rows: usize,
    c: usize,
    hidden: usize,
    fc1: &'a [f32],
    fc2: &'a [f32],
    features: &'a [ChannelAffine],
}

/// Scratch bytes of a SQUEEZE_EXCITE: the mean `[c]` and hidden `[hidden]`.
pub(super) fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    f32_bytes(r.dim(1)? + r.dim(2)?)
}

/// Scratch bytes of a SQUEEZE_EXCITE_I8.
pub(super) fn scratch_bytes_i8(r: &OpRecord) -> Result<usize> {
    squeeze_excite_i8_scratch_bytes(r.dim(1)?, r.dim(2)?).ok_or(Error::BadGraph)
}

impl<'a> SqueezeExcite<'a> {
    /// Decodes SQUEEZE_EXCITE record `r` (in place: source = destination).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, scratch, ..] = r.0;
        let (rows, c, hidden) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
        if dst != src {
            return Err(Error::BadGraph);
        }
        Ok(SqueezeExcite {
            x: g.region(src, f32_bytes(prod(&[rows, c])?)?)?,
            scratch: g.region(scratch, scratch_bytes(r)?)?,
            rows,
            c,
            hidden,
            fc1: g.weights(r.0[word::S0], prod(&[c, hidden])?)?,
            fc2: g.weights(r.0[word::S1], prod(&[hidden, c])?)?,
        })
    }

    /// The main input and output (one region: the op runs in place).
    pub(super) fn io(&self) -> (Region, Region) {
        (self.x, self.x)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let x = Tensor::f32(self.x, Shape::Matrix(self.rows, self.c));
        Ok(Flow::new(x, x))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.x, self.scratch])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let SqueezeExcite {
            x,
            scratch,
            rows: _,
            c,
            hidden,
            fc1,
            fc2,
        } = self;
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
}

impl<'a> SqueezeExciteI8<'a> {
    /// Decodes SQUEEZE_EXCITE_I8 record `r` (no flags, no extra input,
    /// `rows <= SE_MAX_ROWS`).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, flags, src, dst, scratch, aux, ..] = r.0;
        let (rows, c, hidden) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
        if flags != 0
            || aux != NONE
            || rows > SE_MAX_ROWS
            || r.0[word::S2] != NONE
            || r.0[word::S3] != NONE
        {
            return Err(Error::BadGraph);
        }
        Ok(SqueezeExciteI8 {
            src: g.region(src, prod(&[rows, c])?)?,
            dst: g.region(dst, prod(&[c, 4])?)?,
            scratch: g.region(scratch, scratch_bytes_i8(r)?)?,
            rows,
            c,
            hidden,
            fc1: g.f32s(r.0[word::S0], prod(&[c, hidden])?)?,
            fc2: g.f32s(r.0[word::S1], prod(&[hidden, c])?)?,
            features: g.affine(r.0[word::QPARAMS], c)?,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        Ok(Flow::new(
            Tensor::i8(self.src, Shape::Matrix(self.rows, self.c)),
            Tensor::f32(self.dst, Shape::Matrix(1, self.c)),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst, self.scratch])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, arena: &mut [u8]) -> Result<()> {
        let SqueezeExciteI8 {
            src,
            dst,
            scratch,
            rows,
            c,
            hidden,
            fc1,
            fc2,
            features,
        } = self;
        let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
        squeeze_excite_gates_i8(
            cast(src)?,
            rows,
            c,
            hidden,
            features,
            fc1,
            fc2,
            scratch,
            cast_mut(dst)?,
        )
    }
}
