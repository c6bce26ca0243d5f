extern crate std;

use super::*;
use half::f16;

use crate::kernels::isa::per_isa;
use crate::kernels::test_rng::Rng;

const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (3, 5, 7),
    (17, 33, 65),
    (4, 1, 129),
    (1, 300, 37),
    (1, 7, 256),
    (2, 3, 4),
    (6, 64, 32),
    (7, 65, 33),
    (13, 130, 8),
    (5, 257, 17),
    (12, 9, 48),
    (31, 200, 70),
    (300, 27, 24),
    (2, 1000, 3),
    (40, 3, 1),
    (0, 3, 4),
    (3, 0, 4),
    (3, 4, 0),
];

/// Runs `gemm` and `gemm_reference` on the same random data and compares
/// them with a tolerance relative to `sum |a*b| + |bias| + |residual|`.
fn check_case<W: Weight>(kernels: Kernels, m: usize, k: usize, n: usize, b: &[W], rng: &mut Rng) {
    let mut a = [0.0f32; 16384];
    let mut bias = [0.0f32; 2048];
    let mut res = [0.0f32; 16384];
    let a = &mut a[..m * k];
    let bias = &mut bias[..n];
    let res = &mut res[..m * n];
    rng.fill(a);
    rng.fill(bias);
    rng.fill(res);
    for act in [Act::None, Act::Relu, Act::Sigmoid] {
        for (use_bias, use_res) in [(false, false), (true, false), (false, true), (true, true)] {
            let bias = use_bias.then_some(&bias[..]);
            let res = use_res.then_some(&res[..]);
            let mut c = [f32::NAN; 16384];
            let mut r = [f32::NAN; 16384];
            let c = &mut c[..m * n];
            let r = &mut r[..m * n];
            gemm(kernels, m, k, n, a, b, bias, res, act, c).unwrap();
            gemm_reference(m, k, n, a, b, bias, res, act, r).unwrap();
            for i in 0..m {
                for j in 0..n {
                    let mut scale: f32 = (0..k)
                        .map(|kk| (a[i * k + kk] * b[kk * n + j].to_f32()).abs())
                        .sum();
                    scale +=
                        bias.map_or(0.0, |v| v[j].abs()) + res.map_or(0.0, |v| v[i * n + j].abs());
                    let (x, y) = (c[i * n + j], r[i * n + j]);
                    if !kernels.fused() {
                        // Separate multiply and add in the reference's
                        // order: the same bits.
                        assert!(
                            x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                            "{kernels:?} m={m} k={k} n={n} act={act:?} bias={use_bias} res={use_res} [{i}][{j}]: {x} vs {y}"
                        );
                    }
                    assert!(
                        (x - y).abs() <= 1e-5 * scale.max(1e-3),
                        "{kernels:?} m={m} k={k} n={n} act={act:?} bias={use_bias} res={use_res} [{i}][{j}]: {x} vs {y}"
                    );
                }
            }
        }
    }
}

per_isa! {
/// Fused variants within `1e-5` of `sum |a * b| + |bias| + |residual|`
/// of the reference; reproducible ones bit-identical to it.
fn gemm_matches_reference_f32_and_f16(kernels) {
    let mut rng = Rng(0x9e37_79b9);
    for &(m, k, n) in SHAPES {
        let mut b = [0.0f32; 16384];
        let b = &mut b[..k * n];
        rng.fill(b);
        for kernels in [kernels, kernels.reproducible()] {
            check_case(kernels, m, k, n, b, &mut rng);
        }
        let mut b16 = [f16::ZERO; 16384];
        let b16 = &mut b16[..k * n];
        b16.iter_mut()
            .zip(b.iter())
            .for_each(|(h, x)| *h = f16::from_f32(*x));
        for kernels in [kernels, kernels.reproducible()] {
            check_case(kernels, m, k, n, b16, &mut rng);
        }
    }
}
}

per_isa! {
fn gemm_large_shapes(kernels) {
    // Several k blocks, several m blocks (MC), all panel widths, row and
    // column tails, and the `n >= 1024` blocking.
    let mut rng = Rng(12345);
    for &(m, k, n) in &[
        (260usize, 31usize, 29usize),
        (9, 700, 11),
        (1, 8000, 1),
        (14, 5, 1030),
        (25, 300, 40),
        (97, 129, 50),
        (3, 150, 1025),
    ] {
        let mut b = std::vec![0.0f32; k * n];
        let b = &mut b[..];
        rng.fill(b);
        for kernels in [kernels, kernels.reproducible()] {
            check_case(kernels, m, k, n, b, &mut rng);
        }
    }
}
}

#[test]
fn gemm_f16_conversion_is_exact() {
    for bits in 0..=u16::MAX {
        let h = f16::from_bits(bits);
        let (x, y) = (h.to_f32(), Weight::to_f32(h));
        assert!(
            x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
            "{bits:#x}"
        );
    }
}

#[test]
fn gemm_rejects_bad_lengths() {
    let a = [1.0f32; 12];
    let b = [1.0f32; 20];
    let bias = [0.0f32; 5];
    let res = [0.0f32; 15];
    let mut c = [0.0f32; 15];
    type F = fn(
        usize,
        usize,
        usize,
        &[f32],
        &[f32],
        Option<&[f32]>,
        Option<&[f32]>,
        Act,
        &mut [f32],
    ) -> Result<()>;
    let fast: F = |m, k, n, a, b, bias, res, act, c| {
        gemm::<f32>(Kernels::detect(), m, k, n, a, b, bias, res, act, c)
    };
    for f in [fast, gemm_reference::<f32> as F] {
        assert_eq!(
            f(3, 4, 5, &a, &b, Some(&bias), Some(&res), Act::Relu, &mut c),
            Ok(())
        );
        let bad = Err(Error::BadGraph);
        assert_eq!(f(3, 4, 5, &a[..11], &b, None, None, Act::None, &mut c), bad);
        assert_eq!(f(3, 4, 5, &a, &b[..19], None, None, Act::None, &mut c), bad);
        assert_eq!(
            f(3, 4, 5, &a, &b, Some(&bias[..4]), None, Act::None, &mut c),
            bad
        );
        assert_eq!(
            f(3, 4, 5, &a, &b, None, Some(&res[..14]), Act::None, &mut c),
            bad
        );
        assert_eq!(f(3, 4, 5, &a, &b, None, None, Act::None, &mut c[..14]), bad);
        assert_eq!(f(4, 3, 5, &a, &b, None, None, Act::None, &mut c), bad);
        // Overflowing products.
        assert_eq!(
            f(usize::MAX, 2, 1, &a, &b, None, None, Act::None, &mut c),
            bad
        );
        assert_eq!(
            f(1, usize::MAX, 2, &a, &b, None, None, Act::None, &mut c),
            bad
        );
        assert_eq!(
            f(2, 1, usize::MAX, &a, &b, None, None, Act::None, &mut c),
            bad
        );
        assert_eq!(
            f(
                usize::MAX / 2 + 1,
                0,
                2,
                &[],
                &[],
                None,
                None,
                Act::None,
                &mut []
            ),
            bad
        );
        assert_eq!(f(0, 0, 0, &[], &[], None, None, Act::None, &mut []), Ok(()));
    }
}

per_isa! {
fn gemm_k_zero_is_epilogue_only(kernels) {
    let bias = [1.0f32, -2.0];
    let res = [0.5f32, 0.5, 3.0, -4.0];
    let mut c = [9.0f32; 4];
    gemm::<f32>(
        kernels,
        2,
        0,
        2,
        &[],
        &[],
        Some(&bias),
        Some(&res),
        Act::Relu,
        &mut c,
    )
    .unwrap();
    assert_eq!(c, [1.5, 0.0, 4.0, 0.0]);
}
}
