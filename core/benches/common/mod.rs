//! Timing shared by the kernel benches.

use std::time::{Duration, Instant};

/// Best seconds per call of `f`.
pub fn time(mut f: impl FnMut()) -> f64 {
    f();
    let mut iters = 1u32;
    loop {
        let t = Instant::now();
        for _ in 0..iters {
            f();
        }
        if t.elapsed() > Duration::from_millis(20) {
            break;
        }
        iters *= 2;
    }
    let mut best = f64::INFINITY;
    for _ in 0..7 {
        let t = Instant::now();
        for _ in 0..iters {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / iters as f64);
    }
    best
}

/// The kernel variant to bench: the one `PANOLOC_ISA` names (an
/// `Isa::name`, e.g. `portable`), else the fastest this CPU has.
#[allow(dead_code)]
pub fn kernels() -> panoloc::Kernels {
    let Ok(name) = std::env::var("PANOLOC_ISA") else {
        return panoloc::Kernels::detect();
    };
    let isa = panoloc::Isa::from_name(&name)
        .unwrap_or_else(|| panic!("PANOLOC_ISA={name}: not a variant name"));
    panoloc::Kernels::new(isa).unwrap_or_else(|| panic!("this CPU does not support {name}"))
}

/// This core's peak multiply-accumulate rate for the int8 (`vpdpbusd`,
/// 64 MACs per instruction) and f32 (`vfmadd`, 16 per instruction)
/// AVX-512 instructions, in GMAC/s: 16 independent accumulators in
/// registers, no loads, so only the execution ports limit it. `None` without
/// AVX-512 (VNNI for int8).
#[allow(dead_code)]
pub fn peak_gmacs() -> (Option<f64>, Option<f64>) {
    #[cfg(target_arch = "x86_64")]
    {
        let int8 = std::is_x86_feature_detected!("avx512vnni").then(|| {
            // SAFETY: the CPU has AVX-512 F and VNNI (checked).
            64.0 * 16.0 * PEAK_STEPS as f64 / time(|| unsafe { peak::int8() }) / 1e9
        });
        let f32 = std::is_x86_feature_detected!("avx512f").then(|| {
            // SAFETY: the CPU has AVX-512 F (checked).
            16.0 * 16.0 * PEAK_STEPS as f64 / time(|| unsafe { peak::f32() }) / 1e9
        });
        (int8, f32)
    }
    #[cfg(not(target_arch = "x86_64"))]
    (None, None)
}

/// Steps of the peak loops (16 instructions each).
#[allow(dead_code)]
const PEAK_STEPS: usize = 1 << 16;

#[cfg(target_arch = "x86_64")]
#[allow(dead_code)]
mod peak {
    use super::PEAK_STEPS;
    use std::arch::x86_64::{
        __m512, __m512i, _mm512_dpbusd_epi32, _mm512_fmadd_ps, _mm512_set1_epi32, _mm512_set1_ps,
    };
    use std::hint::black_box;

    #[target_feature(enable = "avx512f,avx512vnni")]
    pub unsafe fn int8() {
        let (a, b) = (
            black_box(_mm512_set1_epi32(0x0101_0101)),
            black_box(_mm512_set1_epi32(0x0102_0304)),
        );
        let mut acc: [__m512i; 16] = [_mm512_set1_epi32(0); 16];
        for _ in 0..PEAK_STEPS {
            for x in acc.iter_mut() {
                *x = _mm512_dpbusd_epi32(*x, a, b);
            }
        }
        black_box(acc);
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn f32() {
        let (a, b) = (
            black_box(_mm512_set1_ps(1.0)),
            black_box(_mm512_set1_ps(1e-9)),
        );
        let mut acc: [__m512; 16] = [_mm512_set1_ps(0.0); 16];
        for _ in 0..PEAK_STEPS {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(a, b, *x);
            }
        }
        black_box(acc);
    }
}
