//! Golden tests: the committed reference checkpoints, converted by the real
//! weights-tool code and run by panoloc, must reproduce PyTorch's descriptors.

use host_tests::{agreement, golden, read_f32, Agreement};
use panoloc::format::Precision;
use weights_tool::{convert, embed_all, AlignedBytes, ConvertOptions, EmbedOptions, ImportOptions};

const OPTS: ImportOptions = host_tests::GOLDEN_OPTS;

fn image_inputs() -> Vec<Vec<f32>> {
    host_tests::image_inputs(&golden("images.npy")).unwrap()
}

fn point_inputs() -> Vec<Vec<f32>> {
    host_tests::point_inputs(&golden("points.npy")).unwrap()
}

fn check(
    checkpoint: &str,
    expected: &str,
    inputs: &[Vec<f32>],
    precision: Precision,
    rel: f32,
    to_nearest: f32,
) -> Agreement {
    let (blob, _, _) =
        convert(&golden(checkpoint), &ConvertOptions::float(OPTS, precision)).unwrap();
    let got = embed_all(&AlignedBytes::new(&blob), inputs, &EmbedOptions::default()).unwrap();
    let (shape, want) = read_f32(&golden(expected)).unwrap();
    assert_eq!(
        got.len(),
        want.len(),
        "{checkpoint}: descriptor count x size"
    );
    let a = agreement(&got, &want, shape[1]);
    println!("{checkpoint} {precision:?}: {a:?}");
    assert!(
        a.separation > 0.1,
        "{checkpoint}: golden descriptors are not distinct enough: {a:?}"
    );
    assert!(
        a.max_rel_l2 <= rel,
        "{checkpoint} {precision:?}: relative L2 error {} > {rel}",
        a.max_rel_l2
    );
    assert!(
        a.max_rel_to_nearest <= to_nearest,
        "{checkpoint} {precision:?}: error / nearest distance {} > {to_nearest}",
        a.max_rel_to_nearest
    );
    a
}

macro_rules! golden_tests {
    ($($name:ident: $ckpt:literal, $expected:literal, $inputs:ident;)*) => {
        $(
            mod $name {
                use super::*;
                #[test]
                fn f32_matches_pytorch() {
                    check($ckpt, $expected, &$inputs(), Precision::F32, 1e-4, 1e-3);
                }
                #[test]
                fn f16_matches_pytorch() {
                    check($ckpt, $expected, &$inputs(), Precision::F16, 1e-2, 2e-2);
                }
            }
        )*
    };
}

golden_tests! {
    image_resnet: "image_resnet.pth.tar", "expected_image_resnet.npy", image_inputs;
    image_scnn: "image_scnn.pth.tar", "expected_image_scnn.npy", image_inputs;
    image_ae_resnet: "image_ae_resnet.pth.tar", "expected_image_ae_resnet.npy", image_inputs;
    image_ae_spherical: "image_ae_spherical.pth.tar", "expected_image_ae_spherical.npy", image_inputs;
    image_scnn_safetensors: "image_scnn.safetensors", "expected_image_scnn.npy", image_inputs;
    point_plain: "point_plain.ckpt", "expected_point_plain.npy", point_inputs;
    point_ae: "point_ae.ckpt", "expected_point_ae.npy", point_inputs;
}

#[test]
fn preprocessing_matches_the_reference_bit_for_bit() {
    let (shape, want) = read_f32(&golden("image_inputs.npy")).unwrap();
    let got: Vec<f32> = image_inputs()[..shape[0]].concat();
    assert_eq!(shape[1..], [3, 64, 128]);
    assert_eq!(got.len(), want.len());
    let differing = got
        .iter()
        .zip(&want)
        .filter(|(a, b)| a.to_bits() != b.to_bits())
        .count();
    assert_eq!(
        differing, 0,
        "{differing} preprocessed values differ from torchvision's"
    );
}
