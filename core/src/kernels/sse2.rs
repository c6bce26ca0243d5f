//! SSE2 helpers the x86-64 kernels share.

use core::arch::x86_64::{__m128i, _mm_loadl_epi64, _mm_srai_epi16, _mm_unpacklo_epi8};

/// 8 bytes at `p`, sign-extended to 8 `i16` lanes.
///
/// # Safety
/// `p .. p + 8` must be readable.
#[inline(always)]
pub(crate) unsafe fn load8(p: *const i8) -> __m128i {
    // SAFETY: the caller guarantees 8 readable bytes at `p`;
    // `_mm_loadl_epi64` has no alignment requirement; the rest is
    // register-only SSE2, part of x86-64.
    unsafe {
        let x = _mm_loadl_epi64(p.cast());
        // Each byte into the high half of its i16 lane, then an arithmetic
        // shift back down: the sign extension.
        _mm_srai_epi16::<8>(_mm_unpacklo_epi8(x, x))
    }
}
