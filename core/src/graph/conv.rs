//! Convolution (CONV, CONV_I8): spherical nearest gather or zero-padded
//! im2col of each output row, then a GEMM with the bias (and residual) and
//! the activation fused.

use super::dataflow::{Flow, Shape, Tensor};
use super::operands::{
    add, align_up, f32_bytes, prod, regions, with_weights, Operands, Regions, Weights,
};
use super::qparams::Params;
use super::record::{flag, word, OpRecord, NONE};
use super::sampler::output_rows;
use super::sampler::{geometry, taps_and_out_w, Sampler};
use crate::arena::{carve, Region};
use crate::error::{Error, Result};
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::gather::{gather_int8_patches, gather_patches};
use crate::kernels::gemm::{gemm, Act};
use crate::kernels::isa::Kernels;
use crate::kernels::qgemm::{gemm_i8, FusedGemm, FusedScratch};
use crate::kernels::requant::{OutputStage, Requant, Residual};
use crate::kernels::rows::rows_mut;
use crate::sphere::SphereGeom;

/// The arena regions of a convolution: its input and output, the scratch
/// of one output row (tap indices, then patches) and the residual input.
#[derive(Clone, Copy, Debug)]
struct ConvRegions {
    src: Region,
    dst: Region,
    idx: Region,
    patch: Region,
    residual: Option<Region>,
}

impl ConvRegions {
    /// What a convolution from `[geom.h][geom.w][cin]` to `[out][cout]`
    /// reads and writes, with `tensor` making its tensors (f32 or int8).
    fn flow(
        &self,
        tensor: fn(Region, Shape) -> Tensor,
        geom: SphereGeom,
        sampler: &Sampler<'_>,
        (cin, cout): (usize, usize),
    ) -> Result<Flow> {
        let (oh, ow) = sampler.out_size(geom)?;
        let output = Shape::Image(oh, ow, cout);
        Ok(Flow {
            input: tensor(self.src, Shape::Image(geom.h, geom.w, cin)),
            extra: self.residual.map(|r| tensor(r, output)),
            output: tensor(self.dst, output),
            ends_input: false,
        })
    }

    /// The regions of convolution record `r` from `[h][w][cin]` to `[oh][ow]
    /// [cout]` values of `elem` bytes; its scratch of `scratch_bytes` starts
    /// with the `u32` tap indices of an output row (aligned).
    fn decode(
        g: &Operands<'_>,
        r: &OpRecord,
        geom: SphereGeom,
        (oh, ow): (usize, usize),
        (cin, cout): (usize, usize),
        elem: usize,
        scratch_bytes: usize,
    ) -> Result<Self> {
        let [_, flags, src, dst, scratch, aux, ..] = r.0;
        let idx_bytes = align_up(prod(&[geom.taps(), ow, 4])?)?;
        let scratch = g.region(scratch, scratch_bytes)?;
        let patch_bytes = scratch.1.checked_sub(idx_bytes).ok_or(Error::BadGraph)?;
        let residual = if flags & flag::RESIDUAL != 0 {
            Some(g.region(aux, prod(&[oh, ow, cout, elem])?)?)
        } else if aux != NONE {
            return Err(Error::BadGraph);
        } else {
            None
        };
        Ok(ConvRegions {
            src: g.region(src, prod(&[geom.h, geom.w, cin, elem])?)?,
            dst: g.region(dst, prod(&[oh, ow, cout, elem])?)?,
            idx: (scratch.0, idx_bytes),
            patch: (scratch.0 + idx_bytes, patch_bytes),
            residual,
        })
    }

    /// The arena regions the op touches.
    fn regions(&self) -> Result<Regions> {
        let ConvRegions {
            src,
            dst,
            idx,
            patch,
            residual,
        } = *self;
        match residual {
            Some(r) => regions(&[src, dst, idx, patch, r]),
            None => regions(&[src, dst, idx, patch]),
        }
    }

    /// `[src, dst, idx, patch, residual]` carved from `arena` (the residual
    /// empty without one).
    fn carve<'x>(&self, arena: &'x mut [u8]) -> Result<[&'x mut [u8]; 5]> {
        let ConvRegions {
            src,
            dst,
            idx,
            patch,
            residual,
        } = *self;
        let res = residual.unwrap_or((patch.0 + patch.1, 0));
        carve(arena, [src, dst, idx, patch, res])
    }
}

/// A decoded CONV: f32 `[h][w][cin]` to f32 `[oh][ow][cout]`.
#[derive(Clone, Copy, Debug)]
pub(super) struct Conv<'a> {
    regions: ConvRegions,
    geom: SphereGeom,
    cin: usize,
    cout: usize,
    sampler: Sampler<'a>,
    weight: Weights<'a>,
    bias: &'a [f32],
    act: Act,
}

/// A decoded CONV_I8: int8 `[h][w][cin]` to int8 `[oh][ow][cout]`.
#[derive(Clone, Copy, Debug)]
pub(super) struct ConvI8<'a> {
    regions: ConvRegions,
    geom: SphereGeom,
    cin: usize,
    cout: usize,
    sampler: Sampler<'a>,
    fill: Option<&'a [i8]>,
    weight: &'a [i8],
    bias: &'a [i32],
    params: Params<'a>,
}

/// Scratch bytes of a CONV: the tap indices of one output row (aligned),
/// then its f32 patches.
pub(super) fn scratch_bytes(r: &OpRecord) -> Result<usize> {
    let (taps, out_w) = taps_and_out_w(r)?;
    add(
        align_up(f32_bytes(prod(&[taps, out_w])?)?)?,
        f32_bytes(prod(&[out_w, taps, r.dim(2)?])?)?,
    )
}

/// Scratch bytes of a CONV_I8: the tap indices of one output row
/// (aligned), then its int8 patches.
pub(super) fn scratch_bytes_i8(r: &OpRecord) -> Result<usize> {
    let (taps, out_w) = taps_and_out_w(r)?;
    add(
        align_up(prod(&[taps, out_w, 4])?)?,
        prod(&[out_w, taps, r.dim(2)?])?,
    )
}

impl<'a> Conv<'a> {
    /// Decodes CONV record `r` (activation `act`).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord, act: Act) -> Result<Self> {
        let geom = geometry(r)?;
        let (cin, cout) = (r.dim(2)?, r.dim(3)?);
        let sampler = Sampler::decode(g, r, geom, true)?;
        let out = sampler.out_size(geom)?;
        let taps = geom.taps();
        let regions = ConvRegions::decode(g, r, geom, out, (cin, cout), 4, scratch_bytes(r)?)?;
        if act == Act::Sigmoid || r.0[word::FLAGS] & flag::NORMALIZE_INPUT != 0 {
            return Err(Error::BadGraph);
        }
        Ok(Conv {
            regions,
            geom,
            cin,
            cout,
            sampler,
            weight: g.weights(r.0[word::S0], prod(&[taps, cin, cout])?)?,
            bias: g.f32s(r.0[word::S1], cout)?,
            act,
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.regions.src, self.regions.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let channels = (self.cin, self.cout);
        self.regions
            .flow(Tensor::f32, self.geom, &self.sampler, channels)
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        self.regions.regions()
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let Conv {
            regions,
            geom,
            cin,
            cout,
            sampler,
            weight,
            bias,
            act,
        } = self;
        let residual = regions.residual;
        let [src, dst, idx, patch, res] = regions.carve(arena)?;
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
}

impl<'a> ConvI8<'a> {
    /// Decodes CONV_I8 record `r` (activation `act`).
    #[inline(always)]
    pub(super) fn decode(g: &Operands<'a>, r: &OpRecord, act: Act) -> Result<Self> {
        let flags = r.0[word::FLAGS];
        let geom = geometry(r)?;
        let (cin, cout) = (r.dim(2)?, r.dim(3)?);
        // A plain conv may name a per-channel padding fill in word 13.
        let (fill, table_words) = if flags & flag::SPHERICAL == 0 && r.0[word::S2] != NONE {
            let mut rec = *r;
            rec.0[word::S2] = NONE;
            (Some(g.i8s(r.0[word::S2], cin)?), rec)
        } else {
            (None, *r)
        };
        let sampler = Sampler::decode(g, &table_words, geom, true)?;
        let out = sampler.out_size(geom)?;
        let taps = geom.taps();
        let regions = ConvRegions::decode(g, r, geom, out, (cin, cout), 1, scratch_bytes_i8(r)?)?;
        if act == Act::Sigmoid {
            return Err(Error::BadGraph);
        }
        Ok(ConvI8 {
            regions,
            geom,
            cin,
            cout,
            sampler,
            fill,
            weight: g.i8s(r.0[word::S0], prod(&[taps, cin, cout])?)?,
            bias: g.i32s(r.0[word::S1], cout)?,
            params: {
                let p = g.params(r.0[word::QPARAMS], cout)?;
                p.check_int8_output(regions.residual.is_some())?;
                p
            },
        })
    }

    /// The main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        (self.regions.src, self.regions.dst)
    }

    /// What the op reads and writes.
    pub(super) fn flow(&self) -> Result<Flow> {
        let channels = (self.cin, self.cout);
        self.regions
            .flow(Tensor::i8, self.geom, &self.sampler, channels)
    }

    /// The arena regions the op touches.
    pub(super) fn regions(&self) -> Result<Regions> {
        self.regions.regions()
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        let ConvI8 {
            regions,
            geom,
            cin,
            cout,
            weight,
            bias,
            params,
            ..
        } = self;
        let residual = regions.residual;
        let [src, dst, idx, patch, res] = regions.carve(arena)?;
        let (src, dst): (&[i8], &mut [i8]) = (cast(src)?, cast_mut(dst)?);
        let (idx, patch): (&mut [u32], &mut [i8]) = (cast_mut(idx)?, cast_mut(patch)?);
        let res: &[i8] = cast(res)?;
        let k = geom.taps() * cin;
        let (min, max) = params.clamp()?;
        let stage = OutputStage {
            bias,
            requant: params.channels,
            zero_point: params.zp(1)?,
            min,
            max,
        };
        let mut rows = Rows {
            conv: &self,
            src,
            idx,
            patch,
        };
        if residual.is_none() {
            if rows.run_fused(k, &stage, &mut *dst)? {
                return Ok(());
            }
            return rows.each(dst, &mut |_, m, patch, out_row| {
                gemm_i8(kernels, m, k, cout, patch, weight, &stage, None, out_row)
            });
        }
        let res_requant = Requant {
            multiplier: params.head[5],
            shift: params.head[6],
        };
        let zero_point = params.zp(4)?;
        rows.each(dst, &mut |ho, m, patch, out_row| {
            let residual = Residual {
                values: res
                    .get(ho * m * cout..(ho + 1) * m * cout)
                    .ok_or(Error::BadGraph)?,
                zero_point,
                requant: res_requant,
            };
            gemm_i8(
                kernels,
                m,
                k,
                cout,
                patch,
                weight,
                &stage,
                Some(residual),
                out_row,
            )
        })
    }
}

/// The GEMM of one output row: `(ho, m, patches, row)`, `m` the output
/// width.
type RowGemm<'g> = dyn FnMut(usize, usize, &[i8], &mut [i8]) -> Result<()> + 'g;

/// A CONV_I8's input and scratch, carved from the arena: its output rows,
/// each gathered, then a GEMM.
struct Rows<'c, 'a, 'r> {
    /// The op.
    conv: &'c ConvI8<'a>,
    /// `[h][w][cin]` input.
    src: &'r [i8],
    /// The tap indices of one output row.
    idx: &'r mut [u32],
    /// The patches of one output row.
    patch: &'r mut [i8],
}

impl Rows<'_, '_, '_> {
    /// For each output row `ho` of `dst`: its tap indices, its `[m][taps
    /// cin]` patches (spherical nearest or zero-padded im2col), then `gemm(ho,
    /// m, patches, row)`, `m` the output width. One copy of the loop for
    /// every kind of GEMM (on Cortex-M its own function: a copy per caller
    /// makes LLVM outline the index walk, slower on the stem).
    #[cfg_attr(not(target_arch = "x86_64"), inline(never))]
    fn each(&mut self, dst: &mut [i8], gemm: &mut RowGemm<'_>) -> Result<()> {
        let ConvI8 {
            geom,
            cin,
            cout,
            sampler,
            fill: channel_fill,
            params,
            ..
        } = *self.conv;
        let taps = geom.taps();
        let (out_w, row_width) = output_rows(dst.len(), cout, sampler.out_size(geom)?.0)?;
        let idx = self.idx.get_mut(..taps * out_w).ok_or(Error::BadGraph)?;
        let fill = params.zp(0)? as i8;
        for (ho, out_row) in rows_mut(dst, row_width).enumerate() {
            sampler.conv_row(geom, ho, out_w, idx)?;
            gather_int8_patches(self.src, cin, idx, taps, channel_fill, fill, self.patch)?;
            gemm(ho, out_w, self.patch, out_row)?;
        }
        Ok(())
    }

    /// [`Rows::each`] through a [`FusedGemm`] (its stage's constants worked
    /// out once for every row), if the fused kernel covers the GEMM of
    /// depth `k` and `stage`; `Ok(false)`, with `dst` untouched, otherwise.
    /// Its own function, so that only the fused path holds the scratch on
    /// the stack.
    #[cfg_attr(panoloc_arm_dsp, inline(never))]
    #[cfg_attr(not(panoloc_arm_dsp), inline(always))]
    fn run_fused(&mut self, k: usize, stage: &OutputStage<'_>, dst: &mut [i8]) -> Result<bool> {
        let mut scratch = FusedScratch::new();
        let (cout, weight) = (self.conv.cout, self.conv.weight);
        let Some(fused) = FusedGemm::new(k, cout, weight, stage, &mut scratch) else {
            return Ok(false);
        };
        self.each(dst, &mut |_, m, patch, out_row| {
            fused.run(m, patch, out_row)
        })?;
        Ok(true)
    }
}
