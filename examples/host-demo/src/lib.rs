//! The main job: localize 360 images in a LiDAR map of the demo world.
//!
//! [`run`] generates the demo world's held-out region (the mapping drive and
//! the `query` drive, see `demo-world`), converts the bundled demo checkpoints
//! to int8 blobs (the image blob taking raw u8 RGB, as a camera gives it),
//! builds the database from the mapping drive's LiDAR sub-maps, and localizes
//! every query image with `panoloc`: single shots (`top_k`) and a sequence
//! filter over the stream of queries.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use demo_world::{Pose, Split, Traversal, World, WorldConfig};
use panoloc::format::database::Storage;
use panoloc::sequence::{FilterConfig, Localizer, Motion};
use panoloc::{Database, Model};
use rayon::prelude::*;
use weights_tool::database::{build_blob, DatabaseEntries};
use weights_tool::eval::{recall, Recall};
use weights_tool::{convert_int8, inputs, AlignedBytes, ImportOptions};

/// The bundled demo checkpoints (`host-tests/reference/train_demo.py`).
pub fn model_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../demo-world/models")
        .join(name)
}

/// The default [`Options::calibration_stride`]: every third training place
/// of every drive (327 places).
pub const CALIBRATION_STRIDE: u32 = 3;

/// What to run.
#[derive(Clone, Debug)]
pub struct Options {
    /// The image checkpoint (an image branch of the demo models).
    pub image_checkpoint: PathBuf,
    /// The point checkpoint trained with it.
    pub point_checkpoint: PathBuf,
    /// Localize only the first this many queries of the held-out drive.
    pub max_queries: Option<usize>,
    /// The int8 blobs are calibrated on the training places of every drive
    /// whose id is a multiple of this ([`CALIBRATION_STRIDE`] by default).
    pub calibration_stride: u32,
    /// The sequence filter's likelihood temperature (descriptor distance).
    pub temperature: f32,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            image_checkpoint: model_path("image_ae_spherical.pth.tar"),
            point_checkpoint: model_path("point_ae_spherical.ckpt"),
            max_queries: None,
            calibration_stride: CALIBRATION_STRIDE,
            temperature: 0.02,
        }
    }
}

/// One localized query.
#[derive(Clone, Debug)]
pub struct QueryResult {
    /// The query's pose (ground truth).
    pub pose: Pose,
    /// Best single-shot match: place id, position, distance, confidence.
    pub matched: panoloc::matcher::Match,
    /// Distance from the true position to the matched place, metres.
    pub error_m: f32,
    /// The sequence filter's estimate after this query: place id, position.
    pub filtered: panoloc::sequence::Estimate,
    /// Distance from the true position to the filter's place, metres.
    pub filtered_error_m: f32,
    /// Time to embed the image and search the database.
    pub time: Duration,
}

/// Everything the main job measured.
pub struct Report {
    /// The world that was generated.
    pub world: World,
    /// Image blob bytes, point blob bytes, database blob bytes.
    pub flash_bytes: [usize; 3],
    /// Arena bytes of the image blob.
    pub image_arena_bytes: usize,
    /// Database entries.
    pub database_entries: usize,
    /// Per query, in driving order.
    pub queries: Vec<QueryResult>,
    /// Single-shot recall (2D->3D) of the int8 blobs on these queries.
    pub recall: Recall,
    /// Fraction of queries whose sequence estimate lies within the radius.
    pub sequence_recall_at_1: f64,
    /// The positive radius, metres.
    pub radius_m: f32,
    /// Wall time of each stage: world (with the query and calibration
    /// images), image conversion, database (sub-maps, point conversion,
    /// embedding), localization.
    pub stages: [Duration; 4],
}

/// The held-out (test split) poses of drive `t`, in driving order.
pub fn held_out(world: &World, t: Traversal) -> Vec<Pose> {
    world
        .poses_of(t)
        .iter()
        .filter(|p| p.split == Split::Test)
        .copied()
        .collect()
}

/// The training places of every drive whose id is a multiple of `stride`:
/// the inputs `convert --calib` takes in the README's recall-table commands,
/// so the main job's blobs are the ones those commands make.
pub fn calibration_poses(world: &World, stride: u32) -> Vec<Pose> {
    world
        .poses()
        .iter()
        .filter(|p| p.split == Split::Train && p.id % stride.max(1) == 0)
        .copied()
        .collect()
}

fn xyz(submap: &[[f32; 4]]) -> Vec<f32> {
    submap.iter().flat_map(|p| [p[0], p[1], p[2]]).collect()
}

fn distance_m(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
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
/// u8 input, calibrated on the images of [`calibration_poses`] with
/// `calibration_stride`.
pub fn convert_image(
    world: &World,
    image_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<AlignedBytes> {
    let config = world.config();
    let (h, w) = (config.image_height as usize, config.image_width as usize);
    let calib_images: Vec<Vec<f32>> = calibration_poses(world, calibration_stride)
        .par_iter()
        .map(|p| {
            let rgb = world.render_image(p).into_raw();
            inputs::normalize_rgb(&rgb, h, w, &inputs::REFERENCE_NORMALISATION)
        })
        .collect();
    let (blob, _, _) = convert_int8(
        image_checkpoint,
        &import_options(world),
        &calib_images,
        true,
    )
    .with_context(|| format!("converting {}", image_checkpoint.display()))?;
    Ok(AlignedBytes::new(&blob))
}

/// The main job's point blob: `point_checkpoint` converted to int8,
/// calibrated on the sub-maps of [`calibration_poses`] with
/// `calibration_stride`.
pub fn convert_points(
    world: &World,
    point_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<AlignedBytes> {
    let calib_submaps: Vec<Vec<f32>> = calibration_poses(world, calibration_stride)
        .par_iter()
        .map(|p| xyz(&world.submap(p)))
        .collect();
    let (blob, _, _) = convert_int8(
        point_checkpoint,
        &import_options(world),
        &calib_submaps,
        false,
    )
    .with_context(|| format!("converting {}", point_checkpoint.display()))?;
    Ok(AlignedBytes::new(&blob))
}

/// The demo database and the point blob it was made with.
pub struct DemoDatabase {
    /// The int8 point blob (calibrated on [`calibration_poses`]).
    pub point_blob: AlignedBytes,
    /// The int8 database blob of the mapping drive's held-out places.
    pub blob: AlignedBytes,
}

/// Builds the main job's database: the point checkpoint converted to int8
/// (calibrated on the sub-maps of [`calibration_poses`] with
/// `calibration_stride`) and an int8 database of the held-out mapping
/// drive's sub-maps ([`held_out`]) with the world's positive radius.
pub fn build_database(
    world: &World,
    point_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<DemoDatabase> {
    let (point_blob, entries) = database_entries(world, point_checkpoint, calibration_stride)?;
    let radius = world.config().positive_radius_m;
    let db_blob = build_blob(&entries, Storage::I8, radius)?;
    Ok(DemoDatabase {
        point_blob,
        blob: db_blob,
    })
}

/// The point blob and the f32 database entries [`build_database`] stores
/// (the descriptors as the int8 point blob outputs them, before storage).
pub fn database_entries(
    world: &World,
    point_checkpoint: &Path,
    calibration_stride: u32,
) -> Result<(AlignedBytes, DatabaseEntries)> {
    let map = held_out(world, Traversal::Map);
    let point_blob = convert_points(world, point_checkpoint, calibration_stride)?;
    let map_submaps: Vec<Vec<f32>> = map.par_iter().map(|p| xyz(&world.submap(p))).collect();
    let point_model = Model::from_blob(point_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let d = point_model.descriptor_len();
    let descriptors: Vec<f32> = map_submaps
        .par_iter()
        .map_init(
            || vec![0u8; point_model.arena_bytes()],
            |arena, cloud| {
                let mut desc = vec![0.0; d];
                point_model
                    .embed_points(cloud, arena, &mut desc)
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
    let config = WorldConfig::default();
    let world = World::generate(&config);
    let mut queries = held_out(&world, Traversal::Query(1));
    if let Some(n) = opts.max_queries {
        queries.truncate(n);
    }
    let query_images: Vec<Vec<u8>> = queries
        .par_iter()
        .map(|p| world.render_image(p).into_raw())
        .collect();
    let t_world = t0.elapsed();

    let t1 = Instant::now();
    let image_blob = convert_image(&world, &opts.image_checkpoint, opts.calibration_stride)?;
    let t_convert = t1.elapsed();

    let t2 = Instant::now();
    let DemoDatabase {
        point_blob,
        blob: db_blob,
    } = build_database(&world, &opts.point_checkpoint, opts.calibration_stride)?;
    let radius = config.positive_radius_m;
    let db = Database::from_blob(db_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let t_database = t2.elapsed();

    // Localization: one query after another, as on the device.
    let t3 = Instant::now();
    let image_model = Model::from_blob(image_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    let mut arena = vec![0u8; image_model.arena_bytes()];
    let mut scratch = vec![0i8; db.scratch_bytes()];
    let mut buffer = vec![0.0f32; Localizer::buffer_len(db.len())];
    let filter = FilterConfig {
        temperature: opts.temperature,
        floor: 1e-3,
    };
    let mut localizer =
        Localizer::new(db, &mut buffer, filter).map_err(|e| anyhow!("filter: {e}"))?;
    let motion = Motion::Odometry {
        distance: config.pose_spacing_m,
        sigma: 1.0,
    };
    let mut desc = vec![0.0f32; image_model.descriptor_len()];
    let mut results = Vec::with_capacity(queries.len());
    let mut all_desc = Vec::with_capacity(queries.len() * db.dim());
    for (i, (pose, rgb)) in queries.iter().zip(&query_images).enumerate() {
        let start = Instant::now();
        image_model
            .embed_image_u8(rgb, &mut arena, &mut desc)
            .map_err(|e| anyhow!("embedding query {}: {e}", pose.id))?;
        let top = db
            .top_k::<5>(&desc, &mut scratch)
            .map_err(|e| anyhow!("search: {e}"))?;
        let time = start.elapsed();
        let matched = *top.first().ok_or_else(|| anyhow!("empty database"))?;
        let filtered = localizer
            .step(&desc, &mut scratch, (i > 0).then_some(motion))
            .map_err(|e| anyhow!("filter: {e}"))?;
        let truth = [pose.x, pose.y];
        results.push(QueryResult {
            pose: *pose,
            matched,
            error_m: distance_m(truth, matched.entry.position),
            filtered,
            filtered_error_m: distance_m(truth, filtered.entry.position),
            time,
        });
        all_desc.extend_from_slice(&desc);
    }
    let t_localize = t3.elapsed();
    let positions: Vec<[f32; 2]> = queries.iter().map(|p| [p.x, p.y]).collect();
    let recall = recall(&db, &all_desc, &positions, radius)?;
    let sequence_hits = results
        .iter()
        .filter(|r| r.filtered_error_m <= radius)
        .count();
    Ok(Report {
        flash_bytes: [
            image_blob.bytes().len(),
            point_blob.bytes().len(),
            db_blob.bytes().len(),
        ],
        image_arena_bytes: image_model.arena_bytes(),
        database_entries: db.len(),
        sequence_recall_at_1: sequence_hits as f64 / results.len().max(1) as f64,
        queries: results,
        recall,
        radius_m: radius,
        stages: [t_world, t_convert, t_database, t_localize],
        world,
    })
}

/// Draws the town with every query's true position coloured by its
/// single-shot match (green within the radius, red beyond, a line to the
/// wrong place) and writes it as PNG.
pub fn write_map(report: &Report, path: &Path) -> Result<()> {
    let mut picture = demo_world::top_down(&report.world);
    for r in &report.queries {
        let truth = [r.pose.x, r.pose.y];
        let ok = r.error_m <= report.radius_m;
        if !ok {
            picture.line(truth, r.matched.entry.position, 1.0, [230, 60, 40]);
        }
        let colour = if ok { [40, 200, 70] } else { [230, 60, 40] };
        picture.dot(truth[0], truth[1], 2.5, colour);
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    picture
        .image
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}
