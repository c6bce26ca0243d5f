//! Golden tests of the demo models (trained on the demo world by
//! `host-tests/reference/train_demo.py`): the bundled checkpoints, converted
//! by the real weights-tool code and run by panoloc, must reproduce PyTorch's
//! descriptors of a few held-out world inputs, in f32 and in int8 (the image
//! blob taking raw u8 RGB, as the main job and the firmware run it).

use std::path::{Path, PathBuf};

use host_tests::{agreement, golden, image_inputs, point_inputs, read_f32};
use panoloc::format::Precision;
use weights_tool::{convert, embed_all, AlignedBytes, ConvertOptions, EmbedOptions, ImportOptions};

/// The trained runs: an image branch and the point branch trained with it.
const RUNS: [&str; 2] = ["ae_spherical", "resnet"];

fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../examples/demo-world/models")
        .join(name)
}

fn demo(name: &str) -> PathBuf {
    golden("demo").join(name)
}

/// Input size and point count of the demo models, from the inputs' shapes.
fn options() -> ImportOptions {
    let (shape, _) = host_tests::read_u8(&demo("images.npy")).unwrap();
    let (pshape, _) = read_f32(&demo("points.npy")).unwrap();
    ImportOptions {
        input_size: (shape[1], shape[2]),
        points: pshape[1],
        no_attention: false,
        max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
        normalisation: weights_tool::io::inputs::REFERENCE_NORMALISATION,
    }
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    dot / (host_tests::norm(a) * host_tests::norm(b))
}

/// Checks `checkpoint` at `precision` against PyTorch's `expected` and
/// returns the smallest cosine.
fn check(checkpoint: &str, expected: &str, image: bool, precision: Precision) -> f32 {
    let opts = options();
    let (inputs, calib) = if image {
        (
            image_inputs(&demo("images.npy")).unwrap(),
            image_inputs(&demo("calib_images.npy")).unwrap(),
        )
    } else {
        (
            point_inputs(&demo("points.npy")).unwrap(),
            point_inputs(&demo("calib_points.npy")).unwrap(),
        )
    };
    let path = model(checkpoint);
    let (blob, _, _) = match precision {
        Precision::Int8 => convert(
            &path,
            &ConvertOptions {
                u8_input: image,
                ..ConvertOptions::int8(opts, &calib)
            },
        )
        .unwrap(),
        _ => convert(&path, &ConvertOptions::float(opts, precision)).unwrap(),
    };
    let got = embed_all(&AlignedBytes::new(&blob), &inputs, &EmbedOptions::default()).unwrap();
    let (shape, want) = read_f32(&demo(expected)).unwrap();
    assert_eq!(
        got.len(),
        want.len(),
        "{checkpoint}: descriptor count x size"
    );
    let a = agreement(&got, &want, shape[1]);
    let min_cos = got
        .chunks_exact(shape[1])
        .zip(want.chunks_exact(shape[1]))
        .map(|(g, w)| cosine(g, w))
        .fold(f32::INFINITY, f32::min);
    println!("{checkpoint} {precision:?}: {a:?}, min cosine {min_cos:.4}");
    assert!(
        a.separation > 0.1,
        "{checkpoint}: golden descriptors are not distinct enough: {a:?}"
    );
    if precision == Precision::F32 {
        assert!(
            a.max_rel_l2 <= 1e-4,
            "{checkpoint}: f32 relative L2 error {} > 1e-4",
            a.max_rel_l2
        );
    }
    min_cos
}

#[test]
fn demo_models_f32_match_pytorch() {
    for run in RUNS {
        check(
            &format!("image_{run}.pth.tar"),
            &format!("expected_image_{run}.npy"),
            true,
            Precision::F32,
        );
        check(
            &format!("point_{run}.ckpt"),
            &format!("expected_point_{run}.npy"),
            false,
            Precision::F32,
        );
    }
}

/// The int8 blobs (raw u8 RGB input for images) against PyTorch: the bar of
/// the small goldens' int8 tests, a smallest cosine of 0.98.
#[test]
fn demo_models_int8_agree_with_pytorch() {
    for run in RUNS {
        let image = check(
            &format!("image_{run}.pth.tar"),
            &format!("expected_image_{run}.npy"),
            true,
            Precision::Int8,
        );
        let points = check(
            &format!("point_{run}.ckpt"),
            &format!("expected_point_{run}.npy"),
            false,
            Precision::Int8,
        );
        assert!(image >= 0.98, "{run}: int8 image min cosine {image:.4}");
        assert!(points >= 0.98, "{run}: int8 points min cosine {points:.4}");
    }
}
