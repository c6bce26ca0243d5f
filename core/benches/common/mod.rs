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
