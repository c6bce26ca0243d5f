//! The `weights-tool` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use panoloc::format::Precision;
use weights_tool::{convert, embed_all, inputs, inspect, AlignedBytes, ImportOptions};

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
        /// Image input size HxW.
        #[arg(long, default_value = "512x1024", value_parser = parse_size)]
        input_size: (usize, usize),
        /// Number of points of the point branch.
        #[arg(long, default_value_t = 4096)]
        points: usize,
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
        /// Image input size HxW.
        #[arg(long, default_value = "512x1024", value_parser = parse_size)]
        input_size: (usize, usize),
        /// Number of points of the point branch.
        #[arg(long, default_value_t = 4096)]
        points: usize,
        /// Compare an int8 blob taking raw u8 RGB input.
        #[arg(long)]
        u8_input: bool,
        /// Print JSON.
        #[arg(long)]
        json: bool,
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
    },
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
            precision,
            calib,
            u8_input,
            no_attention,
            emit_rs,
        } => {
            let precision = match precision {
                PrecisionArg::F32 => Precision::F32,
                PrecisionArg::F16 => Precision::F16,
                PrecisionArg::Int8 => Precision::Int8,
            };
            let opts = ImportOptions {
                input_size,
                points,
                no_attention,
            };
            if u8_input && precision != Precision::Int8 {
                bail!("--u8-input is for int8 image blobs (--precision int8)");
            }
            let converted = if precision == Precision::Int8 {
                if calib.is_empty() {
                    bail!("--precision int8 needs calibration inputs (--calib FILE...): activation scales are measured by running the float model on them");
                }
                let sd = weights_tool::checkpoint::load(&checkpoint)?;
                let branch = weights_tool::Variant::detect(&sd)?.branch();
                let inputs = load_inputs(&calib, branch, [input_size.0, input_size.1], points, 0)?;
                weights_tool::convert_int8_state_dict(&sd, &opts, &inputs, u8_input)
            } else {
                convert(&checkpoint, &opts, precision)
            };
            let (blob, stats, variant) =
                converted.with_context(|| format!("converting {}", checkpoint.display()))?;
            if no_attention
                && matches!(
                    variant,
                    weights_tool::Variant::Image {
                        attention: true,
                        ..
                    } | weights_tool::Variant::Points { attention: true }
                )
            {
                eprintln!("warning: --no-attention leaves out the squeeze-and-excitation weights this checkpoint carries; if they were trained, the descriptors change completely");
            }
            let report = inspect::inspect(AlignedBytes::new(&blob).bytes())?;
            std::fs::write(&output, &blob)
                .with_context(|| format!("writing {}", output.display()))?;
            println!(
                "{}: {} -> {} ({} bytes flash, {} bytes arena; live peak {} bytes)",
                checkpoint.display(),
                report.variant,
                output.display(),
                stats.blob_bytes,
                stats.arena_bytes,
                stats.peak_live_bytes
            );
            if let Some(path) = emit_rs {
                std::fs::write(&path, weights_tool::emit_rs::constants_rs(&report))
                    .with_context(|| format!("writing {}", path.display()))?;
            }
        }
        Command::Verify {
            checkpoint,
            calib,
            inputs: paths,
            input_size,
            points,
            u8_input,
            json,
        } => {
            let sd = weights_tool::checkpoint::load(&checkpoint)?;
            let opts = ImportOptions {
                input_size,
                points,
                no_attention: false,
            };
            let net = weights_tool::import::import(&sd, &opts)?;
            let hw = [input_size.0, input_size.1];
            let calib = load_inputs(&calib, net.branch, hw, points, 0)?;
            let inputs = load_inputs(&paths, net.branch, hw, points, 0)?;
            let calibration = weights_tool::calibrate::calibrate(&net, &calib)?;
            let features = weights_tool::features::feature_ranges(&net, &calib)?;
            let qnet = weights_tool::quantize_net::quantize_network(
                &net,
                &calibration,
                &features,
                u8_input,
            )?;
            let v = weights_tool::verify::verify(&net, &qnet, &inputs)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!("{:<40} {:<16} {:>9}", "layer", "op", "SQNR dB");
                for l in &v.layers {
                    println!("{:<40} {:<16} {:>9.2}", l.name, l.kind, l.sqnr_db);
                }
                println!(
                    "descriptor: cosine mean {:.4}, min {:.4}; max relative L2 {:.4}",
                    v.cosine_mean, v.cosine_min, v.max_rel_l2
                );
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
        } => {
            let bytes = AlignedBytes::read(&blob)?;
            let model = panoloc::Model::from_blob(bytes.bytes())
                .map_err(|e| anyhow::anyhow!("{}: {e}", blob.display()))?;
            let h = *model.header();
            let tensors = load_inputs(
                &paths,
                h.branch,
                [h.input_dims[1], h.input_dims[2]],
                h.input_dims[0],
                seed,
            )?;
            let out = embed_all(&bytes, &tensors)?;
            inputs::write_npy_f32(&output, tensors.len(), model.descriptor_len(), &out)?;
            println!(
                "wrote {} descriptor{} of {} floats to {}",
                tensors.len(),
                if tensors.len() == 1 { "" } else { "s" },
                model.descriptor_len(),
                output.display()
            );
        }
    }
    Ok(())
}

/// Loads the inputs of `branch`: images of `hw`, or clouds of `points` points.
fn load_inputs(
    paths: &[PathBuf],
    branch: panoloc::Branch,
    hw: [usize; 2],
    points: usize,
    seed: u64,
) -> Result<Vec<Vec<f32>>> {
    if paths.is_empty() {
        bail!("no inputs");
    }
    paths
        .iter()
        .map(|path| match branch {
            panoloc::Branch::Image => inputs::load_image(path, hw[0], hw[1]),
            panoloc::Branch::Points => inputs::load_points(path, points, seed),
        })
        .collect()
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

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    #[test]
    fn cli_is_well_formed() {
        super::Cli::command().debug_assert();
    }
}
