//! Max-pool (MAX_POOL, MAX_POOL_I8): the spherical bilinear pool over the
//! sphere's tables, or the plain (-inf padded) k x k window.

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{f32_bytes, prod, regions, Operands, Regions};
use super::record::{flag, word, OpRecord, NONE};
use super::sampler::output_rows;
use super::sampler::{geometry, taps_and_out_w, PoolTaps, Sampler};
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::pool::bilinear_i8::bilinear_max_pool_table_row_i8;
use crate::kernels::pool::{bilinear_max_pool_row, max_pool_row, max_pool_row_i8};
use crate::kernels::rows::rows_mut;
use crate::sphere::{BilinearTap, SphereGeom};

/// A decoded MAX_POOL: f32 `[h][w][c]` to f32 `[oh][ow][c]`.
#[derive(Clone, Copy, Debug)]
pub(super) struct MaxPool<'a> {
    src: Region,
    dst: Region,
    scratch: Region,
    geom: SphereGeom,
    c: usize,
    sampler: Sampler<'a>,
}

/// A decoded MAX_POOL_I8: int8 `[h][w][c]` to int8 `[oh][ow][c]` (same
/// scale; the bilinear taps interpolate around `zero_point`).
#[derive(Clone, Copy, Debug)]
pub(super) struct MaxPoolI8<'a> {
    src: Region,
    dst: Region,
    scratch: Region,
    geom: SphereGeom,
    c: usize,
    sampler: Sampler<'a>,
    zero_point: i32,
}

/// Scratch bytes of a MAX_POOL or MAX_POOL_I8: the decoded taps of one
/// output row, a `u32` pixel or a [`BilinearTap`] per tap.
pub(super) fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    let (taps, out_w) = taps_and_out_w(r)?;
    let per_tap = if r.0[word::FLAGS] & flag::SPHERICAL != 0 {
        core::mem::size_of::<BilinearTap>()
    } else {
        4
    };
    prod(&[taps, out_w, per_tap])
}

/// The geometry, sampler and output size of pool record `r`, its flags and
/// extra input checked.
fn decode_window<'a>(
    g: &Operands<'a>,
    r: &OpRecord,
) -> Result<(SphereGeom, Sampler<'a>, (usize, usize))> {
    let [_, flags, _, _, _, aux, ..] = r.0;
    let geom = geometry(r)?;
    let sampler = Sampler::decode(g, r, geom, false)?;
    let out = sampler.out_size(geom)?;
    if flags & !flag::SPHERICAL != 0 || aux != NONE {
        return Err(Error::BadGraph);
    }
    Ok((geom, sampler, out))
}

impl<'a> MaxPool<'a> {
    /// Decodes MAX_POOL record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, scratch, ..] = r.0;
        let c = r.dim(2)?;
        let (geom, sampler, (oh, ow)) = decode_window(g, r)?;
        Ok(MaxPool {
            src: g.region(src, f32_bytes(prod(&[geom.h, geom.w, c])?)?)?,
            dst: g.region(dst, f32_bytes(prod(&[oh, ow, c])?)?)?,
            scratch: g.region(scratch, scratch_bytes(r)?)?,
            geom,
            c,
            sampler,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let out = self.sampler.out_size(self.geom)?;
        let input = Shape::Image(self.geom.h, self.geom.w, self.c);
        let output = Shape::Image(out.0, out.1, self.c);
        Ok(Flow::new(
            Tensor::f32(self.src, input),
            Tensor::f32(self.dst, output),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst, self.scratch])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, arena: &mut [u8]) -> Result<()> {
        let MaxPool {
            src,
            dst,
            scratch,
            geom,
            c,
            sampler,
        } = self;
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
}

impl<'a> MaxPoolI8<'a> {
    /// Decodes MAX_POOL_I8 record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, _, src, dst, scratch, ..] = r.0;
        let c = r.dim(2)?;
        let (geom, sampler, (oh, ow)) = decode_window(g, r)?;
        Ok(MaxPoolI8 {
            src: g.region(src, prod(&[geom.h, geom.w, c])?)?,
            dst: g.region(dst, prod(&[oh, ow, c])?)?,
            scratch: g.region(scratch, scratch_bytes(r)?)?,
            geom,
            c,
            sampler,
            zero_point: g.params(r.0[word::QPARAMS], 0)?.zp(0)?,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let out = self.sampler.out_size(self.geom)?;
        let input = Shape::Image(self.geom.h, self.geom.w, self.c);
        let output = Shape::Image(out.0, out.1, self.c);
        Ok(Flow::new(
            Tensor::i8(self.src, input),
            Tensor::i8(self.dst, output),
        ))
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst, self.scratch])
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, arena: &mut [u8]) -> Result<()> {
        let MaxPoolI8 {
            src,
            dst,
            scratch,
            geom,
            c,
            sampler,
            zero_point,
        } = self;
        let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
        let (src, dst): (&[i8], &mut [i8]) = (cast(src)?, cast_mut(dst)?);
        let taps = geom.taps();
        let (out_w, row_width) = output_rows(dst.len(), c, sampler.out_size(geom)?.0)?;
        for (ho, out_row) in rows_mut(dst, row_width).enumerate() {
            // The bilinear pool reads its table itself (no taps in scratch).
            if let Sampler::Bilinear(table) = sampler {
                bilinear_max_pool_table_row_i8(src, c, zero_point, &table, ho, out_row)?;
                continue;
            }
            match sampler.pool_row(geom, ho, out_w, scratch)? {
                PoolTaps::Plain(idx) => max_pool_row_i8(src, c, idx, taps, out_row)?,
                PoolTaps::Bilinear(_) => return Err(Error::BadGraph),
            }
        }
        Ok(())
    }
}
