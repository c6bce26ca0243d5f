//! `weights-tool convert`: a checkpoint to a blob, with `--emit-rs` constants.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::ValueEnum;
use panoloc::format::Precision;
use weights_tool::io::atomic_output::Outputs;
use weights_tool::{inspect, AlignedBytes, ConvertOptions, Variant};

use super::{
    check_calibration, import_options, load_inputs, parse_rgb, parse_size, DEFAULT_MAX_MEMORY_MIB,
};

/// Weight storage precision.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PrecisionArg {
    /// 32-bit floats.
    F32,
    /// 16-bit floats.
    F16,
    /// Int8 weights and activations (needs --calib).
    Int8,
}

/// Arguments of `convert`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The checkpoint (`checkpoint.pth.tar`, `model.ckpt`, `*.safetensors`, ...).
    pub checkpoint: PathBuf,
    /// Where to write the blob.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Image input size HxW (image checkpoints; default 512x1024, the
    /// reference's: a checkpoint does not record its input size).
    #[arg(long, value_parser = parse_size)]
    pub input_size: Option<(usize, usize)>,
    /// Number of points (point checkpoints; default 4096, the reference's).
    #[arg(long)]
    pub points: Option<usize>,
    /// Refuse a conversion estimated to need more host memory than this many MiB.
    #[arg(long, default_value_t = DEFAULT_MAX_MEMORY_MIB)]
    pub max_memory: u64,
    /// Weight precision.
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: PrecisionArg,
    /// Calibration inputs for --precision int8 (the inputs `embed` takes).
    #[arg(long, num_args = 1..)]
    pub calib: Vec<PathBuf>,
    /// Int8 image blobs: take raw u8 RGB (HWC) input, the normalisation
    /// folded into the first layer.
    #[arg(long)]
    pub u8_input: bool,
    /// Leave out the squeeze-and-excitation attention even if present.
    #[arg(long)]
    pub no_attention: bool,
    /// Image checkpoints: per-channel mean R,G,B of the normalisation
    /// `(v / 255 - mean) / std` the model was trained with (stored in the
    /// blob; default the reference's 0.396197,0.452953,0.490031).
    #[arg(long, value_parser = parse_rgb)]
    pub mean: Option<[f32; 3]>,
    /// Image checkpoints: per-channel std R,G,B (default the reference's
    /// 0.315778,0.343629,0.369563).
    #[arg(long, value_parser = parse_rgb)]
    pub std: Option<[f32; 3]>,
    /// Also write a Rust source with the blob's constants (for firmware).
    #[arg(long)]
    pub emit_rs: Option<PathBuf>,
}

/// Runs `convert`.
pub fn run(args: Args) -> Result<()> {
    let Args {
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
    } = args;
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
    let variant =
        Variant::detect(&sd).with_context(|| format!("converting {}", checkpoint.display()))?;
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
        let opts = ConvertOptions {
            u8_input,
            ..ConvertOptions::int8(opts, &inputs)
        };
        weights_tool::convert_state_dict(&sd, &opts)
    } else {
        weights_tool::convert_state_dict(&sd, &ConvertOptions::float(opts, precision))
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
        outputs.add(
            path,
            weights_tool::emit::rust_constants::constants_rs(&report),
        )?;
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
    Ok(())
}
