//! The conversion pipeline: a checkpoint read, imported as a host network,
//! quantized to int8 if asked, planned and written as a blob.

use std::path::Path;

use anyhow::{ensure, Result};
use panoloc::format::Precision;

use crate::checkpoint::{self, StateDict};
use crate::emit::blob_writer::{write_blob, BlobStats};
use crate::import::{self, ImportOptions, Variant};
use crate::quantize::{calibrate, lower};

/// What a conversion makes: the blob's precision and, for int8, its
/// calibration inputs and input type.
#[derive(Clone, Copy, Debug)]
pub struct ConvertOptions<'a> {
    /// Input size, point count, attention, memory limit, normalisation.
    pub import: ImportOptions,
    /// Weight precision of the blob.
    pub precision: Precision,
    /// Int8: the inputs activation scales are calibrated on (the inputs
    /// `embed` takes); empty for f32 and f16.
    pub calibration: &'a [Vec<f32>],
    /// Int8 image blobs: take raw u8 RGB input.
    pub u8_input: bool,
    /// The kernel variant the calibration runs are asked to run. The blob is
    /// the same for every variant: calibration runs the variant's
    /// [`calibrate::reproducible`] kernels (no FMA, the reference's
    /// summation order), so the same checkpoint and calibration inputs give
    /// a byte-identical blob on every host and build.
    pub kernels: panoloc::Kernels,
}

impl ConvertOptions<'static> {
    /// A float (f32 or f16) conversion.
    pub fn float(import: ImportOptions, precision: Precision) -> Self {
        ConvertOptions {
            import,
            precision,
            calibration: &[],
            u8_input: false,
            kernels: panoloc::Kernels::detect(),
        }
    }
}

impl<'a> ConvertOptions<'a> {
    /// An int8 conversion calibrated on `calibration`, taking float input.
    pub fn int8(import: ImportOptions, calibration: &'a [Vec<f32>]) -> Self {
        ConvertOptions {
            import,
            precision: Precision::Int8,
            calibration,
            u8_input: false,
            kernels: panoloc::Kernels::detect(),
        }
    }
}

/// Reads the tensors of a checkpoint that a conversion may use (see
/// [`import::is_model_tensor`]); the data of the others is never decoded.
pub fn load_model_checkpoint(path: &Path) -> Result<StateDict> {
    checkpoint::load_filtered(path, &import::is_model_tensor)
}

/// Reads a checkpoint and converts it to a blob (see [`convert_state_dict`]).
pub fn convert(checkpoint: &Path, opts: &ConvertOptions) -> Result<(Vec<u8>, BlobStats, Variant)> {
    convert_state_dict(&load_model_checkpoint(checkpoint)?, opts)
}

/// Converts a loaded state dict to a blob of `opts.precision`; an int8 blob
/// has its activation scales calibrated by running the float network on
/// `opts.calibration`.
pub fn convert_state_dict(
    sd: &StateDict,
    opts: &ConvertOptions,
) -> Result<(Vec<u8>, BlobStats, Variant)> {
    let variant = Variant::detect(sd)?;
    let net = import::import(sd, &opts.import)?;
    let (blob, stats) = if opts.precision == Precision::Int8 {
        let measured = calibrate::calibrate_with(&net, opts.calibration, opts.kernels)?;
        let qnet = lower::quantize_network(&net, &measured, opts.u8_input)?;
        write_blob(&qnet, Precision::Int8)?
    } else {
        ensure!(
            opts.calibration.is_empty() && !opts.u8_input,
            "calibration inputs and u8 input are for int8 conversions; this one is {:?}",
            opts.precision
        );
        write_blob(&net, opts.precision)?
    };
    Ok((blob, stats, variant))
}

#[cfg(test)]
mod tests;
