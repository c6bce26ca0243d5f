//! Max over rows (MAX_ROWS, MAX_ROWS_I8): the point branch's symmetric
//! function, `[rows][c]` to `[c]`.

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{f32_bytes, prod, regions, Operands, Regions};
use super::record::OpRecord;
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::rows::{nonzero, rows};
use crate::kernels::vector::max_rows;

/// A decoded MAX_ROWS (f32) or MAX_ROWS_I8 (int8, same scale).
#[derive(Clone, Copy, Debug)]
pub(super) struct MaxRows {
    src: Region,
    dst: Region,
    rows: usize,
    c: usize,
    int8: bool,
}

impl MaxRows {
    /// Decodes MAX_ROWS record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'_>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, ..] = r.0;
        let (rows, c) = (r.dim(0)?, r.dim(1)?);
        Ok(MaxRows {
            src: g.region(src, f32_bytes(prod(&[rows, c])?)?)?,
            dst: g.region(dst, f32_bytes(c)?)?,
            rows,
            c,
            int8: false,
        })
    }

    /// Decodes MAX_ROWS_I8 record `r`.
    #[inline(always)]
    pub(super) fn decode_i8(g: &Operands<'_>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, ..] = r.0;
        let (rows, c) = (r.dim(0)?, r.dim(1)?);
        Ok(MaxRows {
            src: g.region(src, prod(&[rows, c])?)?,
            dst: g.region(dst, c)?,
            rows,
            c,
            int8: true,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let tensor = if self.int8 { Tensor::i8 } else { Tensor::f32 };
        Ok(Flow::new(
            tensor(self.src, Shape::Matrix(self.rows, self.c)),
            tensor(self.dst, Shape::Matrix(1, self.c)),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst])
    }

    /// Runs the f32 op (MAX_ROWS) on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, arena: &mut [u8]) -> Result<()> {
        let [src, dst] = carve(arena, [self.src, self.dst])?;
        max_rows(cast(src)?, self.c, cast_mut(dst)?)
    }

    /// Runs the int8 op (MAX_ROWS_I8) on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run_i8(self, arena: &mut [u8]) -> Result<()> {
        let [src, dst] = carve(arena, [self.src, self.dst])?;
        let (src, dst): (&[i8], &mut [i8]) = (cast(src)?, cast_mut(dst)?);
        dst.fill(i8::MIN);
        for row in rows(src, nonzero(self.c, Error::BadGraph)?) {
            dst.iter_mut().zip(row).for_each(|(o, &x)| *o = (*o).max(x));
        }
        Ok(())
    }
}
