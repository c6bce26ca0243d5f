//! NetVLAD aggregation (NETVLAD, NETVLAD_I8): soft assignment of every
//! local feature to K clusters and the normalised sum of its residuals,
//! over f32 features or int8 ones (with the gates of a SQUEEZE_EXCITE_I8).

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{f32_bytes, prod, regions, Operands, Regions};
use super::record::{flag, word, OpRecord, NONE};
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::isa::Kernels;
use crate::kernels::vlad::int8::{
    netvlad_i8, netvlad_i8_scratch_bytes, ChannelAffine, VladI8Weights, VLAD_MAX_POINTS,
};
use crate::kernels::vlad::{netvlad, VladWeights};

/// A decoded NETVLAD: f32 features `[n][c]` to f32 `[k][c]`
/// ([`netvlad`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct NetVlad<'a> {
    src: Region,
    dst: Region,
    scratch: Region,
    n: usize,
    c: usize,
    k: usize,
    normalize: bool,
    weights: VladWeights<'a>,
}

/// A decoded NETVLAD_I8: int8 features `[n][c]` (optionally gated) to f32
/// `[k][c]` ([`netvlad_i8`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct NetVladI8<'a> {
    src: Region,
    dst: Region,
    scratch: Region,
    gates: Option<Region>,
    n: usize,
    c: usize,
    k: usize,
    features: &'a [ChannelAffine],
    weights: VladI8Weights<'a>,
}

/// Scratch bytes of a NETVLAD: `2n + 1` rows of `k` f32.
pub(super) fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    f32_bytes(prod(&[2 * r.dim(0)? + 1, r.dim(2)?])?)
}

/// Scratch bytes of a NETVLAD_I8.
pub(super) fn scratch_bytes_i8(r: &OpRecord) -> Result<usize> {
    netvlad_i8_scratch_bytes(r.dim(0)?, r.dim(1)?, r.dim(2)?).ok_or(Error::BadGraph)
}

impl<'a> NetVlad<'a> {
    /// Decodes NETVLAD record `r`.
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, flags, src, dst, scratch, ..] = r.0;
        let (n, c, k) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
        Ok(NetVlad {
            src: g.region(src, f32_bytes(prod(&[n, c])?)?)?,
            dst: g.region(dst, f32_bytes(prod(&[k, c])?)?)?,
            scratch: g.region(scratch, scratch_bytes(r)?)?,
            n,
            c,
            k,
            normalize: flags & flag::NORMALIZE_INPUT != 0,
            weights: VladWeights {
                assign: g.f32s(r.0[word::S0], prod(&[c, k])?)?,
                assign_bias: g.opt_f32s(r.0[word::S1], k)?,
                centroids: g.f32s(r.0[word::S2], prod(&[k, c])?)?,
            },
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        Ok(Flow {
            ends_input: self.normalize,
            ..Flow::new(
                Tensor::f32(self.src, Shape::Matrix(self.n, self.c)),
                Tensor::f32(self.dst, Shape::Matrix(self.k, self.c)),
            )
        })
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        regions(&[self.src, self.dst, self.scratch])
    }

    /// Runs the op on `arena` (it normalises its input rows in place).
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let NetVlad {
            src,
            dst,
            scratch,
            n,
            c,
            k,
            normalize,
            weights,
        } = self;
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
}

impl<'a> NetVladI8<'a> {
    /// Decodes NETVLAD_I8 record `r` (no flags, `n <= VLAD_MAX_POINTS`; the
    /// extra input, if any, is the gates `[c]`).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord) -> Result<Self> {
        let [_, flags, src, dst, scratch, aux, ..] = r.0;
        let (n, c, k) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
        if flags != 0 || n > VLAD_MAX_POINTS || r.0[word::S3] != NONE {
            return Err(Error::BadGraph);
        }
        let gates = if aux == NONE {
            None
        } else {
            Some(g.region(aux, prod(&[c, 4])?)?)
        };
        Ok(NetVladI8 {
            src: g.region(src, prod(&[n, c])?)?,
            dst: g.region(dst, prod(&[k, c, 4])?)?,
            scratch: g.region(scratch, scratch_bytes_i8(r)?)?,
            gates,
            n,
            c,
            k,
            features: g.affine(r.0[word::QPARAMS], c)?,
            weights: VladI8Weights {
                assign: g.f32s(r.0[word::S0], prod(&[k, c])?)?,
                assign_bias: g.opt_f32s(r.0[word::S1], k)?,
                centroids: g.f32s(r.0[word::S2], prod(&[k, c])?)?,
            },
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.src, self.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        Ok(Flow {
            extra: self.gates.map(|g| Tensor::f32(g, Shape::Matrix(1, self.c))),
            ..Flow::new(
                Tensor::i8(self.src, Shape::Matrix(self.n, self.c)),
                Tensor::f32(self.dst, Shape::Matrix(self.k, self.c)),
            )
        })
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        match self.gates {
            Some(gates) => regions(&[self.src, self.dst, self.scratch, gates]),
            None => regions(&[self.src, self.dst, self.scratch]),
        }
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let NetVladI8 {
            src,
            dst,
            scratch,
            gates,
            n,
            c,
            k,
            features,
            weights,
        } = self;
        let g = gates.unwrap_or((src.0 + src.1, 0));
        let [src, dst, scratch, g] = carve(arena, [src, dst, scratch, g])?;
        let gates: Option<&[f32]> = match gates {
            Some(_) => Some(cast(g)?),
            None => None,
        };
        netvlad_i8(
            kernels,
            cast(src)?,
            n,
            c,
            k,
            features,
            gates,
            weights,
            scratch,
            dst,
        )
    }
}
