//! Host speed at paper size (512 x 1024 image, 4096 points), one thread, best
//! of 5 after a warm-up, on the set of `generate.py --paper --out target/paper`
//! (or `$PANOLOC_PAPER_DIR`). Compare with `time_reference.py` run in the same
//! session: `cargo bench -p host-tests --bench paper`. Int8 image blobs take
//! u8 RGB (as on a device).
//!
//! `PANOLOC_BENCH=point_ae:Int8` runs only the cases whose `name:Precision`
//! label contains that string (several filters separated by commas);
//! `PANOLOC_BENCH_OPS=1` also prints the best time of every op (float-input
//! blobs only), `PANOLOC_BENCH_REPS` sets the number of timed runs (5),
//! `PANOLOC_ISA` forces a kernel variant (an `Isa::name`, e.g. `portable`;
//! default the fastest this CPU has).

use std::time::{Duration, Instant};

use host_tests::{image_inputs, paper_dir, point_inputs};
use panoloc::format::Precision;
use weights_tool::{convert, convert_int8, AlignedBytes, ImportOptions};

const OPTS: ImportOptions = ImportOptions {
    input_size: (512, 1024),
    points: 4096,
    no_attention: false,
    max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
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

/// Short name of an opcode.
fn op_name(code: u32) -> &'static str {
    use panoloc::graph::opcode::*;
    match code {
        CONV => "conv",
        MAX_POOL => "max_pool",
        DENSE => "dense",
        TRANSFORM => "transform",
        MAX_ROWS => "max_rows",
        SQUEEZE_EXCITE => "squeeze_excite",
        NETVLAD => "netvlad",
        GATING => "gating",
        CONV_I8 => "conv_i8",
        MAX_POOL_I8 => "max_pool_i8",
        DENSE_I8 => "dense_i8",
        MAX_ROWS_I8 => "max_rows_i8",
        QUANTIZE => "quantize",
        DEQUANTIZE => "dequantize",
        GATING_I8 => "gating_i8",
        SQUEEZE_EXCITE_I8 => "squeeze_excite_i8",
        NETVLAD_I8 => "netvlad_i8",
        _ => "?",
    }
}

/// Best time of every op of `model` on `input` over `reps` traced runs.
fn per_op(model: &panoloc::Model<'_>, input: &[f32], reps: usize) {
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut out = vec![0.0; model.descriptor_len()];
    let ops = model.graph().len();
    let mut best = vec![f64::INFINITY; ops];
    for _ in 0..reps + 1 {
        let mut last = Instant::now();
        model
            .embed_traced(input, &mut arena, &mut out, |i, _| {
                let now = Instant::now();
                best[i] = best[i].min((now - last).as_secs_f64());
                last = now;
            })
            .unwrap();
    }
    for (i, t) in best.iter().enumerate() {
        let r = model.graph().record(i).unwrap().0;
        let dims: Vec<String> = r[6..10]
            .iter()
            .filter(|&&d| d != 0)
            .map(u32::to_string)
            .collect();
        println!(
            "  op {i:>2} {:<14} {:<16} {:>8.3} ms",
            op_name(r[0]),
            dims.join("x"),
            t * 1e3
        );
    }
    println!("  sum of best ops {:.3} ms", best.iter().sum::<f64>() * 1e3);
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
            let mut model = panoloc::Model::from_blob(blob.bytes()).unwrap();
            if let Ok(name) = std::env::var("PANOLOC_ISA") {
                let isa = panoloc::Isa::from_name(&name).expect("PANOLOC_ISA: a variant name");
                model = model
                    .with_isa(isa)
                    .expect("PANOLOC_ISA: a supported variant");
            }
            let mut arena = vec![0u8; model.arena_bytes()];
            let mut out = vec![0.0; model.descriptor_len()];
            let rgb = weights_tool::inputs::denormalize_rgb(&image);
            let time = best_of(reps, || {
                let r = if model.header().u8_input {
                    model.embed_image_u8(&rgb, &mut arena, &mut out)
                } else if name.starts_with("image") {
                    model.embed_image(&image, &mut arena, &mut out)
                } else {
                    model.embed_points(&points, &mut arena, &mut out)
                };
                r.unwrap();
            });
            println!(
                "{name} {precision:?}: {:.3} s ({})",
                time.as_secs_f64(),
                model.isa().name()
            );
            if ops && !model.header().u8_input {
                let input = if name.starts_with("image") {
                    &image
                } else {
                    &points
                };
                per_op(&model, input, reps);
            }
        }
    }
}
