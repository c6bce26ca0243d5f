//! Quantization (QUANTIZE, DEQUANTIZE): f32 to int8 and back with one
//! scale and zero point, where the int8 body of a blob meets its f32 input
//! or head.

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{prod, regions, Operands, Regions};
use super::record::{word, OpRecord};
use crate::arena::{carve, Region};
use crate::error::Result;
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::quantize::{dequantize, quantize};

/// A decoded QUANTIZE (f32 `src` to int8 `dst`) or DEQUANTIZE (int8 `src`
/// to f32 `dst`) of `len` values.
#[derive(Clone, Copy, Debug)]
pub(super) struct Quantization {
    src: Region,
    dst: Region,
    len: usize,
    to_int8: bool,
    scale: f32,
    zero_point: i32,
}

impl Quantization {
    /// Decodes QUANTIZE (`to_int8`) or DEQUANTIZE record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'_>, r: &OpRecord, to_int8: bool) -> Result<Self> {
        let [_, _, src, dst, ..] = r.0;
        let len = r.dim(0)?;
        let p = g.params(r.0[word::QPARAMS], 0)?;
        let (scale, zero_point) = (p.scale(1)?, p.zp(0)?);
        let (f, q) = (prod(&[len, 4])?, len);
        let (src_bytes, dst_bytes) = if to_int8 { (f, q) } else { (q, f) };
        Ok(Quantization {
            src: g.region(src, src_bytes)?,
            dst: g.region(dst, dst_bytes)?,
            len,
            to_int8,
            scale,
            zero_point,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        // The output keeps the input's shape.
        let (f32s, i8s): (fn(_, _) -> _, fn(_, _) -> _) = (Tensor::f32, Tensor::i8);
        let (input, output) = if self.to_int8 {
            (f32s, i8s)
        } else {
            (i8s, f32s)
        };
        let len = Shape::Elements(self.len);
        Ok(Flow::new(input(self.src, len), output(self.dst, len)))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst])
    }

    /// Runs a QUANTIZE on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run_quantize(self, arena: &mut [u8]) -> Result<()> {
        let [src, dst] = carve(arena, [self.src, self.dst])?;
        quantize(cast(src)?, self.scale, self.zero_point, cast_mut(dst)?)
    }

    /// Runs a DEQUANTIZE on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run_dequantize(self, arena: &mut [u8]) -> Result<()> {
        let [src, dst] = carve(arena, [self.src, self.dst])?;
        dequantize(cast(src)?, self.scale, self.zero_point, cast_mut(dst)?)
    }
}
