//! Context gating (GATING, GATING_I8): `y * sigmoid(y . W + b)` on the
//! descriptor, with f32 / f16 weights or int8 ones (then `y` is quantized
//! first and the product accumulates in i32).

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{
    add, align_up, f32_bytes, prod, regions, with_weights, Operands, Regions, Weights,
};
use super::qparams::Params;
use super::record::{word, OpRecord};
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::gemm::{gemm, Act};
use crate::kernels::isa::Kernels;
use crate::kernels::qgemm::gemm_i8_i32;
use crate::kernels::quantize::quantize;
use crate::kernels::vector::sigmoid;

/// A decoded GATING: f32 `[d]` to f32 `[d]`.
#[derive(Clone, Copy, Debug)]
pub(super) struct Gating<'a> {
    src: Region,
    dst: Region,
    scratch: Region,
    d: usize,
    weight: Weights<'a>,
    bias: &'a [f32],
}

/// A decoded GATING_I8: f32 `[d]` to f32 `[d]` through int8 weights.
#[derive(Clone, Copy, Debug)]
pub(super) struct GatingI8<'a> {
    src: Region,
    dst: Region,
    yq: Region,
    acc: Region,
    d: usize,
    weight: &'a [i8],
    bias: &'a [i32],
    params: Params<'a>,
}

/// Scratch bytes of a GATING: the gates `[d]`.
pub(super) fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    f32_bytes(r.dim(0)?)
}

/// Scratch bytes of a GATING_I8: the quantized `y` (aligned), then the i32
/// accumulators.
pub(super) fn scratch_bytes_i8(r: &OpRecord) -> Result<usize> {
    add(align_up(r.dim(0)?)?, prod(&[r.dim(0)?, 4])?)
}

impl<'a> Gating<'a> {
    /// Decodes GATING record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, scratch, ..] = r.0;
        let d = r.dim(0)?;
        Ok(Gating {
            src: g.region(src, f32_bytes(d)?)?,
            dst: g.region(dst, f32_bytes(d)?)?,
            scratch: g.region(scratch, scratch_bytes(r)?)?,
            d,
            weight: g.weights(r.0[word::S0], prod(&[d, d])?)?,
            bias: g.f32s(r.0[word::S1], d)?,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let vector = Shape::Matrix(1, self.d);
        Ok(Flow::new(
            Tensor::f32(self.src, vector),
            Tensor::f32(self.dst, vector),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst, self.scratch])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let Gating {
            src,
            dst,
            scratch,
            d,
            weight,
            bias,
        } = self;
        let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
        let (y, out, g): (&[f32], &mut [f32], &mut [f32]) =
            (cast(src)?, cast_mut(dst)?, cast_mut(scratch)?);
        with_weights!(weight, w => gemm(kernels, 1, d, d, y, w, Some(bias), None, Act::Sigmoid, g))?;
        for ((o, &v), &gate) in out.iter_mut().zip(y).zip(g.iter()) {
            *o = v * gate;
        }
        Ok(())
    }
}

impl<'a> GatingI8<'a> {
    /// Decodes GATING_I8 record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, scratch, ..] = r.0;
        let d = r.dim(0)?;
        let params = g.params(r.0[word::QPARAMS], d)?;
        params.zp(0)?;
        params.scale(1)?;
        params.check_f32_output()?;
        let scratch = g.region(scratch, scratch_bytes_i8(r)?)?;
        Ok(GatingI8 {
            src: g.region(src, prod(&[d, 4])?)?,
            dst: g.region(dst, prod(&[d, 4])?)?,
            yq: (scratch.0, align_up(d)?),
            acc: (add(scratch.0, align_up(d)?)?, prod(&[d, 4])?),
            d,
            weight: g.i8s(r.0[word::S0], prod(&[d, d])?)?,
            bias: g.i32s(r.0[word::S1], d)?,
            params,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let vector = Shape::Matrix(1, self.d);
        Ok(Flow::new(
            Tensor::f32(self.src, vector),
            Tensor::f32(self.dst, vector),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst, self.yq, self.acc])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let GatingI8 {
            src,
            dst,
            yq,
            acc,
            d,
            weight,
            bias,
            params,
        } = self;
        let [src, dst, yq, acc] = carve(arena, [src, dst, yq, acc])?;
        let (y, out): (&[f32], &mut [f32]) = (cast(src)?, cast_mut(dst)?);
        let yq: &mut [i8] = cast_mut::<i8>(yq)?.get_mut(..d).ok_or(Error::BadGraph)?;
        let acc: &mut [i32] = cast_mut(acc)?;
        quantize(y, params.scale(1)?, params.zp(0)?, yq)?;
        gemm_i8_i32(kernels, 1, d, d, yq, weight, bias, acc)?;
        for (((o, &v), &a), s) in out.iter_mut().zip(y).zip(acc.iter()).zip(params.scales()) {
            *o = v * sigmoid(a as f32 * s);
        }
        Ok(())
    }
}
