//! The `weights-tool` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, ensure, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use panoloc::format::Precision;
use weights_tool::output::Outputs;
use weights_tool::{bench, inputs, inspect, AlignedBytes, ImportOptions, RunLimits, Variant};

/// Converts AE-CrossModal PyTorch checkpoints into panoloc flash blobs,
/// inspects blobs and runs them on the host.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Weight storage precision.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum PrecisionArg {
    /// 32-bit floats.
    F32,
    /// 16-bit floats.
    F16,
    /// Int8 weights and activations (needs --calib).
    Int8,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Converts a checkpoint (torch.save file or .safetensors) into a blob.
    Convert {
        /// The checkpoint (`checkpoint.pth.tar`, `model.ckpt`, `*.safetensors`, ...).
        checkpoint: PathBuf,
        /// Where to write the blob.
        #[arg(short, long)]
        output: PathBuf,
        /// Image input size HxW (image checkpoints; default 512x1024, the
        /// reference's: a checkpoint does not record its input size).
        #[arg(long, value_parser = parse_size)]
        input_size: Option<(usize, usize)>,
        /// Number of points (point checkpoints; default 4096, the reference's).
        #[arg(long)]
        points: Option<usize>,
        /// Refuse a conversion estimated to need more host memory than this many MiB.
        #[arg(long, default_value_t = DEFAULT_MAX_MEMORY_MIB)]
        max_memory: u64,
        /// Weight precision.
        #[arg(long, value_enum, default_value = "f32")]
        precision: PrecisionArg,
        /// Calibration inputs for --precision int8 (the inputs `embed` takes).
        #[arg(long, num_args = 1..)]
        calib: Vec<PathBuf>,
        /// Int8 image blobs: take raw u8 RGB (HWC) input, the normalisation
        /// folded into the first layer.
        #[arg(long)]
        u8_input: bool,
        /// Leave out the squeeze-and-excitation attention even if present.
        #[arg(long)]
        no_attention: bool,
        /// Image checkpoints: per-channel mean R,G,B of the normalisation
        /// `(v / 255 - mean) / std` the model was trained with (stored in the
        /// blob; default the reference's 0.396197,0.452953,0.490031).
        #[arg(long, value_parser = parse_rgb)]
        mean: Option<[f32; 3]>,
        /// Image checkpoints: per-channel std R,G,B (default the reference's
        /// 0.315778,0.343629,0.369563).
        #[arg(long, value_parser = parse_rgb)]
        std: Option<[f32; 3]>,
        /// Also write a Rust source with the blob's constants (for firmware).
        #[arg(long)]
        emit_rs: Option<PathBuf>,
    },
    /// Describes a blob: branch, variant, per-layer table, flash and arena bytes.
    Inspect {
        /// The blob.
        blob: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Converts a checkpoint to int8 and compares it with its float original:
    /// per-layer signal-to-quantization-noise ratio and descriptor agreement.
    Verify {
        /// The checkpoint.
        checkpoint: PathBuf,
        /// Calibration inputs.
        #[arg(long, num_args = 1.., required = true)]
        calib: Vec<PathBuf>,
        /// Inputs to compare on.
        #[arg(long, num_args = 1.., required = true)]
        inputs: Vec<PathBuf>,
        /// Image input size HxW (image checkpoints; default 512x1024).
        #[arg(long, value_parser = parse_size)]
        input_size: Option<(usize, usize)>,
        /// Number of points (point checkpoints; default 4096).
        #[arg(long)]
        points: Option<usize>,
        /// Image checkpoints: per-channel mean R,G,B of the normalisation
        /// `(v / 255 - mean) / std` the model was trained with (stored in the
        /// blob; default the reference's 0.396197,0.452953,0.490031).
        #[arg(long, value_parser = parse_rgb)]
        mean: Option<[f32; 3]>,
        /// Image checkpoints: per-channel std R,G,B (default the reference's
        /// 0.315778,0.343629,0.369563).
        #[arg(long, value_parser = parse_rgb)]
        std: Option<[f32; 3]>,
        /// Compare an int8 blob taking raw u8 RGB input.
        #[arg(long)]
        u8_input: bool,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Fail (exit code 1) if any input's int8 descriptor has a cosine to the
        /// float descriptor below this.
        #[arg(long)]
        min_cosine: Option<f32>,
        /// Fail if the fraction of inputs whose nearest other input (by
        /// descriptor) is the same for int8 as for float is below this (0..=1).
        #[arg(long)]
        min_top1: Option<f32>,
        /// Write the verified int8 blob here (only if every gate passes).
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Refuse a conversion estimated to need more host memory than this many MiB.
        #[arg(long, default_value_t = DEFAULT_MAX_MEMORY_MIB)]
        max_memory: u64,
    },
    /// Runs a blob on inputs and writes the descriptors as `.npy` `[inputs, D]`.
    Embed {
        /// The blob.
        blob: PathBuf,
        /// Inputs: `.npy` float32 [3,H,W] or PNG/JPEG for images; `.npy`
        /// float32 [N,3] or KITTI `.bin` for point clouds.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Where to write the descriptors.
        #[arg(short, long)]
        output: PathBuf,
        /// Seed of the random point subset drawn from larger KITTI scans.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Refuse a blob whose arena is larger than this many bytes.
        #[arg(long, default_value_t = RunLimits::default().max_arena_bytes)]
        max_arena: usize,
        /// Refuse a blob whose inference takes more multiply-accumulates than this.
        #[arg(long, default_value_t = RunLimits::default().max_macs)]
        max_macs: u64,
    },
    /// Times a blob on this machine with a synthetic input (no data set
    /// needed): latency min and median, MAC/s, kernel variant, arena and
    /// flash bytes.
    Bench {
        /// The blob.
        blob: PathBuf,
        /// Timed inferences per thread.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..))]
        iters: u32,
        /// Untimed inferences per thread before the timed ones.
        #[arg(long, default_value_t = 1)]
        warmup: u32,
        /// Threads running independent inferences at once, each on its own
        /// arena (one inference always runs on one thread: more threads
        /// measure throughput).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        threads: u32,
        /// Also time every op (best of --iters traced runs).
        #[arg(long)]
        ops: bool,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Kernel variant to run (portable, sse2, avx2-fma, avx512,
        /// avx512-vnni; default the fastest this CPU has).
        #[arg(long, value_parser = parse_isa)]
        isa: Option<panoloc::Isa>,
        /// Refuse a blob whose arena is larger than this many bytes.
        #[arg(long, default_value_t = RunLimits::default().max_arena_bytes)]
        max_arena: usize,
        /// Refuse a blob whose inference takes more multiply-accumulates than this.
        #[arg(long, default_value_t = RunLimits::default().max_macs)]
        max_macs: u64,
    },
    /// Place databases: build, inspect, query, evaluate.
    Db {
        #[command(subcommand)]
        command: DbCommand,
    },
}

/// Descriptor storage of a database.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum DbPrecisionArg {
    /// 32-bit floats.
    F32,
    /// 16-bit floats.
    F16,
    /// Int8 with one scale per entry.
    Int8,
    /// Int8 plus an int8 residual per value (16-bit): searched in int8, a
    /// shortlist re-ranked by exact distance (as faiss IndexRefine).
    Int8Refine,
}

impl DbPrecisionArg {
    fn storage(self) -> panoloc::format::database::Storage {
        use panoloc::format::database::Storage;
        match self {
            DbPrecisionArg::F32 => Storage::F32,
            DbPrecisionArg::F16 => Storage::F16,
            DbPrecisionArg::Int8 => Storage::I8,
            DbPrecisionArg::Int8Refine => Storage::I8Refine,
        }
    }
}

/// Which rows of `poses.csv` to use.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum SplitArg {
    /// The test split.
    Test,
    /// The training split.
    Train,
    /// Every row.
    All,
}

impl SplitArg {
    fn name(self) -> &'static str {
        match self {
            SplitArg::Test => "test",
            SplitArg::Train => "train",
            SplitArg::All => "all",
        }
    }
}

#[derive(Subcommand, Debug)]
enum DbCommand {
    /// Embeds the sub-maps of the chosen rows of poses.csv with a point
    /// model blob and writes a database blob.
    Build {
        /// The point-cloud model blob.
        #[arg(long)]
        model: PathBuf,
        /// Directory of `<id>.bin` sub-maps (KITTI float32 x,y,z,intensity,
        /// normalised, exactly the model's point count).
        #[arg(long)]
        submaps: PathBuf,
        /// `poses.csv` (header `id,x,y,heading,traversal,split`).
        #[arg(long)]
        poses: PathBuf,
        /// Where to write the database.
        #[arg(short, long)]
        output: PathBuf,
        /// Descriptor storage.
        #[arg(long, value_enum, default_value = "f32")]
        precision: DbPrecisionArg,
        /// Traversal whose rows make the database (several: comma-separated; `name*`: every
        /// traversal whose name starts with `name`).
        #[arg(long, default_value = "map")]
        traversal: String,
        /// Split of the rows (`all`: the whole map).
        #[arg(long, visible_alias = "db-split", value_enum, default_value = "test")]
        split: SplitArg,
        /// Positive radius in metres stored in the database (default:
        /// `positive_radius_m` of world.json beside poses.csv, else 20).
        #[arg(long)]
        radius: Option<f32>,
    },
    /// Describes a database: entries, dimension, precision, sizes, ranges.
    Inspect {
        /// The database blob.
        db: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The nearest database entries of each input (image or point cloud).
    Query {
        /// The model blob the inputs are embedded with.
        #[arg(long)]
        model: PathBuf,
        /// The database blob.
        #[arg(long)]
        db: PathBuf,
        /// Inputs, as `embed` reads them.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Number of entries per input.
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
        top_k: u32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Recall@1/5/10/20 and @1% of a data set directory (poses.csv,
    /// images/<id>.png, submaps/<id>.bin, optional world.json): 2D->3D and
    /// 3D->2D with both models, 2D->2D with the image model, 3D->3D with the
    /// point model.
    Eval {
        /// The image model blob.
        #[arg(long)]
        image_model: Option<PathBuf>,
        /// The point-cloud model blob.
        #[arg(long)]
        point_model: Option<PathBuf>,
        /// The data set directory.
        #[arg(long)]
        data: PathBuf,
        /// Traversal of the queries (several: comma-separated, e.g. `query,query2`; `query*`:
        /// every traversal whose name starts with `query`).
        #[arg(long, default_value = "query")]
        query_traversal: String,
        /// Traversal of the database (several: comma-separated; `name*` as above).
        #[arg(long, default_value = "map")]
        db_traversal: String,
        /// Split of the queries (and of the database, without --db-split).
        #[arg(long, value_enum, default_value = "test")]
        split: SplitArg,
        /// Split of the database (`all`: the whole map).
        #[arg(long, value_enum)]
        db_split: Option<SplitArg>,
        /// Positive radius in metres (default: world.json, else 20).
        #[arg(long)]
        radius: Option<f32>,
        /// Storage of the searched databases.
        #[arg(long, value_enum, default_value = "f32")]
        precision: DbPrecisionArg,
        /// Compare every task query by query with this image model (say the
        /// f32 blob of an int8 one): how many nearest entries differ, how
        /// many queries only one of the two finds at 1, and McNemar's exact
        /// p-value of the difference.
        #[arg(long)]
        baseline_image_model: Option<PathBuf>,
        /// The same with this point model (a branch without a baseline
        /// model is compared with itself).
        #[arg(long)]
        baseline_point_model: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Runs the sequence filter over query drives of one or more data sets
    /// (one town each), frame by frame in poses.csv order, against a
    /// database of each town's map: per frame the single-shot match and the
    /// filter's estimate, confidence and report; per drive and overall the
    /// recall over every frame, reports, runs of wrong estimates and
    /// kidnap recovery. Several values of a filter parameter run each
    /// combination (descriptors are computed once): the way to choose them.
    Localize {
        /// The image model blob (the queries).
        #[arg(long)]
        image_model: PathBuf,
        /// The point-cloud model blob (the database).
        #[arg(long)]
        point_model: PathBuf,
        /// Data set directories (comma-separated or repeated), one town each.
        #[arg(long, required = true, value_delimiter = ',')]
        data: Vec<PathBuf>,
        /// Traversals of the query drives (comma-separated; `name*`: every traversal whose
        /// name starts with `name`).
        #[arg(long, default_value = "query*")]
        query_traversal: String,
        /// Split of the query rows.
        #[arg(long, value_enum, default_value = "all")]
        split: SplitArg,
        /// Traversal of the database.
        #[arg(long, default_value = "map")]
        db_traversal: String,
        /// Split of the database rows (`all`: the whole map).
        #[arg(long, value_enum, default_value = "all")]
        db_split: SplitArg,
        /// Positive radius in metres (default: world.json, else 20).
        #[arg(long)]
        radius: Option<f32>,
        /// Storage of the database.
        #[arg(long, value_enum, default_value = "int8")]
        precision: DbPrecisionArg,
        /// Likelihood temperature, relative to each frame's distance spread (comma-separated:
        /// each value).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.temperature])]
        temperature: Vec<f32>,
        /// Likelihood floor, in (0, 1] (comma-separated: each value).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.likelihood_floor])]
        likelihood_floor: Vec<f32>,
        /// Share of the belief spread uniformly each step, in [0, 1) (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.uniform_mix])]
        uniform_mix: Vec<f32>,
        /// Share of the belief that changes direction each step, in [0, 1] (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.turn_probability])]
        turn_probability: Vec<f32>,
        /// The confidence from which an estimate is reported (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.report_threshold])]
        report_threshold: Vec<f32>,
        /// Odometry error: the standard deviation's constant part, metres.
        #[arg(long, default_value_t = weights_tool::localize::OdometryError::DEFAULT.sigma_m)]
        odometry_sigma: f32,
        /// Odometry error: the standard deviation's part proportional to the distance.
        #[arg(long, default_value_t = weights_tool::localize::OdometryError::DEFAULT.fraction)]
        odometry_fraction: f32,
        /// Exit non-zero if the filter's recall@1 over every frame (in %) is below this.
        #[arg(long)]
        min_recall: Option<f64>,
        /// Print JSON (every frame).
        #[arg(long)]
        json: bool,
    },
}

/// Default of `--max-memory`, in MiB.
const DEFAULT_MAX_MEMORY_MIB: u64 = weights_tool::import::DEFAULT_MAX_MEMORY >> 20;
/// Image input size used when `--input-size` is not given (the reference's).
const DEFAULT_INPUT_SIZE: (usize, usize) = (512, 1024);
/// Point count used when `--points` is not given (the reference's).
const DEFAULT_POINTS: usize = 4096;

/// The import options for `variant` from the size options the user gave:
/// refuses options that do not apply to the variant and says which size is
/// used and why.
#[allow(clippy::too_many_arguments)]
fn import_options(
    variant: Variant,
    input_size: Option<(usize, usize)>,
    points: Option<usize>,
    u8_input: bool,
    no_attention: bool,
    max_memory_mib: u64,
    mean: Option<[f32; 3]>,
    std: Option<[f32; 3]>,
) -> Result<ImportOptions> {
    let name = variant.name();
    let reference = inputs::REFERENCE_NORMALISATION;
    let normalisation = panoloc::format::Normalisation {
        mean: mean.unwrap_or(reference.mean),
        std: std.unwrap_or(reference.std),
    };
    if !normalisation.std.iter().all(|s| *s > 0.0) {
        bail!(
            "--std {:?}: every standard deviation must be > 0",
            normalisation.std
        );
    }
    match variant {
        Variant::Image { spherical, .. } => {
            if points.is_some() {
                bail!("--points is for point-cloud checkpoints; this is an image checkpoint ({name}): give --input-size HxW instead");
            }
            let (h, w) = match input_size {
                Some(hw) => hw,
                None => {
                    eprintln!(
                        "note: input size {}x{} (HxW), the reference's default: a checkpoint does not record the size it was trained at; pass --input-size HxW if the model takes another",
                        DEFAULT_INPUT_SIZE.0, DEFAULT_INPUT_SIZE.1
                    );
                    DEFAULT_INPUT_SIZE
                }
            };
            if spherical && h > w {
                bail!("input size {h}x{w}: a spherical model takes equirectangular images, W = 2H; --input-size is HxW (were H and W swapped?)");
            }
            if spherical && w != 2 * h {
                eprintln!("warning: input size {h}x{w} is not 2:1; a spherical model expects equirectangular images (W = 2H)");
            }
        }
        Variant::Points { .. } => {
            if input_size.is_some() {
                bail!("--input-size is for image checkpoints; this is a point-cloud checkpoint ({name}): give --points N instead");
            }
            if u8_input {
                bail!("--u8-input is for image checkpoints; this is a point-cloud checkpoint ({name})");
            }
            if mean.is_some() || std.is_some() {
                bail!("--mean/--std are the image normalisation, for image checkpoints; this is a point-cloud checkpoint ({name}), whose points are used as given");
            }
            if points.is_none() {
                eprintln!(
                    "note: {DEFAULT_POINTS} points, the reference's default: a checkpoint does not record its point count; pass --points N if the model takes another"
                );
            }
        }
    }
    Ok(ImportOptions {
        input_size: input_size.unwrap_or(DEFAULT_INPUT_SIZE),
        points: points.unwrap_or(DEFAULT_POINTS),
        no_attention,
        max_memory: max_memory_mib.saturating_mul(1 << 20),
        normalisation,
    })
}

/// Refuses calibration inputs that cannot calibrate: values far outside a
/// normalised image or a cloud in metres (one such input sets every range),
/// or a set in which every input is constant in each channel (an all-black
/// image, all-zero points), which carries no activation statistics; warns
/// about single constant inputs.
fn check_calibration(
    paths: &[PathBuf],
    inputs: &[Vec<f32>],
    branch: panoloc::Branch,
) -> Result<()> {
    /// Largest magnitude accepted in a calibration input.
    const MAX_ABS: f32 = 1e4;
    let mut constant = 0;
    for (i, input) in inputs.iter().enumerate() {
        let from = paths
            .get(i.min(paths.len() - 1))
            .map_or(String::new(), |p| p.display().to_string());
        let peak = input.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        if peak > MAX_ABS {
            bail!("calibration input {i} ({from}) has values up to {peak:e}, far outside a normalised image or a point cloud in metres (limit {MAX_ABS:e}): it would set every quantization range");
        }
        let channel = |c: usize| -> Vec<f32> {
            match branch {
                panoloc::Branch::Image => {
                    input[c * input.len() / 3..(c + 1) * input.len() / 3].to_vec()
                }
                panoloc::Branch::Points => input.iter().skip(c).step_by(3).copied().collect(),
            }
        };
        let flat = (0..3).all(|c| {
            let ch = channel(c);
            ch.iter().all(|&v| v == ch[0])
        });
        if flat {
            constant += 1;
            eprintln!("warning: calibration input {i} ({from}) is constant in every channel (a blank image or all-equal points); it carries no activation statistics");
        }
    }
    if constant == inputs.len() {
        bail!("every calibration input is constant in each channel: int8 ranges measured on them would be meaningless; give real inputs (the images or clouds the model will see)");
    }
    Ok(())
}

/// Three finite numbers `R,G,B`.
fn parse_rgb(s: &str) -> Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [r, g, b] if v.iter().all(|x| x.is_finite()) => Ok([*r, *g, *b]),
        [_, _, _] => Err("values must be finite".into()),
        _ => Err(format!("expected three values R,G,B, got {}", v.len())),
    }
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or("expected HxW, e.g. 512x1024")?;
    Ok((
        h.parse().map_err(|e| format!("{e}"))?,
        w.parse().map_err(|e| format!("{e}"))?,
    ))
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Convert {
            checkpoint,
            output,
            input_size,
            points,
            max_memory,
            precision,
            calib,
            u8_input,
            no_attention,
            mean,
            std,
            emit_rs,
        } => {
            let precision = match precision {
                PrecisionArg::F32 => Precision::F32,
                PrecisionArg::F16 => Precision::F16,
                PrecisionArg::Int8 => Precision::Int8,
            };
            if u8_input && precision != Precision::Int8 {
                bail!("--u8-input is for int8 image blobs (--precision int8)");
            }
            if !calib.is_empty() && precision != Precision::Int8 {
                bail!("--calib is only used by --precision int8 (activation scales); a {precision:?} conversion needs no calibration inputs");
            }
            if precision == Precision::Int8 && calib.is_empty() {
                bail!("--precision int8 needs calibration inputs (--calib FILE...): activation scales are measured by running the float model on them");
            }
            let sd = weights_tool::load_model_checkpoint(&checkpoint)?;
            let variant = Variant::detect(&sd)
                .with_context(|| format!("converting {}", checkpoint.display()))?;
            let opts = import_options(
                variant,
                input_size,
                points,
                u8_input,
                no_attention,
                max_memory,
                mean,
                std,
            )?;
            let converted = if precision == Precision::Int8 {
                let branch = variant.branch();
                let inputs = load_inputs(
                    &calib,
                    branch,
                    [opts.input_size.0, opts.input_size.1],
                    opts.points,
                    0,
                    &opts.normalisation,
                )?;
                check_calibration(&calib, &inputs, branch)?;
                weights_tool::convert_int8_state_dict(&sd, &opts, &inputs, u8_input)
            } else {
                weights_tool::convert_state_dict(&sd, &opts, precision)
            };
            let (blob, stats, variant) =
                converted.with_context(|| format!("converting {}", checkpoint.display()))?;
            if no_attention
                && matches!(
                    variant,
                    Variant::Image {
                        attention: true,
                        ..
                    } | Variant::Points { attention: true }
                )
            {
                eprintln!("warning: --no-attention leaves out the squeeze-and-excitation weights this checkpoint carries; if they were trained, the descriptors change completely");
            }
            let report = inspect::inspect(AlignedBytes::new(&blob).bytes())?;
            let mut read: Vec<&std::path::Path> = vec![&checkpoint];
            read.extend(calib.iter().map(PathBuf::as_path));
            let mut outputs = Outputs::new(&read);
            outputs.add(&output, &blob)?;
            if let Some(path) = &emit_rs {
                outputs.add(path, weights_tool::emit_rs::constants_rs(&report))?;
            }
            outputs.commit()?;
            println!(
                "{}: {} -> {} (input {:?}; {} bytes flash, {} bytes arena; live peak {} bytes)",
                checkpoint.display(),
                report.variant,
                output.display(),
                report.input_shape,
                stats.blob_bytes,
                stats.arena_bytes,
                stats.peak_live_bytes
            );
        }
        Command::Verify {
            checkpoint,
            calib,
            inputs: paths,
            input_size,
            points,
            u8_input,
            json,
            min_cosine,
            min_top1,
            output,
            max_memory,
            mean,
            std,
        } => {
            let sd = weights_tool::load_model_checkpoint(&checkpoint)?;
            let variant = Variant::detect(&sd)?;
            let opts = import_options(
                variant, input_size, points, u8_input, false, max_memory, mean, std,
            )?;
            let net = weights_tool::import::import(&sd, &opts)?;
            let hw = [opts.input_size.0, opts.input_size.1];
            let norm = opts.normalisation;
            let calib_inputs = load_inputs(&calib, net.branch, hw, opts.points, 0, &norm)?;
            check_calibration(&calib, &calib_inputs, net.branch)?;
            let inputs = load_inputs(&paths, net.branch, hw, opts.points, 0, &norm)?;
            let calibration = weights_tool::calibrate::calibrate(&net, &calib_inputs)?;
            let qnet = weights_tool::quantize_net::quantize_network(&net, &calibration, u8_input)?;
            let v = weights_tool::verify::verify(&net, &qnet, &inputs)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!("{:<40} {:<16} {:>9}", "layer", "op", "SQNR dB");
                for l in &v.layers {
                    println!("{:<40} {:<16} {:>9.2}", l.name, l.kind, l.sqnr_db);
                }
                println!(
                    "descriptor: cosine mean {:.4}, min {:.4}; max relative L2 {:.4}; top-1 agreement {:.4} over {} inputs",
                    v.cosine_mean, v.cosine_min, v.max_rel_l2, v.top1_agreement, inputs.len()
                );
            }
            let mut failed = Vec::new();
            if let Some(min) = min_cosine {
                if v.cosine_min.is_nan() || v.cosine_min < min {
                    let worst = v
                        .cosines
                        .iter()
                        .enumerate()
                        .min_by(|a, b| a.1.total_cmp(b.1))
                        .map_or(0, |(i, _)| i);
                    failed.push(format!(
                        "cosine {:.4} of input {worst} is below --min-cosine {min}",
                        v.cosine_min
                    ));
                }
            }
            if let Some(min) = min_top1 {
                if inputs.len() < 3 {
                    failed.push(format!(
                        "--min-top1 needs at least 3 inputs, got {}",
                        inputs.len()
                    ));
                } else if v.top1_agreement < min {
                    failed.push(format!(
                        "top-1 agreement {:.4} is below --min-top1 {min}",
                        v.top1_agreement
                    ));
                }
            }
            if !failed.is_empty() {
                bail!("verification failed: {}", failed.join("; "));
            }
            if let Some(path) = output {
                let (blob, _) = weights_tool::write::write_blob(&qnet, Precision::Int8)?;
                let mut read: Vec<&std::path::Path> = vec![&checkpoint];
                read.extend(calib.iter().chain(&paths).map(PathBuf::as_path));
                let mut outputs = Outputs::new(&read);
                outputs.add(&path, &blob)?;
                outputs.commit()?;
                eprintln!("wrote the verified int8 blob to {}", path.display());
            }
        }
        Command::Inspect { blob, json } => {
            let report = inspect::inspect(AlignedBytes::read(&blob)?.bytes())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", inspect::render(&report));
            }
        }
        Command::Embed {
            blob,
            inputs: paths,
            output,
            seed,
            max_arena,
            max_macs,
        } => {
            let bytes = AlignedBytes::read(&blob)?;
            let model = bytes
                .model()
                .map_err(|e| anyhow::anyhow!("{}: {e}", blob.display()))?;
            let h = *model.header();
            let tensors = load_inputs(
                &paths,
                h.branch,
                [h.input_dims[1], h.input_dims[2]],
                h.input_dims[0],
                seed,
                &inputs::blob_normalisation(&model),
            )?;
            let limits = RunLimits {
                max_arena_bytes: max_arena,
                max_macs,
            };
            let out = weights_tool::embed_all_within(&bytes, &tensors, &limits)
                .with_context(|| format!("running {}", blob.display()))?;
            let mut read: Vec<&std::path::Path> = vec![&blob];
            read.extend(paths.iter().map(PathBuf::as_path));
            let mut outputs = Outputs::new(&read);
            outputs.add(
                &output,
                inputs::npy_f32_bytes(tensors.len(), model.descriptor_len(), &out)?,
            )?;
            outputs.commit()?;
            println!(
                "wrote {} descriptor{} of {} floats to {}",
                tensors.len(),
                if tensors.len() == 1 { "" } else { "s" },
                model.descriptor_len(),
                output.display()
            );
        }
        Command::Bench {
            blob,
            iters,
            warmup,
            threads,
            ops,
            json,
            isa,
            max_arena,
            max_macs,
        } => {
            let bytes = AlignedBytes::read(&blob)?;
            let options = bench::Options {
                iters: iters as usize,
                warmup: warmup as usize,
                threads: threads as usize,
                per_op: ops,
                limits: RunLimits {
                    max_arena_bytes: max_arena,
                    max_macs,
                },
                isa,
            };
            let report = bench::run(&bytes, None, &options)
                .with_context(|| format!("benchmarking {}", blob.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", bench::render(&report));
            }
        }
        Command::Db { command } => run_db(command)?,
    }
    Ok(())
}

fn run_db(command: DbCommand) -> Result<()> {
    use weights_tool::{database, db};
    match command {
        DbCommand::Build {
            model,
            submaps,
            poses,
            output,
            precision,
            traversal,
            split,
            radius,
        } => {
            let blob = db::build(&db::BuildOptions {
                model,
                submaps,
                poses,
                storage: precision.storage(),
                traversal,
                split: split.name().into(),
                radius,
                output: output.clone(),
            })?;
            let r = database::inspect(blob.bytes())?;
            println!(
                "wrote {}: {} entries of {} values ({}), {} bytes",
                output.display(),
                r.entries,
                r.dim,
                r.precision,
                r.total_bytes
            );
        }
        DbCommand::Inspect { db, json } => {
            let r = database::inspect(AlignedBytes::read(&db)?.bytes())
                .with_context(|| db.display().to_string())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", database::render(&r));
            }
        }
        DbCommand::Query {
            model,
            db: db_path,
            inputs,
            top_k,
            json,
        } => {
            let blob = AlignedBytes::read(&db_path)?;
            let results = db::query(&model, &blob, &inputs, top_k as usize)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&results)?);
            } else {
                print!("{}", db::render_query(&results));
            }
        }
        DbCommand::Eval {
            image_model,
            point_model,
            data,
            query_traversal,
            db_traversal,
            split,
            db_split,
            radius,
            precision,
            baseline_image_model,
            baseline_point_model,
            json,
        } => {
            let report = db::evaluate(&db::EvalOptions {
                image_model,
                point_model,
                data,
                query_traversal,
                db_traversal,
                split: split.name().into(),
                db_split: db_split.unwrap_or(split).name().into(),
                radius,
                storage: precision.storage(),
                baseline_image_model,
                baseline_point_model,
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", db::render_eval(&report));
            }
        }
        DbCommand::Localize {
            image_model,
            point_model,
            data,
            query_traversal,
            split,
            db_traversal,
            db_split,
            radius,
            precision,
            temperature,
            likelihood_floor,
            uniform_mix,
            turn_probability,
            report_threshold,
            odometry_sigma,
            odometry_fraction,
            min_recall,
            json,
        } => {
            // Every combination of the values given.
            let mut configs = vec![panoloc::LocalizerConfig::DEFAULT];
            type Setter = fn(&mut panoloc::LocalizerConfig, f32);
            let grid: [(&[f32], Setter); 5] = [
                (&temperature, |c, v| c.temperature = v),
                (&likelihood_floor, |c, v| c.likelihood_floor = v),
                (&uniform_mix, |c, v| c.uniform_mix = v),
                (&turn_probability, |c, v| c.turn_probability = v),
                (&report_threshold, |c, v| c.report_threshold = v),
            ];
            for (values, set) in grid {
                configs = configs
                    .iter()
                    .flat_map(|c| {
                        values.iter().map(move |&v| {
                            let mut c = *c;
                            set(&mut c, v);
                            c
                        })
                    })
                    .collect();
            }
            ensure!(
                odometry_sigma.is_finite()
                    && odometry_sigma >= 0.0
                    && odometry_fraction.is_finite()
                    && odometry_fraction >= 0.0,
                "--odometry-sigma and --odometry-fraction must be finite and >= 0"
            );
            let report = db::localize(&db::LocalizeOptions {
                image_model,
                point_model,
                data,
                query_traversal,
                query_split: split.name().into(),
                db_traversal,
                db_split: db_split.name().into(),
                radius,
                storage: precision.storage(),
                configs,
                odometry: weights_tool::localize::OdometryError {
                    sigma_m: odometry_sigma,
                    fraction: odometry_fraction,
                },
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", db::render_localize(&report));
            }
            if let Some(min) = min_recall {
                let worst = report
                    .configs
                    .iter()
                    .map(|c| c.recall * 100.0)
                    .fold(f64::INFINITY, f64::min);
                ensure!(
                    worst >= min,
                    "filter recall@1 {worst:.1} % is below --min-recall {min} %"
                );
            }
        }
    }
    Ok(())
}

/// Loads the inputs of `branch` (each file may hold a batch): images of
/// `hw` (u8 pixels normalised with `norm`), or clouds of `points` points.
fn load_inputs(
    paths: &[PathBuf],
    branch: panoloc::Branch,
    hw: [usize; 2],
    points: usize,
    seed: u64,
    norm: &panoloc::format::Normalisation,
) -> Result<Vec<Vec<f32>>> {
    if paths.is_empty() {
        bail!("no inputs");
    }
    let mut all = Vec::new();
    for path in paths {
        all.extend(match branch {
            panoloc::Branch::Image => inputs::load_images(path, hw[0], hw[1], norm)?,
            panoloc::Branch::Points => inputs::load_clouds(path, points, seed)?,
        });
    }
    Ok(all)
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// `--isa`: a kernel variant by its name (`panoloc::Isa::name`).
fn parse_isa(name: &str) -> std::result::Result<panoloc::Isa, String> {
    panoloc::Isa::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = panoloc::Isa::ALL.iter().map(|i| i.name()).collect();
        format!("no kernel variant {name:?} (one of {})", names.join(", "))
    })
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    #[test]
    fn cli_is_well_formed() {
        super::Cli::command().debug_assert();
    }
}
