//! GMAC/s of `panoloc::kernels::qgemm::gemm_i8` (and `gemm_i8_i32`) on the
//! shapes of the int8 models.
//!
//! `cargo bench -p panoloc --bench int8` (the fastest kernel variant this
//! CPU has, or the one `PANOLOC_ISA` names, e.g. `sse2`). Optional argument: a
//! substring of the shape label to run only those. GMAC/s = m * n * k / time,
//! best of several timed batches.

use std::hint::black_box;
mod common;
use common::time;

use panoloc::kernels::qgemm::{gemm_i8, gemm_i8_i32, gemm_kernel_name};
use panoloc::kernels::requant::{OutputStage, Requant, Residual};

fn fill(v: &mut [i8], seed: &mut u32) {
    for x in v {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 17;
        *seed ^= *seed << 5;
        *x = (*seed >> 8) as i8;
    }
}

fn report(label: &str, m: usize, k: usize, n: usize, secs: f64) {
    let gmacs = (m * n * k) as f64 / secs / 1e9;
    println!(
        "{label:<8} m={m:<5} k={k:<6} n={n:<5} {:>9.1} us {gmacs:>7.1} GMAC/s",
        secs * 1e6
    );
}

fn main() {
    let filter = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with("--"))
        .unwrap_or_default();
    let kernels = common::kernels();
    println!("kernel: {}", gemm_kernel_name(kernels));
    if let (Some(peak), _) = common::peak_gmacs() {
        println!("this core's peak (vpdpbusd from registers): {peak:.1} GMAC/s");
    }
    let shapes: &[(usize, usize, usize)] = &[
        (512, 147, 64),
        (256, 576, 64),
        (128, 576, 128),
        (128, 1152, 128),
        (128, 1152, 256),
        (64, 2304, 256),
        (64, 2304, 512),
        (32, 4608, 512),
        (512, 4608, 512),
        (4096, 64, 64),
        (4096, 64, 128),
        (4096, 128, 1024),
        (4096, 1024, 64),
        (1, 65536, 256),
    ];
    let mut seed = 0x1234_5678u32;
    for &(m, k, n) in shapes {
        let tag = format!("{m}x{k}x{n}");
        if !tag.contains(filter.as_str()) {
            continue;
        }
        let mut a = vec![0i8; m * k];
        let mut b = vec![0i8; k * n];
        let mut r = vec![0i8; m * n];
        fill(&mut a, &mut seed);
        fill(&mut b, &mut seed);
        fill(&mut r, &mut seed);
        let bias: Vec<i32> = (0..n as i32).map(|j| j * 37 - 1000).collect();
        let requant: Vec<Requant> = (0..n as i32)
            .map(|j| Requant {
                multiplier: (1 << 30) + j * 4099,
                shift: -9 - j % 3,
            })
            .collect();
        let stage = OutputStage {
            bias: &bias,
            requant: &requant,
            zero_point: -3,
            min: -3,
            max: 127,
        };
        let mut c = vec![0i8; m * n];
        let secs = time(|| {
            gemm_i8(
                kernels,
                m,
                k,
                n,
                black_box(&a),
                black_box(&b),
                &stage,
                None,
                &mut c,
            )
            .unwrap();
            black_box(&mut c);
        });
        report("i8", m, k, n, secs);
        let res = Residual {
            values: &r,
            zero_point: 5,
            requant: Requant {
                multiplier: 1 << 30,
                shift: 1,
            },
        };
        let secs = time(|| {
            gemm_i8(
                kernels,
                m,
                k,
                n,
                black_box(&a),
                black_box(&b),
                &stage,
                Some(res),
                &mut c,
            )
            .unwrap();
            black_box(&mut c);
        });
        report("i8+res", m, k, n, secs);
        let mut c32 = vec![0i32; m * n];
        let secs = time(|| {
            gemm_i8_i32(
                kernels,
                m,
                k,
                n,
                black_box(&a),
                black_box(&b),
                &bias,
                &mut c32,
            )
            .unwrap();
            black_box(&mut c32);
        });
        report("i32", m, k, n, secs);
    }
}
