//! The alignment of kernel scratch buffers (the blob format's section
//! alignment, [`crate::format::ALIGN`], is this value).

/// Bytes to which every kernel scratch buffer and arena region is aligned.
pub const ALIGN: usize = 16;

/// `bytes` rounded up to a multiple of [`ALIGN`], or `None` on overflow.
#[inline]
pub fn align_up(bytes: usize) -> Option<usize> {
    bytes.checked_add(ALIGN - 1).map(|b| b / ALIGN * ALIGN)
}
