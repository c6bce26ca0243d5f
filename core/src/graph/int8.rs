//! The int8 ops of the op list: decoding, validation and execution (the
//! records are documented in [`crate::graph`], section "Int8 ops").

use super::{
    align_up, carve, flag, opcode, output_rows, prod, word, Graph, PoolTaps, Region, Sampler, NONE,
};
use crate::error::{Error, Result};
use crate::format::DType;
use crate::kernels::bilinear_pool_i8::bilinear_max_pool_row_i8_flat;
use crate::kernels::bytes::{cast, cast_mut};
use crate::kernels::gather::gather_int8_patches;
use crate::kernels::gemm::Act;
use crate::kernels::isa::Kernels;
use crate::kernels::pool::max_pool_row_i8;
use crate::kernels::qgemm::{gemm_i8, gemm_i8_i32};
use crate::kernels::quantize::{dequantize, quantize};
use crate::kernels::requant::{OutputStage, Requant, Residual};
use crate::kernels::rows::{nonzero, rows, rows_mut};
use crate::kernels::vector::sigmoid;
use crate::kernels::vlad::int8::{
    netvlad_i8, netvlad_i8_scratch_bytes, squeeze_excite_gates_i8, squeeze_excite_i8_scratch_bytes,
    ChannelAffine, VladI8Weights, SE_MAX_ROWS, VLAD_MAX_POINTS,
};
use crate::sphere::{BilinearTap, SphereGeom};

/// Header words of an int8 parameter section.
pub const QPARAM_HEAD: usize = 8;

/// A decoded parameter section.
#[derive(Clone, Copy, Debug)]
pub(super) struct Params<'a> {
    head: [i32; QPARAM_HEAD],
    channels: &'a [Requant],
}

impl Params<'_> {
    fn zp(&self, i: usize) -> Result<i32> {
        let z = self.head[i];
        if (-128..=127).contains(&z) {
            Ok(z)
        } else {
            Err(Error::BadGraph)
        }
    }

    fn scale(&self, i: usize) -> Result<f32> {
        let s = f32::from_bits(self.head[i] as u32);
        if s.is_finite() && s > 0.0 {
            Ok(s)
        } else {
            Err(Error::BadGraph)
        }
    }

    fn clamp(&self) -> Result<(i8, i8)> {
        let (lo, hi) = (self.zp(2)?, self.zp(3)?);
        if lo > hi {
            return Err(Error::BadGraph);
        }
        Ok((lo as i8, hi as i8))
    }

    /// Checks at load what the int8 output stage checks when it runs: zero
    /// points, clamp bounds and every per-channel [`Requant`] (and, with a
    /// residual, its zero point and requantization).
    fn check_int8_output(&self, residual: bool) -> Result<()> {
        self.zp(0)?;
        self.zp(1)?;
        self.clamp()?;
        let residual_ok = !residual || {
            self.zp(4)?;
            Requant {
                multiplier: self.head[5],
                shift: self.head[6],
            }
            .is_valid()
        };
        if residual_ok && self.channels.iter().all(|r| r.is_valid()) {
            Ok(())
        } else {
            Err(Error::BadGraph)
        }
    }

    /// The per-channel dequantization scales of an f32 output.
    fn scales(&self) -> impl Iterator<Item = f32> + '_ {
        self.channels
            .iter()
            .map(|r| f32::from_bits(r.multiplier as u32))
    }
}

/// A decoded int8 op.
#[derive(Clone, Copy, Debug)]
#[cfg_attr(not(feature = "points"), allow(dead_code))]
pub(super) enum QOp<'a> {
    Conv {
        src: Region,
        dst: Region,
        idx: Region,
        patch: Region,
        residual: Option<Region>,
        geom: SphereGeom,
        cin: usize,
        cout: usize,
        sampler: Sampler<'a>,
        fill: Option<&'a [i8]>,
        weight: &'a [i8],
        bias: &'a [i32],
        params: Params<'a>,
    },
    MaxPool {
        src: Region,
        dst: Region,
        scratch: Region,
        geom: SphereGeom,
        c: usize,
        sampler: Sampler<'a>,
        zero_point: i32,
    },
    Dense {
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
    },
    MaxRows {
        src: Region,
        dst: Region,
        c: usize,
    },
    Quantize {
        src: Region,
        dst: Region,
        scale: f32,
        zero_point: i32,
    },
    Dequantize {
        src: Region,
        dst: Region,
        scale: f32,
        zero_point: i32,
    },
    Gating {
        src: Region,
        dst: Region,
        yq: Region,
        acc: Region,
        d: usize,
        weight: &'a [i8],
        bias: &'a [i32],
        params: Params<'a>,
    },
    SqueezeExcite {
        src: Region,
        dst: Region,
        scratch: Region,
        rows: usize,
        c: usize,
        hidden: usize,
        fc1: &'a [f32],
        fc2: &'a [f32],
        features: &'a [ChannelAffine],
    },
    NetVlad {
        src: Region,
        dst: Region,
        scratch: Region,
        gates: Option<Region>,
        n: usize,
        c: usize,
        k: usize,
        features: &'a [ChannelAffine],
        weights: VladI8Weights<'a>,
    },
}

/// Scratch bytes of an int8 op (see [`super::scratch_bytes`]).
pub(super) fn scratch_bytes(
    r: &super::OpRecord,
    taps_out_w: impl Fn() -> Result<(usize, usize)>,
) -> Result<usize> {
    match r.0[word::OPCODE] {
        opcode::CONV_I8 => {
            let (taps, out_w) = taps_out_w()?;
            Ok(align_up(prod(&[taps, out_w, 4])?) + prod(&[out_w, taps, r.dim(2)?])?)
        }
        opcode::MAX_POOL_I8 => {
            let (taps, out_w) = taps_out_w()?;
            let per_tap = if r.0[word::FLAGS] & flag::SPHERICAL != 0 {
                core::mem::size_of::<BilinearTap>()
            } else {
                4
            };
            prod(&[taps, out_w, per_tap])
        }
        opcode::GATING_I8 => Ok(align_up(r.dim(0)?) + prod(&[r.dim(0)?, 4])?),
        opcode::SQUEEZE_EXCITE_I8 => {
            squeeze_excite_i8_scratch_bytes(r.dim(1)?, r.dim(2)?).ok_or(Error::BadGraph)
        }
        opcode::NETVLAD_I8 => {
            netvlad_i8_scratch_bytes(r.dim(0)?, r.dim(1)?, r.dim(2)?).ok_or(Error::BadGraph)
        }
        opcode::DENSE_I8 | opcode::MAX_ROWS_I8 | opcode::QUANTIZE | opcode::DEQUANTIZE => Ok(0),
        _ => Err(Error::BadGraph),
    }
}

impl<'a> Graph<'a> {
    fn params(&self, index: u32, channels: usize) -> Result<Params<'a>> {
        let words = self.typed::<i32>(index, DType::I32)?;
        if words.len() != QPARAM_HEAD + 2 * channels {
            return Err(Error::BadGraph);
        }
        let (head, rest) = words.split_at_checked(QPARAM_HEAD).ok_or(Error::BadGraph)?;
        let mut h = [0i32; QPARAM_HEAD];
        h.copy_from_slice(head);
        // SAFETY-free: re-view the remaining words as (multiplier, shift) pairs.
        let s = self.section(index)?;
        let channels: &[Requant] = cast(s.bytes.get(QPARAM_HEAD * 4..).ok_or(Error::BadGraph)?)?;
        if channels.len() != rest.len() / 2 {
            return Err(Error::BadGraph);
        }
        Ok(Params { head: h, channels })
    }

    /// The `c` feature channels of a parameter section (header words
    /// ignored), each [`ChannelAffine::is_valid`].
    fn affine(&self, index: u32, c: usize) -> Result<&'a [ChannelAffine]> {
        let s = self.section(index)?;
        if s.dtype != DType::I32
            || Some(s.elems) != c.checked_mul(2).and_then(|e| e.checked_add(QPARAM_HEAD))
        {
            return Err(Error::BadGraph);
        }
        let features: &[ChannelAffine] =
            cast(s.bytes.get(QPARAM_HEAD * 4..).ok_or(Error::BadGraph)?)?;
        if features.len() != c || !features.iter().all(|f| f.is_valid()) {
            return Err(Error::BadGraph);
        }
        Ok(features)
    }

    fn i8s(&self, index: u32, elems: usize) -> Result<&'a [i8]> {
        let w = self.typed::<i8>(index, DType::I8)?;
        if w.len() != elems {
            return Err(Error::BadGraph);
        }
        Ok(w)
    }

    fn i32s(&self, index: u32, elems: usize) -> Result<&'a [i32]> {
        let w = self.typed::<i32>(index, DType::I32)?;
        if w.len() != elems {
            return Err(Error::BadGraph);
        }
        Ok(w)
    }

    /// Decodes the int8 op of record `r`.
    pub(super) fn int8_op(&self, r: &super::OpRecord, act: Act) -> Result<QOp<'a>> {
        let [code, flags, src, dst, scratch, aux, ..] = r.0;
        let op = match code {
            opcode::CONV_I8 => {
                let geom = self.geom(r)?;
                let (cin, cout) = (r.dim(2)?, r.dim(3)?);
                // A plain conv may name a per-channel padding fill in word 13.
                let (fill, table_words) = if flags & flag::SPHERICAL == 0 && r.0[word::S2] != NONE {
                    let mut rec = *r;
                    rec.0[word::S2] = NONE;
                    (Some(self.i8s(r.0[word::S2], cin)?), rec)
                } else {
                    (None, *r)
                };
                let sampler = self.sampler(&table_words, geom, true)?;
                let (oh, ow) = sampler.out_size(geom)?;
                let taps = geom.taps();
                let idx_bytes = align_up(prod(&[taps, ow, 4])?);
                let scratch = self.region(scratch, super::scratch_bytes(r)?)?;
                let residual = if flags & flag::RESIDUAL != 0 {
                    Some(self.region(aux, prod(&[oh, ow, cout])?)?)
                } else if aux != NONE {
                    return Err(Error::BadGraph);
                } else {
                    None
                };
                if act == Act::Sigmoid {
                    return Err(Error::BadGraph);
                }
                QOp::Conv {
                    src: self.region(src, prod(&[geom.h, geom.w, cin])?)?,
                    dst: self.region(dst, prod(&[oh, ow, cout])?)?,
                    idx: (scratch.0, idx_bytes),
                    patch: (scratch.0 + idx_bytes, scratch.1 - idx_bytes),
                    residual,
                    geom,
                    cin,
                    cout,
                    sampler,
                    fill,
                    weight: self.i8s(r.0[word::S0], prod(&[taps, cin, cout])?)?,
                    bias: self.i32s(r.0[word::S1], cout)?,
                    params: {
                        let p = self.params(r.0[word::QPARAMS], cout)?;
                        p.check_int8_output(residual.is_some())?;
                        p
                    },
                }
            }
            opcode::MAX_POOL_I8 => {
                let geom = self.geom(r)?;
                let c = r.dim(2)?;
                let sampler = self.sampler(r, geom, false)?;
                let (oh, ow) = sampler.out_size(geom)?;
                if flags & !flag::SPHERICAL != 0 || aux != NONE {
                    return Err(Error::BadGraph);
                }
                QOp::MaxPool {
                    src: self.region(src, prod(&[geom.h, geom.w, c])?)?,
                    dst: self.region(dst, prod(&[oh, ow, c])?)?,
                    scratch: self.region(scratch, super::scratch_bytes(r)?)?,
                    geom,
                    c,
                    sampler,
                    zero_point: self.params(r.0[word::QPARAMS], 0)?.zp(0)?,
                }
            }
            opcode::DENSE_I8 => {
                let (rows, inp, out) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
                let f32_out = flags & flag::OUTPUT_F32 != 0;
                let params = self.params(r.0[word::QPARAMS], out)?;
                params.zp(0)?;
                if !f32_out {
                    params.check_int8_output(false)?;
                }
                if !f32_out && act == Act::Sigmoid {
                    return Err(Error::BadGraph);
                }
                let out_bytes = prod(&[rows, out, if f32_out { 4 } else { 1 }])?;
                QOp::Dense {
                    src: self.region(src, prod(&[rows, inp])?)?,
                    dst: self.region(dst, out_bytes)?,
                    rows,
                    inp,
                    out,
                    weight: self.i8s(r.0[word::S0], prod(&[inp, out])?)?,
                    bias: self.i32s(r.0[word::S1], out)?,
                    params,
                    f32_out,
                    act,
                }
            }
            opcode::MAX_ROWS_I8 => {
                let (rows, c) = (r.dim(0)?, r.dim(1)?);
                QOp::MaxRows {
                    src: self.region(src, prod(&[rows, c])?)?,
                    dst: self.region(dst, c)?,
                    c,
                }
            }
            opcode::QUANTIZE | opcode::DEQUANTIZE => {
                let len = r.dim(0)?;
                let p = self.params(r.0[word::QPARAMS], 0)?;
                let (scale, zero_point) = (p.scale(1)?, p.zp(0)?);
                let (f, q) = (prod(&[len, 4])?, len);
                if code == opcode::QUANTIZE {
                    QOp::Quantize {
                        src: self.region(src, f)?,
                        dst: self.region(dst, q)?,
                        scale,
                        zero_point,
                    }
                } else {
                    QOp::Dequantize {
                        src: self.region(src, q)?,
                        dst: self.region(dst, f)?,
                        scale,
                        zero_point,
                    }
                }
            }
            opcode::GATING_I8 => {
                let d = r.dim(0)?;
                let params = self.params(r.0[word::QPARAMS], d)?;
                params.zp(0)?;
                params.scale(1)?;
                let scratch = self.region(scratch, super::scratch_bytes(r)?)?;
                QOp::Gating {
                    src: self.region(src, prod(&[d, 4])?)?,
                    dst: self.region(dst, prod(&[d, 4])?)?,
                    yq: (scratch.0, align_up(d)),
                    acc: (scratch.0 + align_up(d), d * 4),
                    d,
                    weight: self.i8s(r.0[word::S0], prod(&[d, d])?)?,
                    bias: self.i32s(r.0[word::S1], d)?,
                    params,
                }
            }
            opcode::SQUEEZE_EXCITE_I8 => {
                let (rows, c, hidden) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
                if flags != 0
                    || aux != NONE
                    || rows > SE_MAX_ROWS
                    || r.0[word::S2] != NONE
                    || r.0[word::S3] != NONE
                {
                    return Err(Error::BadGraph);
                }
                QOp::SqueezeExcite {
                    src: self.region(src, prod(&[rows, c])?)?,
                    dst: self.region(dst, prod(&[c, 4])?)?,
                    scratch: self.region(scratch, super::scratch_bytes(r)?)?,
                    rows,
                    c,
                    hidden,
                    fc1: self.f32s(r.0[word::S0], prod(&[c, hidden])?)?,
                    fc2: self.f32s(r.0[word::S1], prod(&[hidden, c])?)?,
                    features: self.affine(r.0[word::QPARAMS], c)?,
                }
            }
            opcode::NETVLAD_I8 => {
                let (n, c, k) = (r.dim(0)?, r.dim(1)?, r.dim(2)?);
                if flags != 0 || n > VLAD_MAX_POINTS || r.0[word::S3] != NONE {
                    return Err(Error::BadGraph);
                }
                let gates = if aux == NONE {
                    None
                } else {
                    Some(self.region(aux, prod(&[c, 4])?)?)
                };
                QOp::NetVlad {
                    src: self.region(src, prod(&[n, c])?)?,
                    dst: self.region(dst, prod(&[k, c, 4])?)?,
                    scratch: self.region(scratch, super::scratch_bytes(r)?)?,
                    gates,
                    n,
                    c,
                    k,
                    features: self.affine(r.0[word::QPARAMS], c)?,
                    weights: VladI8Weights {
                        assign: self.f32s(r.0[word::S0], prod(&[k, c])?)?,
                        assign_bias: self.opt_f32s(r.0[word::S1], k)?,
                        centroids: self.f32s(r.0[word::S2], prod(&[k, c])?)?,
                    },
                }
            }
            _ => return Err(Error::BadGraph),
        };
        Ok(op)
    }
}

impl QOp<'_> {
    /// The regions of the op's main input and output.
    pub(super) fn io(&self) -> (Region, Region) {
        match *self {
            QOp::Conv { src, dst, .. }
            | QOp::MaxPool { src, dst, .. }
            | QOp::Dense { src, dst, .. }
            | QOp::MaxRows { src, dst, .. }
            | QOp::Quantize { src, dst, .. }
            | QOp::Dequantize { src, dst, .. }
            | QOp::Gating { src, dst, .. }
            | QOp::SqueezeExcite { src, dst, .. }
            | QOp::NetVlad { src, dst, .. } => (src, dst),
        }
    }

    /// The arena regions the op touches (they must be disjoint).
    pub(super) fn regions(&self) -> heapless::Vec<Region, 5> {
        let mut v = heapless::Vec::new();
        let list: &[Region] = match *self {
            QOp::Conv {
                src,
                dst,
                idx,
                patch,
                residual,
                ..
            } => match residual {
                Some(r) => &[src, dst, idx, patch, r],
                None => &[src, dst, idx, patch],
            },
            QOp::MaxPool {
                src, dst, scratch, ..
            }
            | QOp::SqueezeExcite {
                src, dst, scratch, ..
            } => &[src, dst, scratch],
            QOp::NetVlad {
                src,
                dst,
                scratch,
                gates,
                ..
            } => match gates {
                Some(g) => &[src, dst, scratch, g],
                None => &[src, dst, scratch],
            },
            QOp::Gating {
                src, dst, yq, acc, ..
            } => &[src, dst, yq, acc],
            QOp::Dense { src, dst, .. }
            | QOp::MaxRows { src, dst, .. }
            | QOp::Quantize { src, dst, .. }
            | QOp::Dequantize { src, dst, .. } => &[src, dst],
        };
        for &r in list {
            let _ = v.push(r);
        }
        v
    }

    /// Runs the op on `arena`.
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub(super) fn run(self, kernels: Kernels, arena: &mut [u8]) -> Result<()> {
        match self {
            QOp::Conv {
                src,
                dst,
                idx,
                patch,
                residual,
                geom,
                cin,
                cout,
                sampler,
                fill: channel_fill,
                weight,
                bias,
                params,
            } => {
                let res_region = residual.unwrap_or((patch.0 + patch.1, 0));
                let [src, dst, idx, patch, res] = carve(arena, [src, dst, idx, patch, res_region])?;
                let (src, dst): (&[i8], &mut [i8]) = (cast(src)?, cast_mut(dst)?);
                let (idx, patch): (&mut [u32], &mut [i8]) = (cast_mut(idx)?, cast_mut(patch)?);
                let res: &[i8] = cast(res)?;
                let taps = geom.taps();
                let (out_w, row_width) = output_rows(dst.len(), cout, sampler.out_size(geom)?.0)?;
                let idx = idx.get_mut(..taps * out_w).ok_or(Error::BadGraph)?;
                let (min, max) = params.clamp()?;
                let stage = OutputStage {
                    bias,
                    requant: params.channels,
                    zero_point: params.zp(1)?,
                    min,
                    max,
                };
                let fill = params.zp(0)? as i8;
                let res_requant = Requant {
                    multiplier: params.head[5],
                    shift: params.head[6],
                };
                for (ho, out_row) in rows_mut(dst, row_width).enumerate() {
                    sampler.conv_row(geom, ho, out_w, idx)?;
                    gather_int8_patches(src, cin, idx, taps, channel_fill, fill, patch)?;
                    let residual = match residual {
                        Some(_) => Some(Residual {
                            values: res
                                .get(ho * out_w * cout..(ho + 1) * out_w * cout)
                                .ok_or(Error::BadGraph)?,
                            zero_point: params.zp(4)?,
                            requant: res_requant,
                        }),
                        None => None,
                    };
                    gemm_i8(
                        kernels,
                        out_w,
                        taps * cin,
                        cout,
                        patch,
                        weight,
                        &stage,
                        residual,
                        out_row,
                    )?;
                }
                Ok(())
            }
            QOp::MaxPool {
                src,
                dst,
                scratch,
                geom,
                c,
                sampler,
                zero_point,
            } => {
                let [src, dst, scratch] = carve(arena, [src, dst, scratch])?;
                let (src, dst): (&[i8], &mut [i8]) = (cast(src)?, cast_mut(dst)?);
                let taps = geom.taps();
                let (out_w, row_width) = output_rows(dst.len(), c, sampler.out_size(geom)?.0)?;
                for (ho, out_row) in rows_mut(dst, row_width).enumerate() {
                    match sampler.pool_row(geom, ho, out_w, scratch)? {
                        PoolTaps::Plain(idx) => max_pool_row_i8(src, c, idx, taps, out_row)?,
                        PoolTaps::Bilinear(samples) => bilinear_max_pool_row_i8_flat(
                            src, c, zero_point, samples, taps, out_row,
                        )?,
                    }
                }
                Ok(())
            }
            QOp::Dense {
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
            } => {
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
            #[cfg(feature = "points")]
            QOp::MaxRows { src, dst, c } => {
                let [src, dst] = carve(arena, [src, dst])?;
                let (src, dst): (&[i8], &mut [i8]) = (cast(src)?, cast_mut(dst)?);
                dst.fill(i8::MIN);
                for row in rows(src, nonzero(c, Error::BadGraph)?) {
                    dst.iter_mut().zip(row).for_each(|(o, &x)| *o = (*o).max(x));
                }
                Ok(())
            }
            QOp::Quantize {
                src,
                dst,
                scale,
                zero_point,
            } => {
                let [src, dst] = carve(arena, [src, dst])?;
                quantize(cast(src)?, scale, zero_point, cast_mut(dst)?)
            }
            QOp::Dequantize {
                src,
                dst,
                scale,
                zero_point,
            } => {
                let [src, dst] = carve(arena, [src, dst])?;
                dequantize(cast(src)?, scale, zero_point, cast_mut(dst)?)
            }
            QOp::Gating {
                src,
                dst,
                yq,
                acc,
                d,
                weight,
                bias,
                params,
            } => {
                let [src, dst, yq, acc] = carve(arena, [src, dst, yq, acc])?;
                let (y, out): (&[f32], &mut [f32]) = (cast(src)?, cast_mut(dst)?);
                let yq: &mut [i8] = cast_mut::<i8>(yq)?.get_mut(..d).ok_or(Error::BadGraph)?;
                let acc: &mut [i32] = cast_mut(acc)?;
                quantize(y, params.scale(1)?, params.zp(0)?, yq)?;
                gemm_i8_i32(kernels, 1, d, d, yq, weight, bias, acc)?;
                for (((o, &v), &a), s) in out.iter_mut().zip(y).zip(acc.iter()).zip(params.scales())
                {
                    *o = v * sigmoid(a as f32 * s);
                }
                Ok(())
            }
            QOp::SqueezeExcite {
                src,
                dst,
                scratch,
                rows,
                c,
                hidden,
                fc1,
                fc2,
                features,
            } => {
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
            QOp::NetVlad {
                src,
                dst,
                scratch,
                gates,
                n,
                c,
                k,
                features,
                weights,
            } => {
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
            // Ops this build leaves out (never decoded: `graph::op_set`).
            #[allow(unreachable_patterns)]
            _ => Err(Error::Unsupported),
        }
    }
}
