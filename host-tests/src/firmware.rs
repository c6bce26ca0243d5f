//! What the firmware example (`examples/firmware/`) includes: the int8 image
//! blob, its `--emit-rs` constants, the int8 database of demo town 1's whole
//! map and its query drive's first images, all generated from committed
//! files (the demo checkpoints and the demo world's generator; the committed
//! small models take golden calibration and query images).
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

/// The model the firmware runs: checkpoint, input size (H, W) and where its
/// calibration, queries and database come from.
pub struct FirmwareModel {
    /// Checkpoint, relative to `host-tests/golden/`.
    pub checkpoint: &'static str,
    /// Input height and width.
    pub input_size: (usize, usize),
    /// Calibration, queries and database.
    pub data: FirmwareData,
}

/// Where a firmware model's calibration, queries and database come from.
pub enum FirmwareData {
    /// The demo world (the demo models): calibrated as the main job
    /// (`panoloc_demo::convert_image`), the first [`QUERIES`] images of
    /// town 1's query drive, and the main job's int8 database of its whole
    /// mapping drive (`panoloc_demo::build_database`).
    DemoWorld,
    /// Files in `host-tests/golden/` (u8 `[m, H, W, 3]`): calibration images
    /// (the first [`CALIBRATION`] used) and query images (the first
    /// [`QUERIES`] bundled), with a database of the queries' own descriptors
    /// (place ids 0, 1, ...; for models without a point branch).
    Golden {
        /// Calibration images.
        calibration: &'static str,
        /// Query images.
        queries: &'static str,
    },
}

/// The model of the firmware example (swap this line for another model): the
/// demo AE-Spherical image model, calibrated on the training places the main
/// job calibrates on, so the firmware's descriptors are the main job's.
pub const MODEL: FirmwareModel = FirmwareModel {
    checkpoint: "../../examples/demo-world/models/image_ae_spherical.pth.tar",
    input_size: (64, 128),
    data: FirmwareData::DemoWorld,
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
        data: FirmwareData::Golden {
            calibration: "extra_images.npy",
            queries: "images.npy",
        },
    }
}

/// Calibration images used of a [`FirmwareData::Golden`] file.
pub const CALIBRATION: usize = 16;
/// Query images bundled into the firmware (few, to keep the QEMU run short).
pub const QUERIES: usize = 3;

/// File names in the blob folder.
pub const BLOB_FILE: &str = "image.blob";
/// The `--emit-rs` constants of [`BLOB_FILE`].
pub const CONSTANTS_FILE: &str = "image_blob.rs";
/// The query images, raw u8 RGB HWC, concatenated.
pub const QUERIES_FILE: &str = "queries.rgb";
/// The int8 database blob the queries are matched against.
pub const DATABASE_FILE: &str = "database.blob";
/// The checkpoint of the point branch trained with [`MODEL`].
pub const DEMO_POINT_CHECKPOINT: &str = "../../examples/demo-world/models/point_ae_spherical.ckpt";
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
    /// Per query, the place id of the database entry nearest to its true
    /// position (the match to hope for; the firmware test checks the
    /// firmware's matches against the host's, and only prints these).
    pub true_place_ids: Vec<u32>,
    /// The int8 database blob.
    pub database: AlignedBytes,
}

/// Converts [`MODEL`] to int8 with u8 input and writes [`BLOB_FILE`], [`CONSTANTS_FILE`],
/// [`QUERIES_FILE`] and [`DATABASE_FILE`] into `dir`.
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
    let sd = weights_tool::checkpoint::load(&golden(model.checkpoint))?;
    let opts = ImportOptions {
        input_size: model.input_size,
        points: 4096,
        no_attention: false,
        max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
        normalisation: weights_tool::io::inputs::REFERENCE_NORMALISATION,
    };
    let float_blob = || -> Result<AlignedBytes> {
        let (blob, _, _) = weights_tool::convert_state_dict(
            &sd,
            &weights_tool::ConvertOptions::float(opts, panoloc::format::Precision::F32),
        )?;
        Ok(AlignedBytes::new(&blob))
    };
    let (h, w) = model.input_size;
    let (blob, queries, true_place_ids, database) = match model.data {
        FirmwareData::DemoWorld => {
            let world = demo_world::World::generate(&demo_world::WorldConfig::default());
            let blob = if f32 {
                float_blob()?
            } else {
                panoloc_demo::convert_image(
                    &panoloc_demo::calibration_world(),
                    &golden(model.checkpoint),
                    panoloc_demo::CALIBRATION_STRIDE,
                )?
            };
            let (queries, ids, database) = demo_queries_and_database(&world, (h, w))?;
            (blob, queries, ids, database)
        }
        FirmwareData::Golden {
            calibration,
            queries,
        } => {
            let blob = if f32 {
                float_blob()?
            } else {
                let mut calib = image_inputs(&golden(calibration))?;
                ensure!(
                    calib.len() >= CALIBRATION,
                    "{} calibration images",
                    calib.len()
                );
                calib.truncate(CALIBRATION);
                let (blob, _, _) = weights_tool::convert_state_dict(
                    &sd,
                    &weights_tool::ConvertOptions {
                        u8_input: true,
                        ..weights_tool::ConvertOptions::int8(opts, &calib)
                    },
                )?;
                AlignedBytes::new(&blob)
            };
            let (shape, rgb) = read_u8(&golden(queries))?;
            ensure!(
                shape.len() == 4 && shape[0] >= QUERIES && shape[1..] == [h, w, 3],
                "{queries}: shape {shape:?}, want [>= {QUERIES}, {h}, {w}, 3]",
            );
            let queries: Vec<Vec<u8>> = rgb
                .chunks_exact(h * w * 3)
                .take(QUERIES)
                .map(<[u8]>::to_vec)
                .collect();
            let database = self_database(blob.bytes(), &queries)?;
            let ids = (0..queries.len() as u32).collect();
            (blob, queries, ids, database)
        }
    };
    let report = weights_tool::inspect::inspect(blob.bytes())?;

    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    write(BLOB_FILE, blob.bytes())?;
    write(
        CONSTANTS_FILE,
        weights_tool::emit::rust_constants::constants_rs(&report).as_bytes(),
    )?;
    write(QUERIES_FILE, &queries.concat())?;
    write(DATABASE_FILE, database.bytes())?;
    if f32 {
        // One query: the demo model's f32 blob nearly fills the board's
        // 4 MiB of flash.
        let floats: Vec<u8> = queries
            .iter()
            .take(1)
            .flat_map(|q| {
                weights_tool::io::inputs::normalize_rgb(
                    q,
                    h,
                    w,
                    &weights_tool::io::inputs::REFERENCE_NORMALISATION,
                )
            })
            .flat_map(f32::to_le_bytes)
            .collect();
        write(QUERIES_F32_FILE, &floats)?;
    }
    Ok(FirmwareFiles {
        blob,
        queries,
        true_place_ids,
        database,
    })
}

/// Demo town 1's first [`QUERIES`] query-drive images (raw u8 RGB), the
/// place ids of the map places nearest to them, and the main job's int8
/// database of the whole mapping drive.
fn demo_queries_and_database(
    world: &demo_world::World,
    (h, w): (usize, usize),
) -> Result<(Vec<Vec<u8>>, Vec<u32>, AlignedBytes)> {
    let config = world.config();
    ensure!(
        (config.image_height as usize, config.image_width as usize) == (h, w),
        "the demo world renders {}x{}, the model takes {h}x{w}",
        config.image_height,
        config.image_width
    );
    let poses = world.poses_of(demo_world::Traversal::Query(1));
    let poses = poses.get(..QUERIES).context("too few queries")?;
    let queries = poses
        .iter()
        .map(|p| world.render_image(p).into_raw())
        .collect();
    let database = panoloc_demo::build_database(
        world,
        &panoloc_demo::calibration_world(),
        &golden(DEMO_POINT_CHECKPOINT),
        panoloc_demo::CALIBRATION_STRIDE,
    )?
    .blob;
    let map = world.poses_of(demo_world::Traversal::Map);
    let nearest = poses
        .iter()
        .map(|q| {
            let d2 = |p: &demo_world::Pose| (p.x - q.x).powi(2) + (p.y - q.y).powi(2);
            map.iter()
                .min_by(|a, b| d2(a).total_cmp(&d2(b)))
                .map_or(u32::MAX, |p| p.id)
        })
        .collect();
    Ok((queries, nearest, database))
}

/// An int8 database of the queries' own descriptors under `blob` (place
/// id = query index, positions 10 m apart), for models without a point
/// branch.
fn self_database(blob: &[u8], queries: &[Vec<u8>]) -> Result<AlignedBytes> {
    let model = panoloc::Model::from_blob(blob).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut desc = vec![0.0f32; model.descriptor_len()];
    let mut descriptors = Vec::new();
    for q in queries {
        // A float blob normalises the bytes with its stored values.
        model
            .embed_image_u8(q, &mut arena, &mut desc)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        descriptors.extend_from_slice(&desc);
    }
    let n = queries.len();
    let entries = weights_tool::db::blob::DatabaseEntries {
        dim: desc.len(),
        descriptors,
        place_ids: (0..n as u32).collect(),
        positions: (0..n).map(|i| [10.0 * i as f32, 0.0]).collect(),
        headings: None,
    };
    weights_tool::db::blob::build_blob(&entries, panoloc::format::database::Storage::I8, 5.0)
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
