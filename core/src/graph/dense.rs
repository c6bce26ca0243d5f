//! Per-row matrix products: the dense layer (DENSE, DENSE_I8) of the point
//! branch's MLPs and the image head, and TRANSFORM, the product of every
//! point with the transform net's run-time matrix.

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{f32_bytes, prod, regions, with_weights, Operands, Regions, Weights};
use super::qparams::Params;
use super::record::{flag, word, OpRecord};
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::gemm::{gemm, Act};
use crate::kernels::isa::Kernels;
use crate::kernels::qgemm::{gemm_i8, gemm_i8_i32};
use crate::kernels::requant::OutputStage;
use crate::kernels::rows::{nonzero, rows_mut};
use crate::kernels::vector::sigmoid;

/// A decoded DENSE: `act(x . W + b)` for every f32 row `[rows][inp]`.
#[derive(Clone, Copy, Debug)]
pub(super) struct Dense<'a> {
    src: Region,
    dst: Region,
    rows: usize,
    inp: usize,
    out: usize,
    weight: Weights<'a>,
    bias: Option<&'a [f32]>,
    act: Act,
}

/// A decoded DENSE_I8: int8 rows to int8 rows, or (`f32_out`) to f32 rows
/// with the activation in f32.
#[derive(Clone, Copy, Debug)]
pub(super) struct DenseI8<'a> {
    src: Region,
    dst: Region,
    rows: usize,
    inp: usize,
    out: usize,
    weight: &'a [i8],
    bias: &'a [i32],
    params: Params<'a>,
    f32_out: bool,
    act: Act,
}

/// A decoded TRANSFORM: `x[rows][d] . T[d][d]`, T read from the arena.
#[derive(Clone, Copy, Debug)]
pub(super) struct Transform {
    src: Region,
    matrix: Region,
    dst: Region,
    rows: usize,
    d: usize,
}

impl<'a> Dense<'a> {
    /// Decodes DENSE record `r` (activation `act`).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord, act: Act) -> Result<Self> {
        let [_, _, src, dst, ..] = r.0;
        let (rows, inp, out) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
        Ok(Dense {
            src: g.region(src, f32_bytes(prod(&[rows, inp])?)?)?,
            dst: g.region(dst, f32_bytes(prod(&[rows, out])?)?)?,
            rows,
            inp,
            out,
            weight: g.weights(r.0[word::S0], prod(&[inp, out])?)?,
            bias: g.opt_f32s(r.0[word::S1], out)?,
            act,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        Ok(Flow::new(
            Tensor::f32(self.src, Shape::Matrix(self.rows, self.inp)),
            Tensor::f32(self.dst, Shape::Matrix(self.rows, self.out)),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let Dense {
            src,
            dst,
            rows,
            inp,
            out,
            weight,
            bias,
            act,
        } = self;
        let [src, dst] = carve(arena, [src, dst])?;
        let (src, dst): (&[f32], &mut [f32]) = (cast(src)?, cast_mut(dst)?);
        with_weights!(weight, w => gemm(kernels, rows, inp, out, src, w, bias, None, act, dst))
    }
}

impl<'a> DenseI8<'a> {
    /// Decodes DENSE_I8 record `r` (activation `act`).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord, act: Act) -> Result<Self> {
        let [_, flags, src, dst, ..] = r.0;
        let (rows, inp, out) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
        let f32_out = flags & flag::OUTPUT_F32 != 0;
        let params = g.params(r.0[word::QPARAMS], out)?;
        params.zp(0)?;
        if f32_out {
            params.check_f32_output()?;
        } else {
            params.check_int8_output(false)?;
        }
        if !f32_out && act == Act::Sigmoid {
            return Err(Error::BadGraph);
        }
        let out_bytes = prod(&[rows, out, if f32_out { 4 } else { 1 }])?;
        Ok(DenseI8 {
            src: g.region(src, prod(&[rows, inp])?)?,
            dst: g.region(dst, out_bytes)?,
            rows,
            inp,
            out,
            weight: g.i8s(r.0[word::S0], prod(&[inp, out])?)?,
            bias: g.i32s(r.0[word::S1], out)?,
            params,
            f32_out,
            act,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let output = if self.f32_out {
            Tensor::f32
        } else {
            Tensor::i8
        };
        Ok(Flow::new(
            Tensor::i8(self.src, Shape::Matrix(self.rows, self.inp)),
            output(self.dst, Shape::Matrix(self.rows, self.out)),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let DenseI8 {
            src,
            dst,
            rows,
            inp,
            out,
            weight,
            bias,
            params,
            f32_out,
            act,
        } = self;
        let [src, dst] = carve(arena, [src, dst])?;
        let src: &[i8] = cast(src)?;
        if !f32_out {
            let (min, max) = params.clamp()?;
            let stage = OutputStage {
                bias,
                requant: params.channels,
                zero_point: params.zp(1)?,
                min,
                max,
            };
            return gemm_i8(
                kernels,
                rows,
                inp,
                out,
                src,
                weight,
                &stage,
                None,
                cast_mut(dst)?,
            );
        }
        gemm_i8_i32(kernels, rows, inp, out, src, weight, bias, cast_mut(dst)?)?;
        let dst: &mut [f32] = cast_mut(dst)?;
        for row in rows_mut(dst, nonzero(out, Error::BadGraph)?) {
            for (v, s) in row.iter_mut().zip(params.scales()) {
                let x = v.to_bits() as i32 as f32 * s;
                *v = match act {
                    Act::None => x,
                    Act::Relu => x.max(0.0),
                    Act::Sigmoid => sigmoid(x),
                };
            }
        }
        Ok(())
    }
}

impl Transform {
    /// Decodes TRANSFORM record `r` (the matrix is the extra input).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'_>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, _, aux, ..] = r.0;
        let (rows, d) = (r.dim(0)?, r.dim(1)?);
        Ok(Transform {
            src: g.region(src, f32_bytes(prod(&[rows, d])?)?)?,
            matrix: g.region(aux, f32_bytes(prod(&[d, d])?)?)?,
            dst: g.region(dst, f32_bytes(prod(&[rows, d])?)?)?,
            rows,
            d,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let rows = Shape::Matrix(self.rows, self.d);
        Ok(Flow {
            input: Tensor::f32(self.src, rows),
            extra: Some(Tensor::f32(
                self.matrix,
                Shape::Elements(self.d.saturating_mul(self.d)),
            )),
            output: Tensor::f32(self.dst, rows),
            ends_input: false,
        })
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.matrix, self.dst])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let Transform {
            src,
            matrix,
            dst,
            rows,
            d,
        } = self;
        let [src, matrix, dst] = carve(arena, [src, matrix, dst])?;
        let (src, matrix, dst): (&[f32], &[f32], &mut [f32]) =
            (cast(src)?, cast(matrix)?, cast_mut(dst)?);
        gemm(kernels, rows, d, d, src, matrix, None, None, Act::None, dst)
    }
}
