//! The one alignment of `panoloc`'s buffers in memory, and a wrapper that
//! gives it to a blob in flash or an arena in RAM.
//!
//! Blobs and arenas both start on a [`ALIGN`]-byte boundary (a cache line):
//! [`crate::Model::from_blob`] rejects a blob that does not with
//! [`crate::Error::Misaligned`], `weights-tool` writes every section on such a
//! boundary relative to the blob start, and the planner places every arena
//! buffer on one, so weights are used in place and no load splits a line.
//!
//! ```
//! // A blob in flash (here a stand-in), and an arena in RAM.
//! static BLOB: &panoloc::Aligned<[u8]> = &panoloc::Aligned([0u8; 64]);
//! static mut ARENA: panoloc::Aligned<[u8; 256]> = panoloc::Aligned([0; 256]);
//! assert_eq!(BLOB.0.as_ptr() as usize % panoloc::aligned::ALIGN, 0);
//! ```
//!
//! In firmware, [`crate::include_blob!`] includes a blob file as an aligned
//! `&'static [u8]`.

/// Alignment in bytes of a blob's start and of an arena's start.
pub const ALIGN: usize = 64;

/// `T` placed at an [`ALIGN`]-byte aligned address: wrap a blob's bytes (in
/// a `static`, see [`crate::include_blob!`]) or an arena in it. `T` may be
/// unsized (`Aligned<[u8]>`), so `&Aligned([u8; N])` coerces to
/// `&Aligned<[u8]>`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(C, align(64))]
pub struct Aligned<T: ?Sized>(pub T);

const _: () = assert!(core::mem::align_of::<Aligned<u8>>() == ALIGN);

/// Includes a blob file (path as for `include_bytes!`) as an
/// [`ALIGN`]-byte aligned `&'static [u8]`, ready for
/// [`crate::Model::from_blob`]:
///
/// ```ignore
/// let model = panoloc::Model::from_blob(panoloc::include_blob!("image.blob"))?;
/// ```
#[macro_export]
macro_rules! include_blob {
    ($path:expr) => {{
        static BLOB: &$crate::Aligned<[u8]> = &$crate::Aligned(*include_bytes!($path));
        &BLOB.0
    }};
}

/// Whether `bytes` starts on an [`ALIGN`]-byte boundary.
pub fn is_aligned(bytes: &[u8]) -> bool {
    bytes.as_ptr().align_offset(ALIGN) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrapper_aligns_sized_and_unsized_contents() {
        static SMALL: Aligned<[u8; 3]> = Aligned([1, 2, 3]);
        static UNSIZED: &Aligned<[u8]> = &Aligned([7u8; 5]);
        assert!(is_aligned(&SMALL.0));
        assert!(is_aligned(&UNSIZED.0));
        assert_eq!(UNSIZED.0.len(), 5);
        let local = Aligned([0u8; 100]);
        assert!(is_aligned(&local.0));
        assert!(!is_aligned(&local.0[1..]));
    }
}
