//! weights-tool: converts AE-CrossModal checkpoints into panoloc blobs,
//! inspects blobs and runs them on the host.

pub mod bench;
pub mod blob_file;
pub mod calibrate;
pub mod checkpoint;
pub mod database;
pub mod dataset;
pub mod db;
pub mod emit_rs;
pub mod eval;
pub mod features;
pub mod fold;
pub mod fuzzing;
pub mod import;
pub mod input_file;
pub mod inputs;
pub mod inspect;
pub mod localize;
pub mod network;
pub mod output;
pub mod plan;
pub mod quantize;
pub mod quantize_net;
pub mod sphere_grid;
pub mod verify;
pub mod write;

use std::path::Path;

use anyhow::{anyhow, Result};
use panoloc::format::Precision;

pub use blob_file::AlignedBytes;
pub use import::{ImportOptions, Variant};
pub use write::BlobStats;

/// Reads the tensors of a checkpoint that a conversion may use (see
/// [`import::is_model_tensor`]); the data of the others is never decoded.
pub fn load_model_checkpoint(path: &Path) -> Result<checkpoint::StateDict> {
    checkpoint::load_filtered(path, &import::is_model_tensor)
}

/// Reads a checkpoint and converts it to a blob.
pub fn convert(
    checkpoint: &Path,
    opts: &ImportOptions,
    precision: Precision,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    convert_state_dict(&load_model_checkpoint(checkpoint)?, opts, precision)
}

/// Converts a loaded state dict to a blob of `precision` (f32 or f16).
pub fn convert_state_dict(
    sd: &checkpoint::StateDict,
    opts: &ImportOptions,
    precision: Precision,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    let variant = Variant::detect(sd)?;
    let net = import::import(sd, opts)?;
    let (blob, stats) = write::write_blob(&net, precision)?;
    Ok((blob, stats, variant))
}

/// Reads a checkpoint and converts it to an int8 blob (see
/// [`convert_int8_state_dict`]).
pub fn convert_int8(
    checkpoint: &Path,
    opts: &ImportOptions,
    calibration: &[Vec<f32>],
    u8_input: bool,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    convert_int8_with(
        checkpoint,
        opts,
        calibration,
        u8_input,
        panoloc::Kernels::detect(),
    )
}

/// [`convert_int8`] with the kernel variant the conversion is asked to run
/// (see [`convert_int8_state_dict_with`]): the blob is the same for every
/// variant.
pub fn convert_int8_with(
    checkpoint: &Path,
    opts: &ImportOptions,
    calibration: &[Vec<f32>],
    u8_input: bool,
    kernels: panoloc::Kernels,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    convert_int8_state_dict_with(
        &load_model_checkpoint(checkpoint)?,
        opts,
        calibration,
        u8_input,
        kernels,
    )
}

/// Converts a loaded state dict to an int8 blob, with activation scales
/// calibrated by running the float network on `calibration` inputs; with
/// `u8_input` an image blob takes raw u8 RGB.
pub fn convert_int8_state_dict(
    sd: &checkpoint::StateDict,
    opts: &ImportOptions,
    calibration: &[Vec<f32>],
    u8_input: bool,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    convert_int8_state_dict_with(sd, opts, calibration, u8_input, panoloc::Kernels::detect())
}

/// [`convert_int8_state_dict`] asked to run kernel variant `kernels`. Every
/// numeric step of the conversion takes a reproducible path whatever the
/// variant: the float calibration runs use [`calibrate::reproducible`]
/// kernels (no FMA, the reference's summation order), so the same checkpoint
/// and calibration inputs give a byte-identical blob on every host and
/// build.
pub fn convert_int8_state_dict_with(
    sd: &checkpoint::StateDict,
    opts: &ImportOptions,
    calibration: &[Vec<f32>],
    u8_input: bool,
    kernels: panoloc::Kernels,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    let variant = Variant::detect(sd)?;
    let net = import::import(sd, opts)?;
    let measured = calibrate::calibrate_with(&net, calibration, kernels)?;
    let qnet = quantize_net::quantize_network(&net, &measured, u8_input)?;
    let (blob, stats) = write::write_blob(&qnet, Precision::Int8)?;
    Ok((blob, stats, variant))
}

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

/// Runs a blob on each input with `panoloc` and returns the descriptors
/// concatenated (`inputs.len() * descriptor_len` floats). Images are given
/// normalised (CHW f32); a u8-input blob gets them back as u8 RGB with its
/// normalisation (the reference's for a blob older than format version 3),
/// which is exact for tensors that came from u8 pixels. Uses [`RunLimits::default`].
pub fn embed_all(blob: &AlignedBytes, inputs: &[Vec<f32>]) -> Result<Vec<f32>> {
    embed_all_within(blob, inputs, &RunLimits::default())
}

/// [`embed_all`] refusing a blob whose arena or work exceeds `limits`.
pub fn embed_all_within(
    blob: &AlignedBytes,
    inputs: &[Vec<f32>],
    limits: &RunLimits,
) -> Result<Vec<f32>> {
    embed_all_with(blob, inputs, limits, panoloc::Kernels::detect())
}

/// [`embed_all_within`] running kernel variant `kernels`. The inputs are
/// shared out over the machine's cores, each with its own arena; every
/// descriptor depends on its input alone, so the split does not change them.
pub fn embed_all_with(
    blob: &AlignedBytes,
    inputs: &[Vec<f32>],
    limits: &RunLimits,
    kernels: panoloc::Kernels,
) -> Result<Vec<f32>> {
    let model = blob.model_with(kernels)?;
    check_limits(&model, inspect::inspect(blob.bytes())?.macs, limits)?;
    let dim = model.descriptor_len();
    let mut out = vec![0.0; inputs.len() * dim];
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_core = inputs.len().div_ceil(cores).max(1);
    std::thread::scope(|scope| {
        let workers: Vec<_> = inputs
            .chunks(per_core)
            .zip(out.chunks_mut(per_core * dim))
            .map(|(inputs, out)| scope.spawn(|| embed_into(&model, inputs, out)))
            .collect();
        workers.into_iter().try_for_each(|worker| {
            worker
                .join()
                .map_err(|_| anyhow!("an inference thread panicked"))?
        })
    })?;
    Ok(out)
}

/// Runs `model` on each input, one after the other in one arena, writing the
/// descriptors into `out` (`inputs.len() * descriptor_len` floats).
fn embed_into(model: &panoloc::Model<'_>, inputs: &[Vec<f32>], out: &mut [f32]) -> Result<()> {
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
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The small golden point branch (64 points) and its import options.
    fn small_point_branch() -> (checkpoint::StateDict, ImportOptions) {
        let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../host-tests/golden");
        let sd = load_model_checkpoint(&golden.join("point_plain.ckpt")).unwrap();
        let opts = ImportOptions {
            input_size: (16, 32),
            points: 64,
            no_attention: false,
            max_memory: import::DEFAULT_MAX_MEMORY,
            normalisation: inputs::REFERENCE_NORMALISATION,
        };
        (sd, opts)
    }

    /// `n` patterned point inputs of 64 points for [`small_point_branch`].
    fn patterned_points(n: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|k| {
                (0..64 * 3)
                    .map(|i| ((i * 7 + k * 13) % 17) as f32 * 0.1)
                    .collect()
            })
            .collect()
    }

    /// An int8 conversion runs the float network once per calibration input:
    /// the activation ranges, channel means and NetVLAD feature ranges come
    /// from one pass (there were two).
    #[test]
    fn int8_conversion_calibrates_in_one_pass() {
        let (sd, opts) = small_point_branch();
        let inputs = patterned_points(5);
        let net = import::import(&sd, &opts).unwrap();
        assert!(
            !features::unseen(&net).is_empty(),
            "the point branch has NetVLAD features to calibrate"
        );
        calibrate::FLOAT_RUNS.with(|n| n.set(0));
        let (blob, _, _) = convert_int8_state_dict(&sd, &opts, &inputs, false).unwrap();
        assert_eq!(calibrate::FLOAT_RUNS.with(|n| n.get()), inputs.len());
        let measured = calibrate::calibrate(&net, &inputs).unwrap();
        assert!(measured
            .features
            .values()
            .flatten()
            .all(|(lo, hi)| lo.is_finite() && lo <= hi));
        assert!(panoloc::Model::from_blob(AlignedBytes::new(&blob).bytes()).is_ok());
    }

    /// [`embed_all`] shares the inputs out over threads: each descriptor is
    /// the one its input gets alone, in the inputs' order.
    #[test]
    fn embedding_in_parallel_keeps_each_descriptor() {
        let (sd, opts) = small_point_branch();
        let blob = AlignedBytes::new(&convert_state_dict(&sd, &opts, Precision::F32).unwrap().0);
        let inputs = patterned_points(7);
        let all = embed_all(&blob, &inputs).unwrap();
        let alone: Vec<f32> = inputs
            .iter()
            .flat_map(|input| embed_all(&blob, std::slice::from_ref(input)).unwrap())
            .collect();
        assert_eq!(all, alone);
        assert!(embed_all(&blob, &[]).unwrap().is_empty());
    }
}
