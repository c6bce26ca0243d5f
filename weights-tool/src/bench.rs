//! `bench`: how fast a blob runs on this machine: latency (min and median
//! over timed runs after a warm-up), multiply-accumulates per second, the
//! kernel variant, arena and flash bytes; optionally the time of every op.
//! Needs no data set: [`Input::synthetic`] makes an input of the kind the blob
//! takes. `cargo bench -p host-tests --bench paper` runs the same code on the
//! paper-size models.

use std::sync::Barrier;
use std::time::{Duration, Instant};

use anyhow::{anyhow, ensure, Result};
use panoloc::format::Precision;
use panoloc::{Branch, Model};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::{inspect, AlignedBytes, RunLimits};

/// One input, in the form the blob's `embed_*` function takes.
#[derive(Clone, Debug, PartialEq)]
pub enum Input {
    /// Normalised f32: an image `[3][H][W]` (CHW) or points `[N][3]`.
    F32(Vec<f32>),
    /// Raw u8 RGB, HWC, for u8-input image blobs.
    U8(Vec<u8>),
}

impl Input {
    /// A deterministic pseudo-random input for `model`: for images, uniform
    /// u8 pixels (given as they are to a u8-input blob, normalised with the
    /// blob's normalisation otherwise); for points, `N` points uniform in the
    /// cube [-1, 1]^3 (a normalised sub-map's range).
    pub fn synthetic(model: &Model) -> Input {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
        let header = model.header();
        let [a, b, c] = header.input_dims;
        match header.branch {
            Branch::Image => {
                let rgb: Vec<u8> = (0..a * b * c).map(|_| rng.gen()).collect();
                if header.u8_input {
                    Input::U8(rgb)
                } else {
                    let norm = crate::io::inputs::blob_normalisation(model);
                    Input::F32(crate::io::inputs::normalize_rgb(&rgb, b, c, &norm))
                }
            }
            Branch::Points => Input::F32((0..a * 3).map(|_| rng.gen_range(-1.0..1.0)).collect()),
        }
    }

    /// `tensor` (a normalised image `[3][H][W]` or points `[N][3]`, as the
    /// input readers return them) in the form `model` takes: u8 RGB for a
    /// u8-input blob (exact for tensors made from u8 pixels with the blob's
    /// normalisation).
    pub fn for_blob(model: &Model, tensor: &[f32]) -> Input {
        let header = model.header();
        if header.branch == Branch::Image && header.u8_input {
            let norm = crate::io::inputs::blob_normalisation(model);
            Input::U8(crate::io::inputs::denormalize_rgb(tensor, &norm))
        } else {
            Input::F32(tensor.to_vec())
        }
    }
}

/// How to benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Options {
    /// Timed inferences per thread (at least 1).
    pub iters: usize,
    /// Untimed inferences per thread before them.
    pub warmup: usize,
    /// Threads, each running its own inferences on its own arena (the core
    /// runs one inference on one thread; more threads measure throughput).
    pub threads: usize,
    /// Also time every op (single-threaded, `iters` traced runs, after the
    /// timed ones).
    pub per_op: bool,
    /// Limits on the blob's arena and work.
    pub limits: RunLimits,
    /// The kernel variant to run (`None`: the fastest this CPU has).
    pub isa: Option<panoloc::Isa>,
}

impl Default for Options {
    /// 10 timed runs after 1 warm-up, one thread, no per-op times, default
    /// limits, the fastest kernel variant.
    fn default() -> Self {
        Options {
            iters: 10,
            warmup: 1,
            threads: 1,
            per_op: false,
            limits: RunLimits::default(),
            isa: None,
        }
    }
}

/// The best time of one op.
#[derive(Clone, Debug, Serialize)]
pub struct OpTime {
    /// Position in the op list.
    pub index: usize,
    /// Op kind, as `inspect` names it.
    pub op: String,
    /// Output shape.
    pub output: Vec<usize>,
    /// Multiply-accumulates of the op.
    pub macs: u64,
    /// Shortest time over the traced runs, in seconds.
    pub min_s: f64,
}

/// What [`run`] measured.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// "image" or "points".
    pub branch: String,
    /// Variant name.
    pub variant: String,
    /// "f32", "f16" or "int8".
    pub precision: String,
    /// Input shape.
    pub input_shape: Vec<usize>,
    /// Whether the input is raw u8 RGB.
    pub u8_input: bool,
    /// Whether the input was synthesised ([`Input::synthetic`]) rather than given.
    pub synthetic_input: bool,
    /// The kernel variants this build runs for the blob (see [`kernel_variant`]).
    pub kernel: String,
    /// Threads that ran inferences at once.
    pub threads: usize,
    /// Untimed inferences per thread.
    pub warmup: usize,
    /// Timed inferences per thread.
    pub iters: usize,
    /// Shortest inference, in seconds.
    pub latency_min_s: f64,
    /// Median inference (over every thread's timed runs), in seconds.
    pub latency_median_s: f64,
    /// Multiply-accumulates per inference (as `inspect` counts them).
    pub macs: u64,
    /// `macs / latency_median_s`: the rate of one inference.
    pub macs_per_s: f64,
    /// Inferences per second of all threads together: `threads * iters`
    /// divided by the wall time of the timed runs.
    pub throughput_per_s: f64,
    /// Arena bytes the blob's plan needs (as `inspect` reports).
    pub arena_bytes: usize,
    /// Blob bytes (flash).
    pub flash_bytes: usize,
    /// Per-op times, if asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ops: Option<Vec<OpTime>>,
}

/// The kernel variants this CPU can run, by name, comma-separated.
pub fn supported_isas() -> String {
    let names: Vec<&str> = panoloc::Isa::supported().map(panoloc::Isa::name).collect();
    names.join(", ")
}

/// The kernel variant `model` runs (its [`panoloc::Isa`], chosen at run
/// time) and, for int8 blobs, the int8 GEMM micro-kernel it uses.
pub fn kernel_variant(model: &Model) -> String {
    let kernels = model.graph().kernels();
    match model.header().precision {
        Precision::Int8 => format!(
            "{} (int8 gemm {})",
            kernels.isa().name(),
            panoloc::kernels::qgemm::gemm_kernel_name(kernels)
        ),
        Precision::F32 | Precision::F16 => kernels.isa().name().to_owned(),
    }
}

/// Runs the blob in `blob` on `input` (or on [`Input::synthetic`] when
/// `None`) as `options` say and reports the times.
pub fn run(blob: &AlignedBytes, input: Option<&Input>, options: &Options) -> Result<Report> {
    let synthetic_input = input.is_none();
    ensure!(options.iters >= 1, "--iters must be at least 1");
    ensure!(options.threads >= 1, "--threads must be at least 1");
    let mut model = blob.model()?;
    if let Some(isa) = options.isa {
        model = model.with_isa(isa).map_err(|e| {
            anyhow!(
                "kernel variant {}: {e} (this CPU has: {})",
                isa.name(),
                supported_isas()
            )
        })?;
    }
    let info = inspect::inspect(blob.bytes())?;
    crate::check_limits(&model, info.macs, &options.limits)?;
    let synthesised;
    let input = match input {
        Some(given) => given,
        None => {
            synthesised = Input::synthetic(&model);
            &synthesised
        }
    };
    // One inference first: a wrong input fails here, with its error.
    embed(&model, input, &mut new_arena(&model)?)?;

    let barrier = Barrier::new(options.threads);
    let runs = std::thread::scope(|scope| -> Result<Vec<Runs>> {
        let workers: Vec<_> = (0..options.threads)
            .map(|_| scope.spawn(|| time_runs(&model, input, options, &barrier)))
            .collect();
        workers
            .into_iter()
            .map(|w| {
                w.join()
                    .map_err(|_| anyhow!("a benchmark thread panicked"))?
            })
            .collect()
    })?;
    // From the first thread's first timed run to the last thread's end.
    let wall = match (
        runs.iter().map(|r| r.start).min(),
        runs.iter().map(|r| r.end).max(),
    ) {
        (Some(start), Some(end)) => end - start,
        _ => Duration::ZERO,
    };
    let samples: Vec<Duration> = runs.into_iter().flat_map(|r| r.times).collect();

    let mut secs: Vec<f64> = samples.iter().map(Duration::as_secs_f64).collect();
    secs.sort_by(f64::total_cmp);
    let median = median_of_sorted(&secs);
    let ops = if options.per_op {
        Some(per_op(&model, input, &info, options.iters)?)
    } else {
        None
    };
    Ok(Report {
        branch: info.branch,
        variant: info.variant,
        precision: info.precision,
        input_shape: info.input_shape,
        u8_input: info.u8_input,
        synthetic_input,
        kernel: kernel_variant(&model),
        threads: options.threads,
        warmup: options.warmup,
        iters: options.iters,
        latency_min_s: secs[0],
        latency_median_s: median,
        macs: info.macs,
        macs_per_s: info.macs as f64 / median,
        throughput_per_s: secs.len() as f64 / wall.as_secs_f64(),
        arena_bytes: info.arena_bytes,
        flash_bytes: info.flash_bytes,
        ops,
    })
}

/// The timed runs of one thread.
struct Runs {
    /// When the first began.
    start: Instant,
    /// When the last ended.
    end: Instant,
    /// Their times.
    times: Vec<Duration>,
}

/// One thread's runs: `warmup` untimed, then (after every thread is ready)
/// `iters` timed, on an arena of its own.
fn time_runs(
    model: &Model<'_>,
    input: &Input,
    options: &Options,
    barrier: &Barrier,
) -> Result<Runs> {
    let ready = new_arena(model).and_then(|mut arena| {
        for _ in 0..options.warmup {
            embed(model, input, &mut arena)?;
        }
        Ok(arena)
    });
    // Every thread reaches the barrier, even one that failed to get ready.
    barrier.wait();
    let mut arena = ready?;
    let start = Instant::now();
    let times = (0..options.iters)
        .map(|_| {
            let t = Instant::now();
            embed(model, input, &mut arena)?;
            Ok(t.elapsed())
        })
        .collect::<Result<_>>()?;
    Ok(Runs {
        start,
        end: Instant::now(),
        times,
    })
}

/// The median of sorted, non-empty `v` (the mean of the middle two for an
/// even count).
fn median_of_sorted(v: &[f64]) -> f64 {
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// A zeroed arena for `model`.
fn new_arena(model: &Model<'_>) -> Result<Vec<u8>> {
    let mut arena = Vec::new();
    arena
        .try_reserve_exact(model.arena_bytes())
        .map_err(|e| anyhow!("allocating the {} byte arena: {e}", model.arena_bytes()))?;
    arena.resize(model.arena_bytes(), 0u8);
    Ok(arena)
}

/// One inference of `model` on `input`, calling `after_op` after every op.
fn embed_traced(
    model: &Model<'_>,
    input: &Input,
    arena: &mut [u8],
    after_op: impl FnMut(usize, &[u8]),
) -> Result<()> {
    let mut out = vec![0.0; model.descriptor_len()];
    match input {
        Input::U8(rgb) => model.embed_image_u8_traced(rgb, arena, &mut out, after_op),
        Input::F32(x) => model.embed_traced(x, arena, &mut out, after_op),
    }
    .map_err(|e| anyhow!("inference failed: {e}"))
}

/// One inference of `model` on `input`.
fn embed(model: &Model<'_>, input: &Input, arena: &mut [u8]) -> Result<()> {
    embed_traced(model, input, arena, |_, _| {})
}

/// The shortest time of every op over `reps` traced runs (after one untimed).
fn per_op(
    model: &Model<'_>,
    input: &Input,
    info: &inspect::Report,
    reps: usize,
) -> Result<Vec<OpTime>> {
    let mut arena = new_arena(model)?;
    let mut best = vec![f64::INFINITY; model.graph().len()];
    for _ in 0..reps + 1 {
        let mut last = Instant::now();
        embed_traced(model, input, &mut arena, |i, _| {
            let now = Instant::now();
            if let Some(b) = best.get_mut(i) {
                *b = b.min((now - last).as_secs_f64());
            }
            last = now;
        })?;
    }
    Ok(info
        .ops
        .iter()
        .zip(best)
        .map(|(o, min_s)| OpTime {
            index: o.index,
            op: o.op.clone(),
            output: o.output.clone(),
            macs: o.macs,
            min_s,
        })
        .collect())
}

/// The report as text.
pub fn render(r: &Report) -> String {
    let mut s = format!(
        "{} branch, {}, {} weights, input {:?}{} ({})\nkernel: {}\n",
        r.branch,
        r.variant,
        r.precision,
        r.input_shape,
        if r.u8_input { " u8 RGB" } else { " f32" },
        if r.synthetic_input {
            "synthetic"
        } else {
            "given"
        },
        r.kernel,
    );
    s += &format!(
        "latency over {} run{} x {} thread{} (after {} warm-up): min {:.3} ms, median {:.3} ms\n",
        r.iters,
        if r.iters == 1 { "" } else { "s" },
        r.threads,
        if r.threads == 1 { "" } else { "s" },
        r.warmup,
        r.latency_min_s * 1e3,
        r.latency_median_s * 1e3,
    );
    s += &format!(
        "{} MACs per inference, {:.3} GMAC/s at the median; throughput {:.2} inferences/s\n",
        r.macs,
        r.macs_per_s * 1e-9,
        r.throughput_per_s,
    );
    s += &format!(
        "arena {} bytes, flash {} bytes\n",
        r.arena_bytes, r.flash_bytes
    );
    if let Some(ops) = &r.ops {
        s += &format!(
            "\n{:>3}  {:<26} {:<18} {:>14} {:>10} {:>9}\n",
            "#", "op", "output", "MACs", "min ms", "GMAC/s"
        );
        for o in ops {
            s += &format!(
                "{:>3}  {:<26} {:<18} {:>14} {:>10.3} {:>9}\n",
                o.index,
                o.op,
                format!("{:?}", o.output),
                o.macs,
                o.min_s * 1e3,
                if o.macs > 0 {
                    format!("{:.2}", o.macs as f64 / o.min_s * 1e-9)
                } else {
                    String::new()
                }
            );
        }
        s += &format!(
            "sum of the ops' minima {:.3} ms\n",
            ops.iter().map(|o| o.min_s).sum::<f64>() * 1e3
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median_of_sorted(&[1.0]), 1.0);
        assert_eq!(median_of_sorted(&[1.0, 2.0, 7.0]), 2.0);
        assert_eq!(median_of_sorted(&[1.0, 2.0, 4.0, 9.0]), 3.0);
    }
}
