//! The AVX-512 micro-kernel. LLVM's autovectoriser sticks to 256-bit
//! vectors on CPUs where it prefers them (`-C target-cpu=native` on recent
//! Xeons), which halves the peak of CPUs with two 512-bit FMA units; this
//! kernel uses 512-bit registers explicitly.
// The AVX-512 intrinsics are stable since Rust 1.89, the MSRV.
#![allow(clippy::incompatible_msrv)]

use core::arch::x86_64::{
    __m512, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_mul_ps, _mm512_set1_ps,
    _mm512_setzero_ps, _mm512_storeu_ps,
};

/// `x * b + t` lane-wise: one `vfmadd` if `FUSED`, else a multiply and
/// an add (rounded twice, as the portable variant).
#[inline]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
pub(super) fn mul_add<const FUSED: bool>(x: __m512, b: __m512, t: __m512) -> __m512 {
    if FUSED {
        _mm512_fmadd_ps(x, b, t)
    } else {
        _mm512_add_ps(_mm512_mul_ps(x, b), t)
    }
}

/// `acc += ap^T * bp` for `P` = 16 or 32 (other widths: nothing done).
#[inline]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
pub(super) fn tile<const FUSED: bool, const R: usize, const P: usize>(
    ap: &[[f32; R]],
    bp: &[[f32; P]],
    acc: &mut [[f32; P]; R],
) {
    if P != 16 && P != 32 {
        return;
    }
    let v = P / 16;
    // SAFETY: the AVX-512 features are enabled on this function (its
    // callers prove them), so every intrinsic is supported. Every pointer access
    // reads or writes 16 floats at offset `16 * h` with `h < P / 16` of a
    // `[f32; P]` array borrowed for the duration of the access, so it is
    // in bounds (unaligned loads/stores have no alignment requirement).
    unsafe {
        let mut t = [[_mm512_setzero_ps(); 2]; R];
        for (tr, ar) in t.iter_mut().zip(acc.iter()) {
            for (h, tv) in tr.iter_mut().enumerate().take(v) {
                *tv = _mm512_loadu_ps(ar.as_ptr().add(16 * h));
            }
        }
        for (ak, bk) in ap.iter().zip(bp) {
            let b: [__m512; 2] = [
                _mm512_loadu_ps(bk.as_ptr()),
                if v == 2 {
                    _mm512_loadu_ps(bk.as_ptr().add(16 * (v - 1)))
                } else {
                    _mm512_setzero_ps()
                },
            ];
            for (tr, x) in t.iter_mut().zip(ak) {
                let x = _mm512_set1_ps(*x);
                for (tv, bv) in tr.iter_mut().zip(&b).take(v) {
                    *tv = mul_add::<FUSED>(x, *bv, *tv);
                }
            }
        }
        for (tr, ar) in t.iter().zip(acc.iter_mut()) {
            for (h, tv) in tr.iter().enumerate().take(v) {
                _mm512_storeu_ps(ar.as_mut_ptr().add(16 * h), *tv);
            }
        }
    }
}
