extern crate std;
use super::*;
use crate::kernels::isa::per_isa;
use crate::kernels::requant::tests::rq;
use std::vec;
use std::vec::Vec;

use crate::kernels::test_rng::Rng;

/// Random stage (requants, biases, zero points, clamps) and residual for
/// `m x n`, then `gemm_i8` vs the reference and `gemm_i8_i32` vs its
/// reference: identical results.
fn check_case(kernels: Kernels, m: usize, k: usize, n: usize, rng: &mut Rng) {
    let a = rng.i8s(m * k);
    let mut b = rng.i8s(n * k);
    if rng.next().is_multiple_of(2) {
        // Symmetric weights as the scheme produces.
        b.iter_mut().for_each(|w| *w = (*w).max(-127));
    }
    let bias: Vec<i32> = (0..n)
        .map(|_| match rng.next() % 4 {
            0 => 0,
            1 => rng.next() as i32,
            _ => rng.range(-1 << 20, 1 << 20),
        })
        .collect();
    // Real-ish multipliers around 1 / (sqrt(k) * 128) plus extremes.
    let requant: Vec<Requant> = (0..n)
        .map(|_| {
            let shift = match rng.next() % 8 {
                0 => rng.range(-31, 30),
                1 => 0,
                _ => rng.range(-14, -4),
            };
            let mult = if rng.next().is_multiple_of(16) {
                0
            } else {
                rng.range(1 << 30, i32::MAX)
            };
            rq(mult, shift)
        })
        .collect();
    let mut i32_out = vec![0x5a5a_5a5ai32; m * n];
    let mut i32_ref = vec![0x1234_5678i32; m * n];
    gemm_i8_i32(kernels, m, k, n, &a, &b, &bias, &mut i32_out).unwrap();
    gemm_i8_i32_reference(m, k, n, &a, &b, &bias, &mut i32_ref).unwrap();
    assert_eq!(i32_out, i32_ref, "i32 m={m} k={k} n={n}");
    let res_values = rng.i8s(m * n);
    for round in 0..3 {
        let zero_point = rng.range(-128, 127);
        let (min, max) = match round {
            0 => (i8::MIN, i8::MAX),
            1 => (zero_point as i8, i8::MAX),
            _ => {
                let x = rng.range(-128, 127) as i8;
                let y = rng.range(-128, 127) as i8;
                (x.min(y), x.max(y))
            }
        };
        let stage = OutputStage {
            bias: &bias,
            requant: &requant,
            zero_point,
            min,
            max,
        };
        for with_res in [false, true] {
            let residual = with_res.then(|| Residual {
                values: &res_values,
                zero_point: rng.range(-128, 127),
                requant: rq(
                    rng.range(1 << 30, i32::MAX),
                    if round == 2 {
                        rng.range(-31, 30)
                    } else {
                        rng.range(-2, 1)
                    },
                ),
            });
            let mut c = vec![0x55i8; m * n];
            let mut r = vec![-0x33i8; m * n];
            gemm_i8(kernels, m, k, n, &a, &b, &stage, residual, &mut c).unwrap();
            gemm_i8_reference(m, k, n, &a, &b, &stage, residual, &mut r).unwrap();
            assert_eq!(c, r, "i8 m={m} k={k} n={n} round={round} res={with_res}");
        }
    }
}

per_isa! {
fn int8_gemm_matches_reference_exactly(kernels) {
    let mut rng = Rng(0x9e37_79b9);
    let shapes: &[(usize, usize, usize)] = &[
        (1, 1, 1),
        (3, 5, 7),
        (17, 33, 65),
        (1, 5000, 3),
        (1, 4608, 17),
        (2, 3, 4),
        (4, 64, 16),
        (5, 63, 17),
        (8, 65, 33),
        (7, 127, 129),
        (13, 147, 64),
        (9, 576, 20),
        (6, 1151, 5),
        (33, 200, 130),
        (300, 27, 24),
        // More rows than one chunk of the VNNI small-`k` driver.
        (1100, 37, 40),
        (515, 256, 33),
        (40, 3, 1),
        (4, 1, 300),
        (3, 4608, 150),
        (0, 3, 4),
        (3, 0, 4),
        (3, 4, 0),
        (0, 0, 0),
    ];
    for &(m, k, n) in shapes {
        check_case(kernels, m, k, n, &mut rng);
    }
    for _ in 0..150 {
        let m = rng.range(1, 24) as usize;
        let k = rng.range(1, 300) as usize;
        let n = rng.range(1, 40) as usize;
        check_case(kernels, m, k, n, &mut rng);
    }
}
}

per_isa! {
fn int8_gemm_extreme_values_wrap_identically(kernels) {
    // All -128: the largest products; k large enough to overflow i32.
    for &(m, k, n, x) in &[
        (5usize, 4096usize, 6usize, -128i8),
        (4, 140_000, 4, -128),
        (3, 99, 5, 127),
    ] {
        let a = vec![x; m * k];
        let b = vec![x; n * k];
        let bias = vec![i32::MAX; n];
        let mut c = vec![0; m * n];
        let mut r = vec![1; m * n];
        gemm_i8_i32(kernels, m, k, n, &a, &b, &bias, &mut c).unwrap();
        gemm_i8_i32_reference(m, k, n, &a, &b, &bias, &mut r).unwrap();
        assert_eq!(c, r);
        let want = ((k as i64 * i64::from(x) * i64::from(x) + i64::from(i32::MAX)) as u64
            as u32) as i32;
        assert!(c.iter().all(|&v| v == want));
    }
}
}

per_isa! {
fn int8_gemm_extreme_values_every_tail(kernels) {
    // -128 * -128 pairs (whose sum overflows i16) and mixed extremes,
    // at every `k % 16` and `k % 8` tail, in full and one-row tiles.
    let (m, n) = (9usize, 11usize);
    for k in 0..=50usize {
        for pattern in 0..3 {
            let val = |i: usize| match pattern {
                0 => -128i8,
                1 => if i.is_multiple_of(3) { 127 } else { -128 },
                _ => if i.is_multiple_of(2) { -128 } else { -127 },
            };
            let a: Vec<i8> = (0..m * k).map(val).collect();
            let b: Vec<i8> = (0..n * k).map(|i| val(i + 1)).collect();
            let bias: Vec<i32> = (0..n as i32).map(|j| j * 1000 - 5000).collect();
            let mut c = vec![0; m * n];
            let mut r = vec![1; m * n];
            gemm_i8_i32(kernels, m, k, n, &a, &b, &bias, &mut c).unwrap();
            gemm_i8_i32_reference(m, k, n, &a, &b, &bias, &mut r).unwrap();
            assert_eq!(c, r, "k={k} pattern={pattern}");
        }
    }
}
}

per_isa! {
fn int8_gemm_output_stage_by_hand(kernels) {
    // 1 x 2 x 2: acc = [bias0 + 1*2 + 3*4, bias1 + 1*-1 + 3*-2]
    let a = [1i8, 3];
    let b = [2i8, 4, -1, -2];
    let bias = [6i32, -3];
    let requant = [rq(1 << 30, 0), rq(1 << 30, -1)]; // x 0.5, x 0.25
    let stage = OutputStage {
        bias: &bias,
        requant: &requant,
        zero_point: 10,
        min: -128,
        max: 127,
    };
    let mut c = [0i8; 2];
    gemm_i8(kernels, 1, 2, 2, &a, &b, &stage, None, &mut c).unwrap();
    // 20 * 0.5 = 10 -> 20; -10 * 0.25 = -2.5 -> -3 -> 7.
    assert_eq!(c, [20, 7]);
    let relu = OutputStage { min: 10, ..stage };
    gemm_i8(kernels, 1, 2, 2, &a, &b, &relu, None, &mut c).unwrap();
    assert_eq!(c, [20, 10]);
    // Saturation at both ends.
    let big = [rq(i32::MAX, 10), rq(i32::MAX, 10)];
    let sat = OutputStage {
        requant: &big,
        ..stage
    };
    gemm_i8(kernels, 1, 2, 2, &a, &b, &sat, None, &mut c).unwrap();
    assert_eq!(c, [127, -128]);
    // Residual: 20 * 0.5 + (res - 3) * 0.5 = 10 + 2.5 -> 12.5 -> 13 (+10).
    let res_v = [8i8, -128];
    let res = Residual {
        values: &res_v,
        zero_point: 3,
        requant: rq(1 << 30, 0),
    };
    gemm_i8(kernels, 1, 2, 2, &a, &b, &stage, Some(res), &mut c).unwrap();
    // Second: -10 * 0.25 + (-131) * 0.5 = -68 -> -58.
    assert_eq!(c, [23, -58]);
}
}

/// Off ARMv7E-M there is no fused kernel: [`FusedGemm::new`] declines
/// even a GEMM it would cover there, so convolutions take [`gemm_i8`].
#[cfg(not(panoloc_arm_dsp))]
#[test]
fn fused_gemm_declines_off_arm_dsp() {
    let (bias, rq) = (
        [0i32; 4],
        [Requant {
            multiplier: 1 << 30,
            shift: -5,
        }; 4],
    );
    let stage = OutputStage {
        bias: &bias,
        requant: &rq,
        zero_point: 0,
        min: i8::MIN,
        max: i8::MAX,
    };
    let b = [1i8; 4 * 16];
    assert!(FusedGemm::new(16, 4, &b, &stage, &mut FusedScratch::new()).is_none());
}

#[test]
fn int8_gemm_rejects_bad_arguments() {
    let a = [1i8; 12];
    let b = [1i8; 20];
    let bias = [0i32; 5];
    let requant = [rq(1 << 30, -3); 5];
    let res_v = [0i8; 15];
    let stage = OutputStage {
        bias: &bias,
        requant: &requant,
        zero_point: 0,
        min: -128,
        max: 127,
    };
    let res = Residual {
        values: &res_v,
        zero_point: 0,
        requant: rq(1 << 30, 0),
    };
    let mut c = [0i8; 15];
    let mut c32 = [0i32; 15];
    let bad = Err(Error::BadGraph);
    type F = fn(
        usize,
        usize,
        usize,
        &[i8],
        &[i8],
        &OutputStage<'_>,
        Option<Residual<'_>>,
        &mut [i8],
    ) -> Result<()>;
    type G = fn(usize, usize, usize, &[i8], &[i8], &[i32], &mut [i32]) -> Result<()>;
    let fast: F = |m, k, n, a, b, s, r, c| gemm_i8(Kernels::detect(), m, k, n, a, b, s, r, c);
    for f in [fast, gemm_i8_reference as F] {
        assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(res), &mut c), Ok(()));
        assert_eq!(f(3, 4, 5, &a[..11], &b, &stage, None, &mut c), bad);
        assert_eq!(f(3, 4, 5, &a, &b[..19], &stage, None, &mut c), bad);
        assert_eq!(f(3, 4, 5, &a, &b, &stage, None, &mut c[..14]), bad);
        assert_eq!(f(4, 3, 5, &a, &b, &stage, None, &mut c), bad);
        let s = OutputStage {
            bias: &bias[..4],
            ..stage
        };
        assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
        let s = OutputStage {
            requant: &requant[..4],
            ..stage
        };
        assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
        let s = OutputStage {
            zero_point: 128,
            ..stage
        };
        assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
        let s = OutputStage {
            min: 5,
            max: 4,
            ..stage
        };
        assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
        let bad_rq = [rq(1 << 30, 31); 5];
        let s = OutputStage {
            requant: &bad_rq,
            ..stage
        };
        assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
        let neg_rq = [rq(-1, 0); 5];
        let s = OutputStage {
            requant: &neg_rq,
            ..stage
        };
        assert_eq!(f(3, 4, 5, &a, &b, &s, None, &mut c), bad);
        let r = Residual {
            values: &res_v[..14],
            ..res
        };
        assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(r), &mut c), bad);
        let r = Residual {
            zero_point: -129,
            ..res
        };
        assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(r), &mut c), bad);
        let r = Residual {
            requant: rq(1 << 30, -32),
            ..res
        };
        assert_eq!(f(3, 4, 5, &a, &b, &stage, Some(r), &mut c), bad);
        // Overflowing products.
        assert_eq!(f(usize::MAX, 2, 5, &a, &b, &stage, None, &mut c), bad);
        assert_eq!(f(1, usize::MAX, 5, &a, &b, &stage, None, &mut c), bad);
        assert_eq!(
            f(usize::MAX / 2 + 1, 0, 5, &[], &[], &stage, None, &mut []),
            bad
        );
    }
    let fast: G = |m, k, n, a, b, bias, c| gemm_i8_i32(Kernels::detect(), m, k, n, a, b, bias, c);
    for g in [fast, gemm_i8_i32_reference as G] {
        assert_eq!(g(3, 4, 5, &a, &b, &bias, &mut c32), Ok(()));
        assert_eq!(g(3, 4, 5, &a, &b, &bias[..4], &mut c32), bad);
        assert_eq!(g(3, 4, 5, &a[..11], &b, &bias, &mut c32), bad);
        assert_eq!(g(3, 4, 5, &a, &b, &bias, &mut c32[..14]), bad);
        assert_eq!(g(usize::MAX, 2, 5, &a, &b, &bias, &mut c32), bad);
        assert_eq!(g(2, usize::MAX, 5, &a, &b, &bias, &mut c32), bad);
        assert_eq!(g(usize::MAX / 2 + 1, 0, 5, &[], &[], &bias, &mut []), bad);
        assert_eq!(g(0, 0, 0, &[], &[], &[], &mut []), Ok(()));
    }
}

per_isa! {
fn int8_gemm_k_zero_is_bias_only(kernels) {
    let bias = [100i32, -7];
    let requant = [rq(1 << 30, 0); 2];
    let stage = OutputStage {
        bias: &bias,
        requant: &requant,
        zero_point: -5,
        min: -128,
        max: 127,
    };
    let mut c = [9i8; 4];
    gemm_i8(kernels, 2, 0, 2, &[], &[], &stage, None, &mut c).unwrap();
    assert_eq!(c, [45, -8, 45, -8]);
    let mut c32 = [0i32; 4];
    gemm_i8_i32(kernels, 2, 0, 2, &[], &[], &bias, &mut c32).unwrap();
    assert_eq!(c32, [100, -7, 100, -7]);
}
}
