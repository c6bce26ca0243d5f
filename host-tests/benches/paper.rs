//! Host speed at paper size (512 x 1024 image, 4096 points), one thread, best
//! (and median) of 5 after a warm-up, on the set of `generate.py --paper --out
//! target/paper` (or `$PANOLOC_PAPER_DIR`), timed by `weights_tool::bench` (the
//! code of `weights-tool bench`) on the set's first image and cloud. Compare
//! the best times with `time_reference.py` run in the same session: `cargo
//! bench -p host-tests --bench paper`. Int8 image blobs take u8 RGB (as on a
//! device).
//!
//! `PANOLOC_BENCH=point_ae:Int8` runs only the cases whose `name:Precision`
//! label contains that string (several filters separated by commas);
//! `PANOLOC_BENCH_OPS=1` also prints the best time of every op,
//! `PANOLOC_BENCH_REPS` sets the number of timed runs (5), `PANOLOC_ISA`
//! forces a kernel variant (an `Isa::name`, e.g. `portable`; default the
//! fastest this CPU has).

use host_tests::{image_inputs, paper_dir, point_inputs};
use panoloc::format::Precision;
use weights_tool::bench::{self, Input};
use weights_tool::{convert, AlignedBytes, ConvertOptions, ImportOptions};

const OPTS: ImportOptions = ImportOptions {
    input_size: (512, 1024),
    points: 4096,
    no_attention: false,
    max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
    normalisation: weights_tool::io::inputs::REFERENCE_NORMALISATION,
};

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
    let filters: Vec<String> = std::env::var("PANOLOC_BENCH")
        .unwrap_or_default()
        .split(',')
        .filter(|f| !f.is_empty())
        .map(str::to_owned)
        .collect();
    let ops = std::env::var_os("PANOLOC_BENCH_OPS").is_some();
    let reps: usize = std::env::var("PANOLOC_BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let isa = std::env::var("PANOLOC_ISA")
        .ok()
        .map(|name| panoloc::Isa::from_name(&name).expect("PANOLOC_ISA: a variant name"));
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
            let label = format!("{name}:{precision:?}");
            if !filters.is_empty() && !filters.iter().any(|f| label.contains(f.as_str())) {
                continue;
            }
            let ckpt = dir.join(ckpt);
            let tensor = if name.starts_with("image") {
                &image
            } else {
                &points
            };
            let blob = if precision == Precision::Int8 {
                // Calibrated on the benchmark's own input: enough for timing.
                convert(
                    &ckpt,
                    &ConvertOptions {
                        u8_input: name.starts_with("image"),
                        ..ConvertOptions::int8(OPTS, std::slice::from_ref(tensor))
                    },
                )
                .unwrap()
                .0
            } else {
                convert(&ckpt, &ConvertOptions::float(OPTS, precision))
                    .unwrap()
                    .0
            };
            let blob = AlignedBytes::new(&blob);
            let model = panoloc::Model::from_blob(blob.bytes()).unwrap();
            let options = bench::Options {
                iters: reps,
                per_op: ops,
                isa,
                ..bench::Options::default()
            };
            let r = bench::run(&blob, Some(&Input::for_blob(&model, tensor)), &options).unwrap();
            println!(
                "{name} {precision:?}: {:.3} s (median {:.3} s; {:.2} GMAC/s at the best; {})",
                r.latency_min_s,
                r.latency_median_s,
                r.macs as f64 / r.latency_min_s * 1e-9,
                r.kernel
            );
            if let Some(ops) = &r.ops {
                for o in ops {
                    println!(
                        "  op {:>2} {:<28} {:<18} {:>9.3} ms",
                        o.index,
                        o.op,
                        format!("{:?}", o.output),
                        o.min_s * 1e3
                    );
                }
                let sum: f64 = ops.iter().map(|o| o.min_s).sum();
                println!("  sum of best ops {:.3} ms", sum * 1e3);
            }
        }
    }
}
