//! The paper-size check (512 x 1024 images, 4096 points, full widths), run on
//! demand: generate the set with `python3 host-tests/reference/generate.py
//! --paper --out target/paper`, then `cargo test --release -p host-tests
//! --test paper -- --ignored --nocapture`.

use host_tests::{agreement, image_inputs, paper_dir, point_inputs, read_f32};
use panoloc::format::Precision;
use weights_tool::{convert, embed_all, AlignedBytes, ConvertOptions, EmbedOptions, ImportOptions};

const OPTS: ImportOptions = ImportOptions {
    input_size: (512, 1024),
    points: 4096,
    no_attention: false,
    max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
    normalisation: weights_tool::io::inputs::REFERENCE_NORMALISATION,
};

#[test]
#[ignore = "needs the paper-size set from generate.py --paper (about 900 MB)"]
fn paper_size_matches_pytorch() {
    let dir = paper_dir();
    let images = image_inputs(&dir.join("images.npy")).unwrap();
    let points = point_inputs(&dir.join("points.npy")).unwrap();
    let cases = [
        ("image_resnet.pth.tar", "expected_image_resnet.npy", &images),
        ("image_scnn.pth.tar", "expected_image_scnn.npy", &images),
        (
            "image_ae_resnet.pth.tar",
            "expected_image_ae_resnet.npy",
            &images,
        ),
        (
            "image_ae_spherical.pth.tar",
            "expected_image_ae_spherical.npy",
            &images,
        ),
        ("point_plain.ckpt", "expected_point_plain.npy", &points),
        ("point_ae.ckpt", "expected_point_ae.npy", &points),
    ];
    for (ckpt, expected, inputs) in cases {
        let (_, want) = read_f32(&dir.join(expected)).unwrap();
        for (precision, limit) in [(Precision::F32, 1e-4), (Precision::F16, 1e-2)] {
            let (blob, stats, _) =
                convert(&dir.join(ckpt), &ConvertOptions::float(OPTS, precision)).unwrap();
            let got =
                embed_all(&AlignedBytes::new(&blob), inputs, &EmbedOptions::default()).unwrap();
            let a = agreement(&got, &want, want.len() / inputs.len());
            println!(
                "{ckpt} {precision:?}: max relative L2 {:.2e}, error/nearest {:.2e}; blob {} B, arena {} B (live peak {} B)",
                a.max_rel_l2, a.max_rel_to_nearest, stats.blob_bytes, stats.arena_bytes, stats.peak_live_bytes
            );
            assert!(a.max_rel_l2 <= limit, "{ckpt} {precision:?}: {a:?}");
        }
        // Int8, calibrated on the same inputs (the paper set has two): figures
        // only, since these checkpoints are untrained (far more sensitive to
        // quantization than trained ones); the int8 accuracy target is
        // asserted on the trained small goldens (`tests/int8.rs`).
        let (blob, stats, _) = convert(
            &dir.join(ckpt),
            &ConvertOptions {
                u8_input: ckpt.starts_with("image"),
                ..ConvertOptions::int8(OPTS, inputs)
            },
        )
        .unwrap();
        let got = embed_all(&AlignedBytes::new(&blob), inputs, &EmbedOptions::default()).unwrap();
        let d = want.len() / inputs.len();
        let cos: Vec<f32> = got
            .chunks_exact(d)
            .zip(want.chunks_exact(d))
            .map(|(g, w)| {
                g.iter().zip(w).map(|(x, y)| x * y).sum::<f32>()
                    / (host_tests::norm(g) * host_tests::norm(w))
            })
            .collect();
        println!(
            "{ckpt} Int8: cosine to PyTorch {cos:?}; blob {} B, arena {} B (live peak {} B)",
            stats.blob_bytes, stats.arena_bytes, stats.peak_live_bytes
        );
    }
}
