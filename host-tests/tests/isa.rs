//! Kernel variants at the model level: the committed small int8 models give
//! bit-identical descriptors under every variant this CPU supports, the f32
//! ones agree within rounding (bit-identical with reproducible float
//! kernels), a variant the CPU lacks is refused, and int8 conversion writes
//! the same blob whichever variant it is asked to run.

use host_tests::{distance, golden, image_inputs, norm, point_inputs};
use panoloc::format::Precision;
use panoloc::{Error, Isa, Kernels, Model};
use weights_tool::{convert, embed_all, AlignedBytes, ConvertOptions, EmbedOptions, ImportOptions};

const OPTS: ImportOptions = host_tests::GOLDEN_OPTS;
const CALIBRATION: usize = 24;
/// The int8 models and whether their blob takes raw u8 RGB.
const INT8: [(&str, bool); 4] = [
    ("image_ae_spherical.pth.tar", false),
    ("image_ae_spherical.pth.tar", true),
    ("image_resnet.pth.tar", false),
    ("point_ae.ckpt", false),
];
const F32: [&str; 2] = ["image_ae_spherical.pth.tar", "point_plain.ckpt"];

fn is_image(checkpoint: &str) -> bool {
    checkpoint.starts_with("image")
}

fn test_inputs(checkpoint: &str) -> Vec<Vec<f32>> {
    if is_image(checkpoint) {
        image_inputs(&golden("images.npy")).unwrap()
    } else {
        point_inputs(&golden("points.npy")).unwrap()
    }
}

fn calibration(checkpoint: &str) -> Vec<Vec<f32>> {
    let mut all = if is_image(checkpoint) {
        image_inputs(&golden("extra_images.npy")).unwrap()
    } else {
        point_inputs(&golden("extra_points.npy")).unwrap()
    };
    all.truncate(CALIBRATION);
    all
}

fn int8_blob(checkpoint: &str, u8_input: bool, kernels: Kernels) -> Vec<u8> {
    let calib = calibration(checkpoint);
    convert(
        &golden(checkpoint),
        &ConvertOptions {
            u8_input,
            kernels,
            ..ConvertOptions::int8(OPTS, &calib)
        },
    )
    .unwrap()
    .0
}

fn embed(blob: &AlignedBytes, inputs: &[Vec<f32>], kernels: Kernels) -> Vec<f32> {
    embed_all(
        blob,
        inputs,
        &EmbedOptions {
            kernels,
            ..EmbedOptions::default()
        },
    )
    .unwrap()
}

/// The variants this CPU supports, printing the ones it lacks (their checks
/// are skipped).
fn variants() -> Vec<Kernels> {
    for isa in Isa::ALL {
        if !isa.is_supported() {
            println!("skipped: this CPU does not support {}", isa.name());
        }
    }
    Kernels::supported().collect()
}

#[test]
fn int8_descriptors_are_bit_identical_under_every_variant() {
    let variants = variants();
    for (checkpoint, u8_input) in INT8 {
        let blob = AlignedBytes::new(&int8_blob(checkpoint, u8_input, Kernels::detect()));
        let inputs = test_inputs(checkpoint);
        let want = embed(&blob, &inputs, Kernels::PORTABLE);
        assert!(want.iter().all(|v| v.is_finite()));
        for &kernels in &variants {
            let got = embed(&blob, &inputs, kernels);
            let same = got
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "{checkpoint} (u8 input {u8_input}): {} differs from portable",
                kernels.isa().name()
            );
            println!(
                "{checkpoint} (u8 input {u8_input}): {} bit-identical",
                kernels.isa().name()
            );
        }
    }
}

/// f32 blobs: every variant within `1e-5` (relative L2) of the portable
/// descriptors (they differ only by fused multiply-adds), and bit-identical
/// to them with reproducible float kernels.
#[test]
fn f32_descriptors_agree_under_every_variant() {
    let variants = variants();
    for checkpoint in F32 {
        let (blob, _, _) = convert(
            &golden(checkpoint),
            &ConvertOptions::float(OPTS, Precision::F32),
        )
        .unwrap();
        let blob = AlignedBytes::new(&blob);
        let inputs = test_inputs(checkpoint);
        let want = embed(&blob, &inputs, Kernels::PORTABLE);
        let d = want.len() / inputs.len();
        for &kernels in &variants {
            let got = embed(&blob, &inputs, kernels);
            let worst = got
                .chunks_exact(d)
                .zip(want.chunks_exact(d))
                .map(|(a, b)| distance(a, b) / norm(b))
                .fold(0.0f32, f32::max);
            println!(
                "{checkpoint}: {} max relative L2 vs portable {worst:.2e}",
                kernels.isa().name()
            );
            assert!(worst <= 1e-5, "{checkpoint}: {:?} {worst}", kernels.isa());
            let exact = embed(&blob, &inputs, kernels.reproducible());
            assert!(
                exact
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{checkpoint}: reproducible {} differs from portable",
                kernels.isa().name()
            );
        }
    }
}

#[test]
fn with_isa_accepts_exactly_the_supported_variants() {
    let (blob, _, _) = convert(
        &golden(F32[1]),
        &ConvertOptions::float(OPTS, Precision::F32),
    )
    .unwrap();
    let blob = AlignedBytes::new(&blob);
    let model = Model::from_blob(blob.bytes()).unwrap();
    assert_eq!(model.isa(), Isa::detect());
    for isa in Isa::ALL {
        match model.with_isa(isa) {
            Ok(m) => {
                assert!(isa.is_supported(), "{isa:?}");
                assert_eq!(m.isa(), isa);
            }
            Err(e) => {
                assert!(!isa.is_supported(), "{isa:?}");
                assert_eq!(e, Error::UnsupportedIsa);
            }
        }
    }
}

/// Conversion is reproducible: asked to run the fastest variant or the
/// portable one, it writes the same bytes (calibration runs the variant's
/// reproducible float kernels).
#[test]
fn int8_conversion_is_the_same_under_every_variant() {
    let fastest = Kernels::detect();
    println!("fastest variant: {}", fastest.isa().name());
    for (checkpoint, u8_input) in [INT8[1], INT8[3]] {
        let portable = int8_blob(checkpoint, u8_input, Kernels::PORTABLE);
        let fast = int8_blob(checkpoint, u8_input, fastest);
        let differing = portable.iter().zip(&fast).filter(|(a, b)| a != b).count();
        assert!(
            portable.len() == fast.len() && differing == 0,
            "{checkpoint}: {} of {} bytes differ",
            differing,
            portable.len()
        );
    }
}
