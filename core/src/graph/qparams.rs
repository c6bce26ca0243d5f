//! The parameter section of an int8 op (word 15): [`QPARAM_HEAD`] header
//! words, then one pair of words per output or feature channel (see
//! [Int8 ops](super#int8-ops)).

use super::operands::Operands;
use crate::error::{Error, Result};
use crate::format::DType;
use crate::kernels::bytes::cast;
use crate::kernels::requant::Requant;
use crate::kernels::vlad::int8::ChannelAffine;

/// Header words of an int8 parameter section.
pub const QPARAM_HEAD: usize = 8;

/// A decoded parameter section.
#[derive(Clone, Copy, Debug)]
pub(super) struct Params<'a> {
    /// The header words (their meaning per opcode).
    pub(super) head: [i32; QPARAM_HEAD],
    /// One `(multiplier, shift)` (or `(f32 scale bits, 0)`) pair per channel.
    pub(super) channels: &'a [Requant],
}

impl Params<'_> {
    /// Header word `i` as a zero point (or clamp bound) in `-128..=127`.
    pub(super) fn zp(&self, i: usize) -> Result<i32> {
        let z = self.head[i];
        if (-128..=127).contains(&z) {
            Ok(z)
        } else {
            Err(Error::BadGraph)
        }
    }

    /// Header word `i` as an f32 scale, finite and positive.
    pub(super) fn scale(&self, i: usize) -> Result<f32> {
        let s = f32::from_bits(self.head[i] as u32);
        if s.is_finite() && s > 0.0 {
            Ok(s)
        } else {
            Err(Error::BadGraph)
        }
    }

    /// The output clamp `(min, max)` of header words 2 and 3.
    pub(super) fn clamp(&self) -> Result<(i8, i8)> {
        let (lo, hi) = (self.zp(2)?, self.zp(3)?);
        if lo > hi {
            return Err(Error::BadGraph);
        }
        Ok((lo as i8, hi as i8))
    }

    /// Checks at load what the int8 output stage checks when it runs: zero
    /// points, clamp bounds and every per-channel [`Requant`] (and, with a
    /// residual, its zero point and requantization).
    pub(super) fn check_int8_output(&self, residual: bool) -> Result<()> {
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

    /// Checks the per-channel `(f32 scale bits, 0)` pairs of an f32
    /// output: every scale finite (else `BadValue`), every second word 0.
    pub(super) fn check_f32_output(&self) -> Result<()> {
        if self.channels.iter().any(|r| r.shift != 0) {
            return Err(Error::BadGraph);
        }
        if !self.scales().all(f32::is_finite) {
            return Err(Error::BadValue);
        }
        Ok(())
    }

    /// The per-channel dequantization scales of an f32 output.
    pub(super) fn scales(&self) -> impl Iterator<Item = f32> + '_ {
        self.channels
            .iter()
            .map(|r| f32::from_bits(r.multiplier as u32))
    }
}

impl<'a> Operands<'a> {
    /// The parameter section `index`, with one pair per each of `channels`.
    pub(super) fn params(&self, index: u32, channels: usize) -> Result<Params<'a>> {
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
    pub(super) fn affine(&self, index: u32, c: usize) -> Result<&'a [ChannelAffine]> {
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
}
