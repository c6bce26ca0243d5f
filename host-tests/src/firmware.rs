//! What the firmware example (`examples/firmware/`) includes: the int8 image
//! blob, its `--emit-rs` constants and a few query images, all generated from
//! committed golden files.
//!
//! Swapping the model is the one line [`MODEL`]; the command that writes the
//! files is
//!
//! ```sh
//! cargo run --release -p host-tests --example firmware_blobs   # -> examples/firmware/blobs/
//! ```

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use weights_tool::{AlignedBytes, ImportOptions};

use crate::{golden, image_inputs, read_u8};

/// The model the firmware runs: checkpoint, input size (H, W), calibration
/// images (`.npy` u8 `[m, H, W, 3]`, the first [`CALIBRATION`] used) and
/// query images (same form, the first [`QUERIES`] bundled).
pub struct FirmwareModel {
    /// Checkpoint, relative to `host-tests/golden/`.
    pub checkpoint: &'static str,
    /// Input height and width.
    pub input_size: (usize, usize),
    /// Calibration images in `host-tests/golden/`.
    pub calibration: &'static str,
    /// Query images in `host-tests/golden/`.
    pub queries: &'static str,
}

/// The model of the firmware example (swap this line for another model): the
/// demo AE-Spherical image model, calibrated on the training places the main
/// job calibrates on, so the firmware's descriptors are the main job's.
pub const MODEL: FirmwareModel = FirmwareModel {
    checkpoint: "../../examples/demo-world/models/image_ae_spherical.pth.tar",
    input_size: (64, 128),
    calibration: "demo/calib_images.npy",
    queries: "demo/images.npy",
};

/// The committed small models (`host-tests/golden/`, 64x128, random
/// weights), by name, for measurements: `firmware_blobs --model NAME`.
/// `ae_spherical` and `ae_resnet` (or `scnn` and `resnet`) differ only in
/// the spherical sampling, so their convolutions compare the gather table
/// against plain padding.
pub const SMALL_MODELS: [(&str, FirmwareModel); 4] = [
    ("ae_spherical", small("image_ae_spherical.pth.tar")),
    ("ae_resnet", small("image_ae_resnet.pth.tar")),
    ("scnn", small("image_scnn.pth.tar")),
    ("resnet", small("image_resnet.pth.tar")),
];

/// A committed small model, calibrated on `extra_images.npy` (whose first 24
/// images are the calibration set), queried with `images.npy`.
const fn small(checkpoint: &'static str) -> FirmwareModel {
    FirmwareModel {
        checkpoint,
        input_size: (64, 128),
        calibration: "extra_images.npy",
        queries: "images.npy",
    }
}

/// Calibration images used.
pub const CALIBRATION: usize = 16;
/// Query images bundled into the firmware (few, to keep the QEMU run short).
pub const QUERIES: usize = 3;

/// File names in the blob folder.
pub const BLOB_FILE: &str = "image.blob";
/// The `--emit-rs` constants of [`BLOB_FILE`].
pub const CONSTANTS_FILE: &str = "image_blob.rs";
/// The query images, raw u8 RGB HWC, concatenated.
pub const QUERIES_FILE: &str = "queries.rgb";
/// With an f32 blob: the first query image normalised (the CHW floats
/// `Model::embed_image` takes), little-endian f32.
pub const QUERIES_F32_FILE: &str = "queries.f32";

/// The firmware's default blob folder, `examples/firmware/blobs/`.
pub fn default_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/firmware/blobs")
}

/// What [`write_firmware_files`] wrote.
pub struct FirmwareFiles {
    /// The int8, u8-input blob.
    pub blob: AlignedBytes,
    /// The query images, each raw u8 RGB HWC.
    pub queries: Vec<Vec<u8>>,
}

/// Converts [`MODEL`] to int8 with u8 input (calibrated on the first
/// [`CALIBRATION`] images) and writes [`BLOB_FILE`], [`CONSTANTS_FILE`] and
/// [`QUERIES_FILE`] into `dir`.
pub fn write_firmware_files(dir: &Path) -> Result<FirmwareFiles> {
    write_firmware_files_for(&MODEL, false, dir)
}

/// [`write_firmware_files`] for `model`; with `f32`, an f32 blob (f32 CHW
/// input) instead, and also [`QUERIES_F32_FILE`] (for the firmware's
/// `f32-input` feature: the int8 / f32 comparison on the same model).
pub fn write_firmware_files_for(
    model: &FirmwareModel,
    f32: bool,
    dir: &Path,
) -> Result<FirmwareFiles> {
    let opts = ImportOptions {
        input_size: model.input_size,
        points: 4096,
        no_attention: false,
        max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
        normalisation: weights_tool::inputs::REFERENCE_NORMALISATION,
    };
    let mut calib = image_inputs(&golden(model.calibration))?;
    ensure!(
        calib.len() >= CALIBRATION,
        "{} calibration images",
        calib.len()
    );
    calib.truncate(CALIBRATION);
    let sd = weights_tool::checkpoint::load(&golden(model.checkpoint))?;
    let (blob, _, _) = if f32 {
        weights_tool::convert_state_dict(&sd, &opts, panoloc::format::Precision::F32)?
    } else {
        weights_tool::convert_int8_state_dict(&sd, &opts, &calib, true)?
    };
    let report = weights_tool::inspect::inspect(AlignedBytes::new(&blob).bytes())?;

    let (shape, rgb) = read_u8(&golden(model.queries))?;
    let (h, w) = model.input_size;
    ensure!(
        shape.len() == 4 && shape[0] >= QUERIES && shape[1..] == [h, w, 3],
        "{}: shape {shape:?}, want [>= {QUERIES}, {h}, {w}, 3]",
        model.queries
    );
    let queries: Vec<Vec<u8>> = rgb
        .chunks_exact(h * w * 3)
        .take(QUERIES)
        .map(<[u8]>::to_vec)
        .collect();

    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    write(BLOB_FILE, &blob)?;
    write(
        CONSTANTS_FILE,
        weights_tool::emit_rs::constants_rs(&report).as_bytes(),
    )?;
    write(QUERIES_FILE, &queries.concat())?;
    if f32 {
        // One query: the demo model's f32 blob nearly fills the board's
        // 4 MiB of flash.
        let floats: Vec<u8> = queries
            .iter()
            .take(1)
            .flat_map(|q| {
                weights_tool::inputs::normalize_rgb(
                    q,
                    h,
                    w,
                    &weights_tool::inputs::REFERENCE_NORMALISATION,
                )
            })
            .flat_map(f32::to_le_bytes)
            .collect();
        write(QUERIES_F32_FILE, &floats)?;
    }
    Ok(FirmwareFiles {
        blob: AlignedBytes::new(&blob),
        queries,
    })
}

/// FNV-1a (64-bit) of the descriptor's f32 bit patterns, little-endian: the
/// hash the firmware prints.
pub fn descriptor_hash(desc: &[f32]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in desc.iter().flat_map(|v| v.to_bits().to_le_bytes()) {
        h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
