//! Time of the NetVLAD kernels at the point branch's paper size (4096 points,
//! 1024 channels, 64 clusters): the f32 `netvlad`, the int8 `netvlad_i8`, and
//! its two integer contractions alone (`sums::logits`, `sums::aggregate`).
//!
//! `cargo bench -p panoloc --bench vlad` (the fastest kernel variant this
//! CPU has, or the one `PANOLOC_ISA` names).

use std::hint::black_box;
mod common;
use common::time;

use panoloc::kernels::vlad::int8::{
    netvlad_i8, netvlad_i8_scratch_bytes, ChannelAffine, VladI8Weights,
};
use panoloc::kernels::vlad::sums::{
    aggregate, aggregate_scratch_bytes, logits, logits_scratch_bytes, weight_limit,
};
use panoloc::kernels::vlad::{netvlad, VladWeights};

fn main() {
    let kernels = common::kernels();
    let (n, c, k) = (4096, 1024, 64);
    let mut seed = 0x1234_5678u32;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        seed
    };
    let q: Vec<i8> = (0..n * c).map(|_| next() as i8).collect();
    let mut uniform = || (next() >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
    let assign: Vec<f32> = (0..c * k).map(|_| uniform() * 0.1).collect();
    let bias: Vec<f32> = (0..k).map(|_| uniform()).collect();
    let centroids: Vec<f32> = (0..k * c).map(|_| uniform()).collect();
    let weights = VladWeights {
        assign: &assign,
        assign_bias: Some(&bias),
        centroids: &centroids,
    };
    let features = vec![
        ChannelAffine {
            scale: 0.02,
            offset: 0.1,
        };
        c
    ];

    let x: Vec<f32> = q.iter().map(|&v| 0.02 * f32::from(v) + 0.1).collect();
    let mut xs = x.clone();
    let mut scratch = vec![0.0f32; (2 * n + 1) * k];
    let mut out = vec![0.0f32; k * c];
    let secs = time(|| {
        xs.copy_from_slice(&x);
        netvlad(
            kernels,
            &mut xs,
            n,
            c,
            k,
            false,
            weights,
            &mut scratch,
            &mut out,
        )
        .unwrap();
        black_box(&mut out);
    });
    println!("netvlad f32    {n}x{c}x{k} {:>9.1} us", secs * 1e6);

    let assign_t: Vec<f32> = (0..k * c).map(|i| assign[(i % c) * k + i / c]).collect();
    let weights_i8 = VladI8Weights {
        assign: &assign_t,
        assign_bias: Some(&bias),
        centroids: &centroids,
    };
    let bytes = netvlad_i8_scratch_bytes(n, c, k).unwrap();
    let mut scratch = vec![0u128; bytes.div_ceil(16)];
    let mut out = vec![0u128; (k * c).div_ceil(4)];
    let secs = time(|| {
        // Byte views of u32 buffers (4-byte aligned).
        let s = bytemuck(&mut scratch);
        let o = &mut bytemuck(&mut out)[..k * c * 4];
        netvlad_i8(kernels, &q, n, c, k, &features, None, weights_i8, s, o).unwrap();
        black_box(&mut out);
    });
    println!("netvlad_i8     {n}x{c}x{k} {:>9.1} us", secs * 1e6);

    let limit = i32::from(weight_limit(c));
    let w: Vec<i16> = (0..k * c)
        .map(|_| ((next() % (2 * limit as u32 + 1)) as i32 - limit) as i16)
        .collect();
    let mut scratch = vec![0u128; logits_scratch_bytes(n, c, k).unwrap().div_ceil(16)];
    let mut l = vec![0i32; n * 2 * k];
    let secs = time(|| {
        logits(kernels, n, c, k, &q, &w, bytemuck(&mut scratch), &mut l).unwrap();
        black_box(&mut l);
    });
    report("logits", n, c, k, secs);

    let a: Vec<u16> = (0..n * k).map(|_| (next() % 32768) as u16).collect();
    let mut scratch = vec![0u128; aggregate_scratch_bytes(n, c, k).unwrap().div_ceil(16)];
    let mut s = vec![0i64; k * c];
    let secs = time(|| {
        aggregate(kernels, n, c, k, &a, &q, bytemuck(&mut scratch), &mut s).unwrap();
        black_box(&mut s);
    });
    report("aggregate", n, c, k, secs);
}

fn report(label: &str, n: usize, c: usize, k: usize, secs: f64) {
    println!(
        "{label:<14} {n}x{c}x{k} {:>9.1} us {:>7.1} GMAC/s",
        secs * 1e6,
        (n * c * k) as f64 / secs / 1e9
    );
}

/// The bytes of a 16-byte aligned buffer.
fn bytemuck(v: &mut [u128]) -> &mut [u8] {
    let len = v.len() * 16;
    // SAFETY: a `u128` slice is `len` initialised bytes, and `u8` has no
    // alignment or validity requirements.
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast(), len) }
}
