//! The operands an op record names, checked as they are decoded: arena
//! regions (words 2 to 5) and the typed blob sections of its weights
//! (words 11 to 14), and the byte sizes that check them.

use super::op_set;
use super::record::NONE;
use crate::arena::Region;
use crate::error::{Error, Result};
use crate::format::{Blob, DType, Section, ALIGN};
use crate::kernels::bytes::{cast, Plain};

/// The blob whose sections and arena the op records name: each op decodes
/// its operands through this.
#[derive(Clone, Copy, Debug)]
pub(super) struct Operands<'a> {
    /// The blob of the op list.
    pub(super) blob: Blob<'a>,
    /// Whether to check that every float constant is finite (at load; the
    /// ops decoded again to run skip the pass over their weights).
    pub(super) check_values: bool,
}

/// The arena regions one op touches (at most 5; they must be disjoint).
pub(super) type Regions = heapless::Vec<Region, 5>;

/// The list `list` as [`Regions`] (`BadGraph` if it is longer than 5).
pub(super) fn regions(list: &[Region]) -> Result<Regions> {
    Regions::from_slice(list).map_err(|_| Error::BadGraph)
}

/// Bytes of `elems` f32 values, or `BadGraph` on overflow.
pub(super) fn f32_bytes(elems: usize) -> Result<usize> {
    elems.checked_mul(4).ok_or(Error::BadGraph)
}

/// The product of `dims`, or `BadGraph` on overflow (usize is 32 bits on
/// Cortex-M).
pub(super) fn prod(dims: &[usize]) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or(Error::BadGraph)
}

/// Whether every value is finite (bitwise: no float arithmetic, the same
/// answer on every target).
pub(super) fn all_finite(values: &[f32]) -> bool {
    values
        .iter()
        .all(|v| v.to_bits() & 0x7F80_0000 != 0x7F80_0000)
}

/// `bytes` rounded up to the arena's alignment, or `BadGraph` on overflow.
pub(super) fn align_up(bytes: usize) -> Result<usize> {
    bytes
        .div_ceil(ALIGN)
        .checked_mul(ALIGN)
        .ok_or(Error::BadGraph)
}

/// `a + b`, or `BadGraph` on overflow.
pub(super) fn add(a: usize, b: usize) -> Result<usize> {
    a.checked_add(b).ok_or(Error::BadGraph)
}

/// Weights as stored in the blob.
#[derive(Clone, Copy, Debug)]
pub enum Weights<'a> {
    /// f32 weights.
    F32(&'a [f32]),
    /// f16 weights.
    F16(&'a [half::f16]),
}

impl Weights<'_> {
    fn len(&self) -> usize {
        match self {
            Weights::F32(w) => w.len(),
            Weights::F16(w) => w.len(),
        }
    }

    /// Whether every weight is finite.
    fn all_finite(&self) -> bool {
        match self {
            Weights::F32(w) => all_finite(w),
            Weights::F16(w) => w.iter().all(|v| v.is_finite()),
        }
    }
}

/// Runs `$body` with `$w` bound to the typed weight slice.
#[cfg(feature = "f16")]
macro_rules! with_weights {
    ($weights:expr, $w:ident => $body:expr) => {
        match $weights {
            $crate::graph::Weights::F32($w) => $body,
            $crate::graph::Weights::F16($w) => $body,
        }
    };
}

/// Runs `$body` with `$w` bound to the f32 weights (f16 weights are
/// rejected at load time without the `f16` feature).
#[cfg(not(feature = "f16"))]
macro_rules! with_weights {
    ($weights:expr, $w:ident => $body:expr) => {
        match $weights {
            $crate::graph::Weights::F32($w) => $body,
            $crate::graph::Weights::F16(_) => Err($crate::error::Error::Unsupported),
        }
    };
}
pub(super) use with_weights;

impl<'a> Operands<'a> {
    /// The arena region of `bytes` bytes at `offset`: aligned, non-empty and
    /// inside the blob's arena.
    pub(super) fn region(&self, offset: u32, bytes: usize) -> Result<Region> {
        let offset = offset as usize;
        let end = offset.checked_add(bytes).ok_or(Error::BadGraph)?;
        if !offset.is_multiple_of(ALIGN) || end > self.blob.header().arena_bytes || bytes == 0 {
            return Err(Error::BadGraph);
        }
        Ok((offset, bytes))
    }

    /// Section `index` of the blob.
    pub(super) fn section(&self, index: u32) -> Result<Section<'a>> {
        self.blob.section(index as usize)
    }

    /// The `elems` f32 or f16 weights of section `index` (f16 only in a
    /// build with the `f16` feature), every one finite (else `BadValue`; when
    /// [`Operands::check_values`]).
    pub(super) fn weights(&self, index: u32, elems: usize) -> Result<Weights<'a>> {
        let s = self.section(index)?;
        let w = match s.dtype {
            DType::F32 => Weights::F32(cast(s.bytes)?),
            DType::F16 if op_set::F16 => Weights::F16(cast(s.bytes)?),
            DType::F16 => return Err(Error::Unsupported),
            _ => return Err(Error::BadGraph),
        };
        if w.len() != elems {
            return Err(Error::BadGraph);
        }
        if self.check_values && !w.all_finite() {
            return Err(Error::BadValue);
        }
        Ok(w)
    }

    /// The `elems` f32 values of section `index`, every one finite (else
    /// `BadValue`; when [`Operands::check_values`]).
    pub(super) fn f32s(&self, index: u32, elems: usize) -> Result<&'a [f32]> {
        let s = self.section(index)?;
        if s.dtype != DType::F32 || s.elems != elems {
            return Err(Error::BadGraph);
        }
        let values = cast(s.bytes)?;
        if self.check_values && !all_finite(values) {
            return Err(Error::BadValue);
        }
        Ok(values)
    }

    /// [`Operands::f32s`], or `None` if `index` is [`NONE`].
    pub(super) fn opt_f32s(&self, index: u32, elems: usize) -> Result<Option<&'a [f32]>> {
        if index == NONE {
            return Ok(None);
        }
        self.f32s(index, elems).map(Some)
    }

    /// Section `index` viewed as `T`s, if its dtype is `dtype`.
    pub(super) fn typed<T: Plain>(&self, index: u32, dtype: DType) -> Result<&'a [T]> {
        let s = self.section(index)?;
        if s.dtype != dtype {
            return Err(Error::BadGraph);
        }
        cast(s.bytes)
    }

    /// The `elems` int8 values of section `index`.
    pub(super) fn i8s(&self, index: u32, elems: usize) -> Result<&'a [i8]> {
        let w = self.typed::<i8>(index, DType::I8)?;
        if w.len() != elems {
            return Err(Error::BadGraph);
        }
        Ok(w)
    }

    /// The `elems` i32 values of section `index`.
    pub(super) fn i32s(&self, index: u32, elems: usize) -> Result<&'a [i32]> {
        let w = self.typed::<i32>(index, DType::I32)?;
        if w.len() != elems {
            return Err(Error::BadGraph);
        }
        Ok(w)
    }
}
