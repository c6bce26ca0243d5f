//! The subcommands of the `weights-tool` command line, one module each, and
//! the argument parsers and input loading they share.

use std::path::PathBuf;

use anyhow::{bail, Result};
use weights_tool::io::inputs;
use weights_tool::{ImportOptions, Variant};

pub mod bench;
pub mod convert;
pub mod db;
pub mod embed;
pub mod inspect;
pub mod verify;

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

/// `--isa`: a kernel variant by its name (`panoloc::Isa::name`).
fn parse_isa(name: &str) -> std::result::Result<panoloc::Isa, String> {
    panoloc::Isa::from_name(name).ok_or_else(|| {
        let names: Vec<&str> = panoloc::Isa::ALL.iter().map(|i| i.name()).collect();
        format!("no kernel variant {name:?} (one of {})", names.join(", "))
    })
}
