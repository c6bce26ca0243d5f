//! `weights-tool embed`: a blob run on inputs, the descriptors written as `.npy`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use weights_tool::io::atomic_output::Outputs;
use weights_tool::io::inputs;
use weights_tool::{AlignedBytes, EmbedOptions, RunLimits};

use super::load_inputs;

/// Arguments of `embed`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The blob.
    pub blob: PathBuf,
    /// Inputs: `.npy` float32 [3,H,W] or PNG/JPEG for images; `.npy`
    /// float32 [N,3] or KITTI `.bin` for point clouds.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Where to write the descriptors.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Seed of the random point subset drawn from larger KITTI scans.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Refuse a blob whose arena is larger than this many bytes.
    #[arg(long, default_value_t = RunLimits::default().max_arena_bytes)]
    pub max_arena: usize,
    /// Refuse a blob whose inference takes more multiply-accumulates than this.
    #[arg(long, default_value_t = RunLimits::default().max_macs)]
    pub max_macs: u64,
}

/// Runs `embed`.
pub fn run(args: Args) -> Result<()> {
    let Args {
        blob,
        inputs: paths,
        output,
        seed,
        max_arena,
        max_macs,
    } = args;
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
    let opts = EmbedOptions {
        limits: RunLimits {
            max_arena_bytes: max_arena,
            max_macs,
        },
        progress: true,
        ..EmbedOptions::default()
    };
    let out = weights_tool::embed_all(&bytes, &tensors, &opts)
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
    Ok(())
}
