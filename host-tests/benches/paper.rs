//! Host speed at paper size (512 x 1024 image, 4096 points), one thread, best
//! of 5 after a warm-up, on the set of `generate.py --paper --out target/paper`
//! (or `$PANOLOC_PAPER_DIR`). Compare with `time_reference.py` run in the same
//! session: `cargo bench -p host-tests --bench paper`. Int8 image blobs take
//! u8 RGB (as on a device).

use std::time::{Duration, Instant};

use host_tests::{image_inputs, paper_dir, point_inputs};
use panoloc::format::Precision;
use weights_tool::{convert, convert_int8, AlignedBytes, ImportOptions};

const OPTS: ImportOptions = ImportOptions {
    input_size: (512, 1024),
    points: 4096,
    no_attention: false,
};

fn best_of(reps: usize, mut f: impl FnMut()) -> Duration {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .min()
        .unwrap_or_default()
}

fn main() {
    let dir = paper_dir();
    if !dir.join("images.npy").exists() {
        eprintln!(
            "no paper-size set in {}: run generate.py --paper --out {} first",
            dir.display(),
            dir.display()
        );
        return;
    }
    let image = image_inputs(&dir.join("images.npy")).unwrap().remove(0);
    let points = point_inputs(&dir.join("points.npy")).unwrap().remove(0);
    let cases = [
        ("image_resnet", "image_resnet.pth.tar"),
        ("image_scnn", "image_scnn.pth.tar"),
        ("image_ae_resnet", "image_ae_resnet.pth.tar"),
        ("image_ae_spherical", "image_ae_spherical.pth.tar"),
        ("point_plain", "point_plain.ckpt"),
        ("point_ae", "point_ae.ckpt"),
    ];
    for (name, ckpt) in cases {
        for precision in [Precision::F32, Precision::F16, Precision::Int8] {
            let ckpt = dir.join(ckpt);
            let blob = if precision == Precision::Int8 {
                // Calibrated on the benchmark's own input: enough for timing.
                let calib = if name.starts_with("image") {
                    &image
                } else {
                    &points
                };
                convert_int8(
                    &ckpt,
                    &OPTS,
                    std::slice::from_ref(calib),
                    name.starts_with("image"),
                )
                .unwrap()
                .0
            } else {
                convert(&ckpt, &OPTS, precision).unwrap().0
            };
            let blob = AlignedBytes::new(&blob);
            let model = panoloc::Model::from_blob(blob.bytes()).unwrap();
            let mut arena = vec![0u8; model.arena_bytes()];
            let mut out = vec![0.0; model.descriptor_len()];
            let rgb = weights_tool::inputs::denormalize_rgb(&image);
            let time = best_of(5, || {
                let r = if model.header().u8_input {
                    model.embed_image_u8(&rgb, &mut arena, &mut out)
                } else if name.starts_with("image") {
                    model.embed_image(&image, &mut arena, &mut out)
                } else {
                    model.embed_points(&points, &mut arena, &mut out)
                };
                r.unwrap();
            });
            println!("{name} {precision:?}: {:.3} s", time.as_secs_f64());
        }
    }
}
