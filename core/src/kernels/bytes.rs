//! Typed views of byte slices (the arena and the blob's sections).

use crate::error::{Error, Result};

/// Types for which every bit pattern is a valid value and that have no padding,
/// so a suitably aligned byte slice can be viewed as a slice of them.
///
/// # Safety
/// Implementors must be `Copy`, contain no padding, and accept every bit pattern.
pub unsafe trait Plain: Copy + 'static {}

// SAFETY: primitive numbers without padding; every bit pattern is a valid value.
unsafe impl Plain for u8 {}
// SAFETY: as above.
unsafe impl Plain for u16 {}
// SAFETY: as above.
unsafe impl Plain for u32 {}
// SAFETY: as above.
unsafe impl Plain for f32 {}
// SAFETY: as above.
unsafe impl Plain for i8 {}
// SAFETY: as above.
unsafe impl Plain for i32 {}
// SAFETY: as above.
unsafe impl Plain for i16 {}
// SAFETY: as above.
unsafe impl Plain for i64 {}
// SAFETY: `repr(C)` struct of two `i32`: no padding, any bits valid.
unsafe impl Plain for crate::kernels::requant::Requant {}
// SAFETY: `repr(C)` struct of two `f32`: no padding, any bits valid.
unsafe impl Plain for crate::kernels::vlad::int8::ChannelAffine {}
// SAFETY: `half::f16` is a `repr(transparent)` wrapper of `u16`.
unsafe impl Plain for half::f16 {}
// SAFETY: `repr(C)` struct of `[u32; 4]` and `[f32; 4]`: no padding, any bits valid.
unsafe impl Plain for crate::kernels::taps::BilinearTap {}

/// Views `bytes` as `&[T]`. Fails with `Misaligned` unless `bytes` starts at an
/// address aligned for `T` and its length is a multiple of `size_of::<T>()`.
pub fn cast<T: Plain>(bytes: &[u8]) -> Result<&[T]> {
    // SAFETY: `T: Plain` accepts every bit pattern and has no padding, and
    // `align_to` only puts correctly aligned, in-bounds elements in the middle.
    let (head, body, tail) = unsafe { bytes.align_to::<T>() };
    if head.is_empty() && tail.is_empty() {
        Ok(body)
    } else {
        Err(Error::Misaligned)
    }
}

/// Views `bytes` as `&mut [T]`, with the same conditions as [`cast`].
pub fn cast_mut<T: Plain>(bytes: &mut [u8]) -> Result<&mut [T]> {
    // SAFETY: as in `cast`; any value written through the result is a valid
    // byte pattern for `u8`.
    let (head, body, tail) = unsafe { bytes.align_to_mut::<T>() };
    if head.is_empty() && tail.is_empty() {
        Ok(body)
    } else {
        Err(Error::Misaligned)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cast_checks_alignment_and_length() {
        let words = [1u32, 2, 3, 4];
        // SAFETY: test-only view of a u32 array as bytes.
        let bytes: &[u8] = unsafe { core::slice::from_raw_parts(words.as_ptr().cast(), 16) };
        assert_eq!(cast::<u32>(bytes).unwrap(), &words);
        assert_eq!(cast::<u32>(&bytes[1..5]), Err(Error::Misaligned));
        assert_eq!(cast::<u32>(&bytes[..6]), Err(Error::Misaligned));
    }
}
