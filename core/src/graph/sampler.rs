//! How a conv or max-pool finds its input samples: the geometry word, plain
//! (zero-padded) windows or the sphere's nearest / bilinear tables, and the
//! rows of its output, shared by the float and int8 convs and pools.

use super::operands::Operands;
use super::record::{flag, word, OpRecord, NONE};
use crate::error::{Error, Result};
use crate::format::DType;
use crate::kernels::bytes::cast_mut;
use crate::kernels::gather::plain_row_indices;
use crate::kernels::rows::nonzero;
use crate::sphere::{BilinearTable, BilinearTap, NearestTable, SphereGeom};

/// How a conv or pool finds its input samples.
#[derive(Clone, Copy, Debug)]
pub(super) enum Sampler<'a> {
    /// A k x k window over the input padded with `pad` pixels.
    Plain { pad: usize },
    /// The sphere's nearest-pixel table (convs).
    Nearest(NearestTable<'a>),
    /// The sphere's bilinear table (pools).
    Bilinear(BilinearTable<'a>),
}

/// The geometry of a conv or pool record (`h`, `w` from dims 0 and 1; `k`
/// and `stride` from the geometry word), `k` odd.
pub(super) fn geometry(r: &OpRecord) -> Result<SphereGeom> {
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

/// The taps per output pixel (`k * k`) and the output width of a conv or
/// pool record, as its scratch size needs them (checked less than
/// [`geometry`]: the host-side planner calls this on records not yet
/// validated).
pub(super) fn taps_and_out_w(r: &OpRecord) -> Result<(usize, usize)> {
    let words = &r.0;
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
}

impl<'a> Sampler<'a> {
    /// The sampler of conv or pool record `r` over `geom`: plain, or the
    /// spherical tables of sections `s2` (rows) and `s3` (a conv's
    /// exceptions; `nearest`), checked against `geom`.
    #[inline(always)]
    pub(super) fn decode(
        g: &Operands<'a>,
        r: &OpRecord,
        geom: SphereGeom,
        nearest: bool,
    ) -> Result<Self> {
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
        let rows = g.typed::<u32>(r.0[word::S2], DType::U32)?;
        if nearest {
            let exceptions = g.typed::<u16>(r.0[word::S3], DType::U16)?;
            Ok(Sampler::Nearest(NearestTable::new(geom, rows, exceptions)?))
        } else {
            if r.0[word::S3] != NONE {
                return Err(Error::BadGraph);
            }
            Ok(Sampler::Bilinear(BilinearTable::new(geom, rows)?))
        }
    }
}

impl Sampler<'_> {
    /// Output height and width of a conv or pool over `geom`.
    pub(super) fn out_size(&self, geom: SphereGeom) -> Result<(usize, usize)> {
        match *self {
            Sampler::Plain { pad } => plain_out(geom, pad),
            _ => Ok((geom.out_h(), geom.out_w())),
        }
    }

    /// The input pixel of every tap of output row `ho` of a conv
    /// (`idx[t * out_w + wo]`). On Cortex-M its own function, with the
    /// nearest-table walk inlined: inlined into the conv's row loop, the
    /// walk is left out of line and spills a register on the stem.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    #[cfg_attr(not(target_arch = "x86_64"), inline(never))]
    pub(super) fn conv_row(
        &self,
        geom: SphereGeom,
        ho: usize,
        out_w: usize,
        idx: &mut [u32],
    ) -> Result<()> {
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
    /// compiled apart from [`super::run_op`]'s per-CPU code (closures do not
    /// inherit `target_feature`), which cost the int8 bilinear pool 5x on
    /// x86-64.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn pool_row<'s>(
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
pub(super) enum PoolTaps<'s> {
    /// The input pixel of every tap (`idx[t * out_w + wo]`).
    Plain(&'s [u32]),
    /// The bilinear samples of every tap, in the same order.
    Bilinear(&'s [BilinearTap]),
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

/// Pixels per output row of an `[out_h][out_w][c]` output of `dst_len`
/// elements, and the row's width `out_w * c` (non-zero), or `BadGraph`.
pub(super) fn output_rows(
    dst_len: usize,
    c: usize,
    out_h: usize,
) -> Result<(usize, core::num::NonZeroUsize)> {
    let out_w = dst_len
        .checked_div(c)
        .and_then(|v| v.checked_div(out_h))
        .ok_or(Error::BadGraph)?;
    let width = out_w.checked_mul(c).ok_or(Error::BadGraph)?;
    Ok((out_w, nonzero(width, Error::BadGraph)?))
}
