//! The x86-64 variants compiled for AVX2 + FMA or AVX-512, with fused
//! multiply-adds (`FUSED`) or reproducible ones (separate multiply and add,
//! bit-identical to the portable variant).

pub(super) mod avx512_12x32;
mod avx512_tile;

use super::{micro_tile_with, Variant};
use core::arch::x86_64::{_mm_cvtss_f32, _mm_fmadd_ss, _mm_set_ss};

/// `a * b + c` in one `vfmadd` (one rounding) if `FUSED`, else with
/// two roundings.
#[inline(always)]
fn mul_add<const FUSED: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FUSED {
        // SAFETY: register-only intrinsics. This is only reached from
        // the micro-kernels and drivers of the AVX2 + FMA and AVX-512
        // variants, which run only once a `Kernels` value has proved
        // that the CPU supports FMA.
        unsafe { _mm_cvtss_f32(_mm_fmadd_ss(_mm_set_ss(a), _mm_set_ss(b), _mm_set_ss(c))) }
    } else {
        a * b + c
    }
}

/// AVX2 (+ FMA).
pub(super) struct Avx2<const FUSED: bool>;

impl<const FUSED: bool> Variant for Avx2<FUSED> {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        mul_add::<FUSED>(a, b, c)
    }

    #[inline(always)]
    unsafe fn micro_tile<const R: usize, const P: usize>(
        ap: &[[f32; R]],
        bp: &[[f32; P]],
        acc: &mut [[f32; P]; R],
    ) {
        // SAFETY: the caller guarantees AVX2 and FMA.
        unsafe { tile_avx2::<FUSED, R, P>(ap, bp, acc) }
    }
}

#[inline(never)]
#[target_feature(enable = "avx,avx2,fma")]
fn tile_avx2<const FUSED: bool, const R: usize, const P: usize>(
    ap: &[[f32; R]],
    bp: &[[f32; P]],
    acc: &mut [[f32; P]; R],
) {
    micro_tile_with::<Avx2<FUSED>, R, P>(ap, bp, acc);
}

/// AVX-512 F/BW/DQ/VL.
pub(super) struct Avx512<const FUSED: bool>;

impl<const FUSED: bool> Variant for Avx512<FUSED> {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        mul_add::<FUSED>(a, b, c)
    }

    #[inline(always)]
    unsafe fn micro_tile<const R: usize, const P: usize>(
        ap: &[[f32; R]],
        bp: &[[f32; P]],
        acc: &mut [[f32; P]; R],
    ) {
        // SAFETY: the caller guarantees the AVX-512 features.
        unsafe { tile_avx512::<FUSED, R, P>(ap, bp, acc) }
    }
}

#[inline(never)]
#[target_feature(enable = "avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
fn tile_avx512<const FUSED: bool, const R: usize, const P: usize>(
    ap: &[[f32; R]],
    bp: &[[f32; P]],
    acc: &mut [[f32; P]; R],
) {
    if P == 16 || P == 32 {
        avx512_tile::tile::<FUSED, R, P>(ap, bp, acc);
    } else {
        micro_tile_with::<Avx512<FUSED>, R, P>(ap, bp, acc);
    }
}
