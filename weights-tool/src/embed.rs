//! Running blobs on the host: descriptors of many inputs, shared out over the
//! machine's cores, within limits on arena size and work.

use anyhow::{anyhow, Result};
use indicatif::{ProgressBar, ProgressStyle};

use crate::io::inputs;
use crate::{inspect, AlignedBytes};

/// Limits on what running a blob on the host may take.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RunLimits {
    /// Largest arena to allocate, in bytes.
    pub max_arena_bytes: usize,
    /// Largest number of multiply-accumulates of one inference (as `inspect`
    /// counts them).
    pub max_macs: u64,
}

impl Default for RunLimits {
    /// 1 GiB of arena (a 512x1024 ResNet-18 needs about 11 MB) and 10^11
    /// MACs per inference (the same model takes about 2 * 10^10).
    fn default() -> Self {
        RunLimits {
            max_arena_bytes: 1 << 30,
            max_macs: 100_000_000_000,
        }
    }
}

/// Refuses `model`, whose inference takes `macs` multiply-accumulates, if
/// its arena or work exceeds `limits`.
pub fn check_limits(model: &panoloc::Model<'_>, macs: u64, limits: &RunLimits) -> Result<()> {
    anyhow::ensure!(
        model.arena_bytes() <= limits.max_arena_bytes,
        "the blob asks for a {} byte arena, more than the limit of {} bytes (raise it with \
         --max-arena)",
        model.arena_bytes(),
        limits.max_arena_bytes
    );
    anyhow::ensure!(
        macs <= limits.max_macs,
        "one inference of this blob takes {macs} multiply-accumulates, more than the limit of \
         {} (raise it with --max-macs)",
        limits.max_macs
    );
    Ok(())
}

/// How [`embed_all`] runs a blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EmbedOptions {
    /// Refuse a blob whose arena or work exceeds these.
    pub limits: RunLimits,
    /// The kernel variant to run.
    pub kernels: panoloc::Kernels,
    /// Show a progress bar on stderr (drawn only on a terminal).
    pub progress: bool,
}

impl Default for EmbedOptions {
    /// [`RunLimits::default`], the fastest kernels of this CPU, no progress bar.
    fn default() -> Self {
        EmbedOptions {
            limits: RunLimits::default(),
            kernels: panoloc::Kernels::detect(),
            progress: false,
        }
    }
}

/// Runs a blob on each input with `panoloc` and returns the descriptors
/// concatenated (`inputs.len() * descriptor_len` floats). Images are given
/// normalised (CHW f32); a u8-input blob gets them back as u8 RGB with its
/// normalisation (the reference's for a blob older than format version 3),
/// which is exact for tensors that came from u8 pixels. The inputs are
/// shared out over the machine's cores, each with its own arena; every
/// descriptor depends on its input alone, so the split does not change them.
pub fn embed_all(
    blob: &AlignedBytes,
    inputs: &[Vec<f32>],
    opts: &EmbedOptions,
) -> Result<Vec<f32>> {
    let model = blob.model_with(opts.kernels)?;
    check_limits(&model, inspect::inspect(blob.bytes())?.macs, &opts.limits)?;
    let dim = model.descriptor_len();
    let mut out = vec![0.0; inputs.len() * dim];
    let bar = if opts.progress {
        ProgressBar::new(inputs.len() as u64).with_style(
            ProgressStyle::with_template("embedding {bar:30} {pos}/{len} inputs ({eta})")
                .expect("valid template"),
        )
    } else {
        ProgressBar::hidden()
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_core = inputs.len().div_ceil(cores).max(1);
    std::thread::scope(|scope| {
        let workers: Vec<_> = inputs
            .chunks(per_core)
            .zip(out.chunks_mut(per_core * dim))
            .map(|(inputs, out)| scope.spawn(|| embed_into(&model, inputs, out, &bar)))
            .collect();
        workers.into_iter().try_for_each(|worker| {
            worker
                .join()
                .map_err(|_| anyhow!("an inference thread panicked"))?
        })
    })?;
    bar.finish_and_clear();
    Ok(out)
}

/// Runs `model` on each input, one after the other in one arena, writing the
/// descriptors into `out` (`inputs.len() * descriptor_len` floats) and
/// counting each on `bar`.
fn embed_into(
    model: &panoloc::Model<'_>,
    inputs: &[Vec<f32>],
    out: &mut [f32],
    bar: &ProgressBar,
) -> Result<()> {
    let mut arena = Vec::new();
    arena
        .try_reserve_exact(model.arena_bytes())
        .map_err(|e| anyhow!("allocating the {} byte arena: {e}", model.arena_bytes()))?;
    arena.resize(model.arena_bytes(), 0u8);
    for (input, desc) in inputs
        .iter()
        .zip(out.chunks_exact_mut(model.descriptor_len()))
    {
        match model.header().branch {
            panoloc::Branch::Image if model.header().u8_input => {
                let norm = model
                    .normalisation()
                    .unwrap_or(inputs::REFERENCE_NORMALISATION);
                model.embed_image_u8(&inputs::denormalize_rgb(input, &norm), &mut arena, desc)
            }
            panoloc::Branch::Image => model.embed_image(input, &mut arena, desc),
            panoloc::Branch::Points => model.embed_points(input, &mut arena, desc),
        }
        .map_err(|e| anyhow!("inference failed: {e}"))?;
        bar.inc(1);
    }
    Ok(())
}
