//! GFLOP/s of `panoloc::kernels::gemm::gemm` on the shapes the models use.
//!
//! `cargo bench -p panoloc --bench gemm` (add
//! `PANOLOC_ISA=portable` (or another `Isa::name`) to force a kernel
//! variant; the fastest this CPU has by default).
//! Optional argument: a substring of the shape label to run only those.
//! GFLOP/s = 2 * m * n * k / time, best of several timed batches.

use std::hint::black_box;
mod common;
use common::{kernels, time};

use half::f16;
use panoloc::kernels::gemm::{gemm, Act, Weight};

fn fill(v: &mut [f32], seed: &mut u32) {
    for x in v {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 17;
        *seed ^= *seed << 5;
        *x = (*seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
    }
}

fn run<W: Weight>(label: &str, m: usize, k: usize, n: usize, b: &[W], a: &[f32], bias: &[f32]) {
    let mut c = vec![0.0f32; m * n];
    let kernels = kernels();
    let secs = time(|| {
        gemm(
            kernels,
            m,
            k,
            n,
            black_box(a),
            black_box(b),
            Some(bias),
            None,
            Act::Relu,
            &mut c,
        )
        .unwrap();
        black_box(&mut c);
    });
    let gflops = 2.0 * (m * n * k) as f64 / secs / 1e9;
    let bytes = std::mem::size_of_val(b) as f64;
    println!(
        "{label:<5} m={m:<5} k={k:<6} n={n:<5} {:>9.1} us {gflops:>7.1} GFLOP/s  (b {:.1} GB/s)",
        secs * 1e6,
        bytes / secs / 1e9
    );
}

fn main() {
    let filter = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with("--"))
        .unwrap_or_default();
    if let (_, Some(peak)) = common::peak_gmacs() {
        println!(
            "this core's peak (vfmadd from registers): {:.1} GFLOP/s",
            2.0 * peak
        );
    }
    let shapes: &[(usize, usize, usize)] = &[
        (512, 147, 8),
        (512, 147, 16),
        (512, 147, 32),
        (512, 147, 64),
        (128, 576, 64),
        (32, 4608, 512),
        (4096, 64, 64),
        (4096, 128, 1024),
        (4096, 1024, 64),
        (64, 4096, 1024),
        (1, 65536, 256),
    ];
    let mut seed = 0x1234_5678u32;
    for &(m, k, n) in shapes {
        let mut a = vec![0.0f32; m * k];
        let mut b = vec![0.0f32; k * n];
        let mut bias = vec![0.0f32; n];
        fill(&mut a, &mut seed);
        fill(&mut b, &mut seed);
        fill(&mut bias, &mut seed);
        let b16: Vec<f16> = b.iter().map(|&x| f16::from_f32(x)).collect();
        let tag = format!("{m}x{k}x{n}");
        if !tag.contains(filter.as_str()) {
            continue;
        }
        run("f32", m, k, n, &b, &a, &bias);
        run("f16", m, k, n, &b16, &a, &bias);
    }
}
