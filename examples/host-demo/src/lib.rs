//! The main job: localize a robot's 360 images in the LiDAR map of a demo
//! town the models never saw.
//!
//! [`run`] generates a town (`demo-world`, town 1 by default; the demo
//! models are trained on towns 101-108), converts the bundled demo
//! checkpoints to int8 blobs (the image blob taking raw u8 RGB, as a camera
//! gives it) calibrated in a training town, builds the database from every
//! place of the town's mapping drive, and localizes every frame of its first
//! query drive with `panoloc`: the single-shot match (`top_k`) and the
//! sequence filter (`Localizer`) fed with the drive's wheel odometry.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use demo_world::{Pose, Traversal, World, WorldConfig};
use panoloc::format::database::Storage;
use panoloc::{Database, LocalizerConfig, Model};
use rayon::prelude::*;
use weights_tool::db::blob::{build_blob, DatabaseEntries};
use weights_tool::db::drive::{run_drive, DriveSummary, Frame, FrameResult, OdometryError};
use weights_tool::db::recall::{recall, Recall};
use weights_tool::io::inputs;
use weights_tool::{convert, AlignedBytes, ConvertOptions, ImportOptions};

pub mod picture;

/// The bundled demo checkpoints (`host-tests/reference/train_demo.py`).
pub fn model_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../demo-world/models")
        .join(name)
}

/// The town the main job localizes in by default (never trained on).
pub const TOWN: u64 = 1;

/// The town the int8 blobs are calibrated in: the first training town.
pub const CALIBRATION_TOWN: u64 = 101;

/// The default calibration stride: every pose of [`CALIBRATION_TOWN`] whose
/// id is a multiple of it (about 350 places).
pub const CALIBRATION_STRIDE: u32 = 4;

/// What to run.
#[derive(Clone, Debug)]
pub struct Options {
    /// The town (`demo-world --seed`).
    pub town: u64,
    /// Carry the query drive once to another part of the route, the odometry
    /// unaware (`demo-world --kidnap`).
    pub kidnap: bool,
    /// The image checkpoint (an image branch of the demo models).
    pub image_checkpoint: PathBuf,
    /// The point checkpoint trained with it.
    pub point_checkpoint: PathBuf,
    /// Localize only the first this many frames of the query drive.
    pub max_queries: Option<usize>,
    /// The int8 blobs are calibrated on the poses of [`CALIBRATION_TOWN`]
    /// whose id is a multiple of this.
    pub calibration_stride: u32,
    /// The sequence filter's parameters.
    pub filter: LocalizerConfig,
    /// The odometry error the filter assumes.
    pub odometry: OdometryError,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            town: TOWN,
            kidnap: false,
            image_checkpoint: model_path("image_ae_spherical.pth.tar"),
            point_checkpoint: model_path("point_ae_spherical.ckpt"),
            max_queries: None,
            calibration_stride: CALIBRATION_STRIDE,
            filter: LocalizerConfig::DEFAULT,
            odometry: OdometryError::DEFAULT,
        }
    }
}

/// Everything the main job measured.
pub struct Report {
    /// The town that was generated.
    pub world: World,
    /// Image blob bytes, point blob bytes, database blob bytes.
    pub flash_bytes: [usize; 3],
    /// Arena bytes of the image blob.
    pub image_arena_bytes: usize,
    /// Database entries.
    pub database_entries: usize,
    /// Per frame, in driving order: single shot and filter.
    pub frames: Vec<FrameResult>,
    /// Per frame: time to embed the image and search the database.
    pub times: Vec<Duration>,
    /// The drive's figures.
    pub summary: DriveSummary,
    /// Single-shot recall (2D->3D) of the int8 blobs on these frames.
    pub recall: Recall,
    /// The positive radius, metres.
    pub radius_m: f32,
    /// Wall time of each stage: towns (with the query and calibration
    /// images), image conversion, database (sub-maps, point conversion,
    /// embedding), localization.
    pub stages: [Duration; 4],
}

/// The town of [`CALIBRATION_TOWN`].
pub fn calibration_world() -> World {
    World::generate(&WorldConfig {
        seed: CALIBRATION_TOWN,
        ..WorldConfig::default()
    })
}

/// The poses of every drive of `world` whose id is a multiple of `stride`:
/// the inputs `convert --calib` takes in the README's commands, so the main
/// job's blobs are the ones those commands make.
pub fn calibration_poses(world: &World, stride: u32) -> Vec<Pose> {
    world
        .poses()
        .iter()
        .filter(|p| p.id % stride.max(1) == 0)
        .copied()
        .collect()
}

fn xyz(submap: &[[f32; 4]]) -> Vec<f32> {
    submap.iter().flat_map(|p| [p[0], p[1], p[2]]).collect()
}

/// How the demo checkpoints convert: the world's image size and point count,
/// the reference's image normalisation.
pub fn import_options(world: &World) -> ImportOptions {
    let config = world.config();
    ImportOptions {
        input_size: (config.image_height as usize, config.image_width as usize),
        points: config.points,
        no_attention: false,
        max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
        normalisation: inputs::REFERENCE_NORMALISATION,
    }
}

/// The main job's image blob: `image_checkpoint` converted to int8 with raw
/// u8 input, calibrated on the images of [`calibration_poses`] of `calib`.
pub fn convert_image(
    calib: &World,
    image_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<AlignedBytes> {
    let config = calib.config();
    let (h, w) = (config.image_height as usize, config.image_width as usize);
    let calib_images: Vec<Vec<f32>> = calibration_poses(calib, calibration_stride)
        .par_iter()
        .map(|p| {
            let rgb = calib.render_image(p).into_raw();
            inputs::normalize_rgb(&rgb, h, w, &inputs::REFERENCE_NORMALISATION)
        })
        .collect();
    let (blob, _, _) = convert(
        image_checkpoint,
        &ConvertOptions {
            u8_input: true,
            ..ConvertOptions::int8(import_options(calib), &calib_images)
        },
    )
    .with_context(|| format!("converting {}", image_checkpoint.display()))?;
    Ok(AlignedBytes::new(&blob))
}

/// The main job's point blob: `point_checkpoint` converted to int8,
/// calibrated on the sub-maps of [`calibration_poses`] of `calib`.
pub fn convert_points(
    calib: &World,
    point_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<AlignedBytes> {
    let calib_submaps: Vec<Vec<f32>> = calib
        .submaps(&calibration_poses(calib, calibration_stride))
        .iter()
        .map(|s| xyz(s))
        .collect();
    let (blob, _, _) = convert(
        point_checkpoint,
        &ConvertOptions::int8(import_options(calib), &calib_submaps),
    )
    .with_context(|| format!("converting {}", point_checkpoint.display()))?;
    Ok(AlignedBytes::new(&blob))
}

/// The demo database and the point blob it was made with.
pub struct DemoDatabase {
    /// The int8 point blob.
    pub point_blob: AlignedBytes,
    /// The int8 database blob of every place of the mapping drive.
    pub blob: AlignedBytes,
}

/// Builds the main job's database: the point checkpoint converted to int8
/// (calibrated in `calib`, see [`convert_points`]) and an int8 database of
/// every sub-map of `world`'s mapping drive with the positive radius.
pub fn build_database(
    world: &World,
    calib: &World,
    point_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<DemoDatabase> {
    let (point_blob, entries) =
        database_entries(world, calib, point_checkpoint, calibration_stride)?;
    let radius = world.config().positive_radius_m;
    let blob = build_blob(&entries, Storage::I8, radius)?;
    Ok(DemoDatabase { point_blob, blob })
}

/// The point blob and the f32 database entries [`build_database`] stores
/// (the descriptors as the int8 point blob outputs them, before storage).
pub fn database_entries(
    world: &World,
    calib: &World,
    point_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<(AlignedBytes, DatabaseEntries)> {
    let map = world.poses_of(Traversal::Map);
    let point_blob = convert_points(calib, point_checkpoint, calibration_stride)?;
    let point_model = Model::from_blob(point_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let d = point_model.descriptor_len();
    let descriptors: Vec<f32> = world
        .submaps(map)
        .par_iter()
        .map_init(
            || vec![0u8; point_model.arena_bytes()],
            |arena, submap| {
                let mut desc = vec![0.0; d];
                point_model
                    .embed_points(&xyz(submap), arena, &mut desc)
                    .map(|_| desc)
                    .map_err(|e| anyhow!("embedding a sub-map: {e}"))
            },
        )
        .collect::<Result<Vec<_>>>()?
        .concat();
    let entries = DatabaseEntries {
        dim: d,
        descriptors,
        place_ids: map.iter().map(|p| p.id).collect(),
        positions: map.iter().map(|p| [p.x, p.y]).collect(),
        headings: Some(map.iter().map(|p| p.heading).collect()),
    };
    Ok((point_blob, entries))
}

/// Runs the main job.
pub fn run(opts: &Options) -> Result<Report> {
    let t0 = Instant::now();
    let config = WorldConfig {
        seed: opts.town,
        kidnap: opts.kidnap,
        ..WorldConfig::default()
    };
    let (world, calib) = rayon::join(|| World::generate(&config), calibration_world);
    let mut queries = world.poses_of(Traversal::Query(1)).to_vec();
    if let Some(n) = opts.max_queries {
        queries.truncate(n);
    }
    let query_images: Vec<Vec<u8>> = queries
        .par_iter()
        .map(|p| world.render_image(p).into_raw())
        .collect();
    let t_world = t0.elapsed();

    let t1 = Instant::now();
    let image_blob = convert_image(&calib, &opts.image_checkpoint, opts.calibration_stride)?;
    let t_convert = t1.elapsed();

    let t2 = Instant::now();
    let DemoDatabase {
        point_blob,
        blob: db_blob,
    } = build_database(
        &world,
        &calib,
        &opts.point_checkpoint,
        opts.calibration_stride,
    )?;
    let radius = config.positive_radius_m;
    let db = Database::from_blob(db_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let t_database = t2.elapsed();

    // Localization: one frame after another, as on the device.
    let t3 = Instant::now();
    let image_model = Model::from_blob(image_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let mut arena = vec![0u8; image_model.arena_bytes()];
    let mut scratch = vec![0i8; db.scratch_bytes()];
    let mut desc = vec![0.0f32; image_model.descriptor_len()];
    let mut descriptors = Vec::with_capacity(queries.len() * db.dim());
    let mut times = Vec::with_capacity(queries.len());
    for (pose, rgb) in queries.iter().zip(&query_images) {
        let start = Instant::now();
        image_model
            .embed_image_u8(rgb, &mut arena, &mut desc)
            .map_err(|e| anyhow!("embedding query {}: {e}", pose.id))?;
        db.top_k::<1>(&desc, &mut scratch)
            .map_err(|e| anyhow!("search: {e}"))?;
        times.push(start.elapsed());
        descriptors.extend_from_slice(&desc);
    }
    let frames: Vec<Frame> = queries
        .iter()
        .map(|p| Frame {
            id: p.id,
            position: [p.x, p.y],
            odometry_m: p.odometry_m,
        })
        .collect();
    let kidnap = world
        .kidnap_index(Traversal::Query(1))
        .filter(|&k| k < frames.len());
    let (summary, results) = run_drive(
        &db,
        "query",
        &descriptors,
        &frames,
        opts.filter,
        opts.odometry,
        kidnap,
    )?;
    let t_localize = t3.elapsed();
    let positions: Vec<[f32; 2]> = frames.iter().map(|f| f.position).collect();
    let recall = recall(&db, &descriptors, &positions, radius)?;
    Ok(Report {
        flash_bytes: [
            image_blob.bytes().len(),
            point_blob.bytes().len(),
            db_blob.bytes().len(),
        ],
        image_arena_bytes: image_model.arena_bytes(),
        database_entries: db.len(),
        frames: results,
        times,
        summary,
        recall,
        radius_m: radius,
        stages: [t_world, t_convert, t_database, t_localize],
        world,
    })
}
