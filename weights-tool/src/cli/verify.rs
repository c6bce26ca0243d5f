//! `weights-tool verify`: an int8 conversion compared with its float original.

use std::path::PathBuf;

use anyhow::{bail, Result};
use panoloc::format::Precision;
use weights_tool::io::atomic_output::Outputs;
use weights_tool::Variant;

use super::{
    check_calibration, import_options, load_inputs, parse_rgb, parse_size, DEFAULT_MAX_MEMORY_MIB,
};

/// Arguments of `verify`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The checkpoint.
    pub checkpoint: PathBuf,
    /// Calibration inputs.
    #[arg(long, num_args = 1.., required = true)]
    pub calib: Vec<PathBuf>,
    /// Inputs to compare on.
    #[arg(long, num_args = 1.., required = true)]
    pub inputs: Vec<PathBuf>,
    /// Image input size HxW (image checkpoints; default 512x1024).
    #[arg(long, value_parser = parse_size)]
    pub input_size: Option<(usize, usize)>,
    /// Number of points (point checkpoints; default 4096).
    #[arg(long)]
    pub points: Option<usize>,
    /// Image checkpoints: per-channel mean R,G,B of the normalisation
    /// `(v / 255 - mean) / std` the model was trained with (stored in the
    /// blob; default the reference's 0.396197,0.452953,0.490031).
    #[arg(long, value_parser = parse_rgb)]
    pub mean: Option<[f32; 3]>,
    /// Image checkpoints: per-channel std R,G,B (default the reference's
    /// 0.315778,0.343629,0.369563).
    #[arg(long, value_parser = parse_rgb)]
    pub std: Option<[f32; 3]>,
    /// Compare an int8 blob taking raw u8 RGB input.
    #[arg(long)]
    pub u8_input: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Fail (exit code 1) if any input's int8 descriptor has a cosine to the
    /// float descriptor below this.
    #[arg(long)]
    pub min_cosine: Option<f32>,
    /// Fail if the fraction of inputs whose nearest other input (by
    /// descriptor) is the same for int8 as for float is below this (0..=1).
    #[arg(long)]
    pub min_top1: Option<f32>,
    /// Write the verified int8 blob here (only if every gate passes).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Refuse a conversion estimated to need more host memory than this many MiB.
    #[arg(long, default_value_t = DEFAULT_MAX_MEMORY_MIB)]
    pub max_memory: u64,
}

/// Runs `verify`.
pub fn run(args: Args) -> Result<()> {
    let Args {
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
    } = args;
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
    let calibration = weights_tool::quantize::calibrate::calibrate(&net, &calib_inputs)?;
    let qnet = weights_tool::quantize::lower::quantize_network(&net, &calibration, u8_input)?;
    let v = weights_tool::quantize::verify::verify(&net, &qnet, &inputs)?;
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
        let (blob, _) = weights_tool::emit::blob_writer::write_blob(&qnet, Precision::Int8)?;
        let mut read: Vec<&std::path::Path> = vec![&checkpoint];
        read.extend(calib.iter().chain(&paths).map(PathBuf::as_path));
        let mut outputs = Outputs::new(&read);
        outputs.add(&path, &blob)?;
        outputs.commit()?;
        eprintln!("wrote the verified int8 blob to {}", path.display());
    }
    Ok(())
}
