//! The `db` commands: build a place database from a data set's sub-maps,
//! inspect it, query it with images or clouds, and evaluate retrieval.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use panoloc::format::database::Storage;
use panoloc::{Branch, Database};
use serde::Serialize;

use crate::database::{build_blob, DatabaseEntries};
use crate::dataset::{self, Pose};
use crate::eval::{self, Paired, Recall};
use crate::output::Outputs;
use crate::{embed_all, inputs, localize, AlignedBytes};

/// Inputs embedded per batch (bounds the memory of loaded inputs).
const BATCH: usize = 128;

/// The default positive radius when neither `--radius` nor `world.json`
/// gives one (the reference's 20 m).
pub const DEFAULT_RADIUS_M: f32 = 20.0;

/// A model blob loaded for embedding.
pub struct Embedder {
    blob: AlignedBytes,
    /// Branch of the model.
    pub branch: Branch,
    /// Image `[H, W]` or point count in `[N, 0]`.
    pub size: [usize; 2],
    /// Descriptor length.
    pub dim: usize,
    /// The normalisation images are prepared with (the blob's).
    pub normalisation: panoloc::format::Normalisation,
}

impl Embedder {
    /// Reads and validates the model blob at `path`.
    pub fn open(path: &Path) -> Result<Self> {
        let blob = AlignedBytes::read(path)?;
        let model = blob
            .model()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let h = *model.header();
        let size = match h.branch {
            Branch::Image => [h.input_dims[1], h.input_dims[2]],
            Branch::Points => [h.input_dims[0], 0],
        };
        let dim = model.descriptor_len();
        let normalisation = inputs::blob_normalisation(&model);
        Ok(Embedder {
            branch: h.branch,
            size,
            dim,
            normalisation,
            blob,
        })
    }

    fn load(&self, path: &Path) -> Result<Vec<f32>> {
        match self.branch {
            Branch::Image => {
                inputs::load_image(path, self.size[0], self.size[1], &self.normalisation)
            }
            Branch::Points => inputs::load_points(path, self.size[0], 0),
        }
    }

    /// Embeds the inputs at `paths`, in batches, with a progress bar
    /// labelled `what`; returns `paths.len() * dim` values.
    pub fn embed_paths(&self, paths: &[PathBuf], what: &str) -> Result<Vec<f32>> {
        let bar = ProgressBar::new(paths.len() as u64).with_style(
            ProgressStyle::with_template(&format!("{what} {{bar:30}} {{pos}}/{{len}} ({{eta}})"))
                .expect("valid template"),
        );
        let mut out = Vec::with_capacity(paths.len() * self.dim);
        for batch in paths.chunks(BATCH) {
            let tensors = batch
                .iter()
                .map(|p| self.load(p))
                .collect::<Result<Vec<_>>>()?;
            out.extend(embed_all(&self.blob, &tensors)?);
            bar.inc(batch.len() as u64);
        }
        bar.finish_and_clear();
        Ok(out)
    }
}

/// The radius: `--radius`, else `world.json` in `dir`, else 20 m.
pub fn radius_for(explicit: Option<f32>, dir: Option<&Path>) -> Result<f32> {
    if let Some(r) = explicit {
        ensure!(r.is_finite() && r > 0.0, "--radius must be positive");
        return Ok(r);
    }
    if let Some(dir) = dir {
        if let Some(r) = dataset::world_radius(dir)? {
            return Ok(r);
        }
    }
    Ok(DEFAULT_RADIUS_M)
}

/// The database entries of `rows` with `descriptors` (`rows.len() * dim`).
fn entries_of(rows: &[&Pose], descriptors: Vec<f32>, dim: usize) -> DatabaseEntries {
    DatabaseEntries {
        dim,
        descriptors,
        place_ids: rows.iter().map(|p| p.id).collect(),
        positions: rows.iter().map(|p| [p.x, p.y]).collect(),
        headings: Some(rows.iter().map(|p| p.heading).collect()),
    }
}

/// Options of `db build`.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// The point-cloud model blob.
    pub model: PathBuf,
    /// Directory of `<id>.bin` sub-maps.
    pub submaps: PathBuf,
    /// `poses.csv`.
    pub poses: PathBuf,
    /// Descriptor storage.
    pub storage: Storage,
    /// Traversal whose rows make the database.
    pub traversal: String,
    /// Split (`test`, `train` or `all`).
    pub split: String,
    /// Positive radius (else `world.json` beside `poses.csv`, else 20 m).
    pub radius: Option<f32>,
    /// Where to write the database.
    pub output: PathBuf,
}

/// `db build`: embeds the selected sub-maps and writes the database blob to
/// `opts.output` atomically (see [`crate::output`]), which must not be one
/// of the files read: the model, `poses.csv`, a sub-map or `world.json`.
/// Returns the blob.
pub fn build(opts: &BuildOptions) -> Result<AlignedBytes> {
    let model = Embedder::open(&opts.model)?;
    ensure!(
        model.branch == Branch::Points,
        "{}: db build embeds sub-maps and needs a point-cloud model blob",
        opts.model.display()
    );
    let poses = dataset::read_poses(&opts.poses)?;
    let rows = dataset::select(&poses, &opts.traversal, &opts.split);
    ensure!(
        !rows.is_empty(),
        "{}: no rows of traversal `{}` in split `{}`",
        opts.poses.display(),
        opts.traversal,
        opts.split
    );
    let paths: Vec<PathBuf> = rows
        .iter()
        .map(|p| dataset::submap_path(&opts.submaps, p.id))
        .collect();
    let world = opts
        .poses
        .parent()
        .map(dataset::world_path)
        .filter(|w| opts.radius.is_none() && w.exists());
    let mut read: Vec<&Path> = vec![&opts.model, &opts.poses];
    read.extend(world.as_deref());
    read.extend(paths.iter().map(PathBuf::as_path));
    let mut outputs = Outputs::new(&read);
    // Refused before the embedding, not after it.
    outputs.check(&opts.output)?;
    let desc = model.embed_paths(&paths, "embedding sub-maps")?;
    let radius = radius_for(opts.radius, opts.poses.parent())?;
    let blob = build_blob(&entries_of(&rows, desc, model.dim), opts.storage, radius)?;
    outputs.add(&opts.output, blob.bytes())?;
    outputs.commit()?;
    Ok(blob)
}

/// One result of `db query`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct QueryHit {
    /// Rank, 0 = nearest.
    pub rank: usize,
    /// Entry index.
    pub index: usize,
    /// Place id.
    pub place_id: u32,
    /// Position `[x, y]`, metres.
    pub position: [f32; 2],
    /// Squared Euclidean distance.
    pub distance: f32,
    /// Confidence in `[0, 1]` (see `panoloc::matcher`).
    pub confidence: f32,
}

/// The results of one input of `db query`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct QueryResult {
    /// The input file.
    pub input: String,
    /// Nearest first.
    pub hits: Vec<QueryHit>,
}

/// `db query`: the `k` nearest entries of `db_blob` for each input, with
/// confidences for the database's radius computed from these `k` candidates
/// (from the whole re-ranked shortlist of `max(k, REFINE_SHORTLIST)` for
/// int8-refine storage), as `Database::top_k` with `K = k` does on a device.
pub fn query(
    model: &Path,
    db_blob: &AlignedBytes,
    paths: &[PathBuf],
    k: usize,
) -> Result<Vec<QueryResult>> {
    let model = Embedder::open(model)?;
    let db = Database::from_blob(db_blob.bytes()).map_err(|e| anyhow!("invalid database: {e}"))?;
    ensure!(
        model.dim == db.dim(),
        "the model's descriptors have {} values, the database's {}",
        model.dim,
        db.dim()
    );
    let desc = model.embed_paths(paths, "embedding queries")?;
    let mut results = Vec::new();
    for (path, q) in paths.iter().zip(desc.chunks_exact(model.dim)) {
        let best = eval::nearest(&db, q, eval::candidates(&db, k))?;
        let exhaustive = best.len() == db.len();
        let hits = best
            .iter()
            .take(k)
            .enumerate()
            .map(|(rank, &(index, distance))| {
                let e = db.entry(index).map_err(|e| anyhow!("{e}"))?;
                Ok(QueryHit {
                    rank,
                    index,
                    place_id: e.place_id,
                    position: e.position,
                    distance,
                    confidence: db.confidence(&best, rank, db.radius(), exhaustive),
                })
            })
            .collect::<Result<_>>()?;
        results.push(QueryResult {
            input: path.display().to_string(),
            hits,
        });
    }
    Ok(results)
}

/// The text `db query` prints.
pub fn render_query(results: &[QueryResult]) -> String {
    let mut s = String::new();
    for r in results {
        s += &format!("{}\n", r.input);
        s += &format!(
            "  {:>4} {:>8} {:>8} {:>10} {:>10} {:>12} {:>10}\n",
            "rank", "entry", "place", "x", "y", "distance", "confidence"
        );
        for h in &r.hits {
            s += &format!(
                "  {:>4} {:>8} {:>8} {:>10.2} {:>10.2} {:>12.6} {:>10.4}\n",
                h.rank, h.index, h.place_id, h.position[0], h.position[1], h.distance, h.confidence
            );
        }
    }
    s
}

/// The tasks of `db eval`: name, branch of the queries and of the database
/// (0 image, 1 points).
const TASKS: [(&str, usize, usize); 4] = [
    ("2D->3D", 0, 1),
    ("3D->2D", 1, 0),
    ("2D->2D", 0, 0),
    ("3D->3D", 1, 1),
];

/// Options of `db eval`.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// The image model blob (2D tasks).
    pub image_model: Option<PathBuf>,
    /// The point model blob (3D tasks).
    pub point_model: Option<PathBuf>,
    /// The data set directory.
    pub data: PathBuf,
    /// Traversal of the queries.
    pub query_traversal: String,
    /// Traversal of the database.
    pub db_traversal: String,
    /// Split of the queries (`test`, `train` or `all`).
    pub split: String,
    /// Split of the database.
    pub db_split: String,
    /// Positive radius (else `world.json`, else 20 m).
    pub radius: Option<f32>,
    /// Storage of the databases searched.
    pub storage: Storage,
    /// An image model blob to compare the image model with, query by query.
    pub baseline_image_model: Option<PathBuf>,
    /// A point model blob to compare the point model with, query by query.
    pub baseline_point_model: Option<PathBuf>,
}

/// One evaluated task.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct TaskRecall {
    /// `2D->3D`, `3D->2D`, `2D->2D` or `3D->3D`.
    pub task: String,
    /// The recall figures.
    #[serde(flatten)]
    pub recall: Recall,
    /// This task against the baseline models (the given ones where no
    /// baseline is given), when a baseline is given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub against_baseline: Option<Paired>,
}

/// What `db eval` reports.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EvalReport {
    /// Storage of the searched databases.
    pub precision: String,
    /// Positive radius, metres.
    pub radius_m: f32,
    /// The tasks the given models allow.
    pub tasks: Vec<TaskRecall>,
    /// What makes the figures doubtful (also printed on stderr): query rows
    /// that are database rows too.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// Query rows that are database rows too (the same id; ids are unique in
/// `poses.csv`), described for a warning; `None` if there are none.
pub fn shared_rows(queries: &[&Pose], map: &[&Pose]) -> Option<String> {
    let in_map: std::collections::HashSet<u32> = map.iter().map(|p| p.id).collect();
    let shared: Vec<u32> = queries
        .iter()
        .map(|q| q.id)
        .filter(|id| in_map.contains(id))
        .collect();
    match shared.len() {
        0 => None,
        n if n == queries.len() => Some("every query row is also a database row".into()),
        n => {
            let ids: Vec<String> = shared.iter().take(5).map(u32::to_string).collect();
            let more = if n > 5 { ", ..." } else { "" };
            Some(format!(
                "{n} of {} query rows are also database rows (ids {}{more})",
                queries.len(),
                ids.join(", ")
            ))
        }
    }
}

/// `db eval`: every task the given models allow (both: 2D->3D, 3D->2D,
/// 2D->2D, 3D->3D; image model only: 2D->2D; point model only: 3D->3D).
pub fn evaluate(opts: &EvalOptions) -> Result<EvalReport> {
    ensure!(
        opts.image_model.is_some() || opts.point_model.is_some(),
        "db eval needs --image-model, --point-model or both"
    );
    let poses = dataset::read_poses(&opts.data.join("poses.csv"))?;
    let queries = dataset::select(&poses, &opts.query_traversal, &opts.split);
    let map = dataset::select(&poses, &opts.db_traversal, &opts.db_split);
    ensure!(
        !queries.is_empty(),
        "no query rows (traversal `{}`, split `{}`)",
        opts.query_traversal,
        opts.split
    );
    ensure!(
        !map.is_empty(),
        "no database rows (traversal `{}`, split `{}`)",
        opts.db_traversal,
        opts.db_split
    );
    let warnings: Vec<String> = shared_rows(&queries, &map)
        .map(|shared| {
            format!(
                "{shared}: the same-modal tasks find such a query itself (recall 100 % \
                 trivially) and the cross-modal ones its own place; give queries and a \
                 database of different traversals or splits (--query-traversal, --split, \
                 --db-traversal, --db-split)"
            )
        })
        .into_iter()
        .collect();
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    let radius = radius_for(opts.radius, Some(&opts.data))?;
    let open = |p: &Option<PathBuf>, branch: Branch| -> Result<Option<Embedder>> {
        p.as_ref()
            .map(|p| {
                let m = Embedder::open(p)?;
                ensure!(
                    m.branch == branch,
                    "{}: expected a {branch:?} model blob",
                    p.display()
                );
                Ok(m)
            })
            .transpose()
    };
    let image = open(&opts.image_model, Branch::Image)?;
    let points = open(&opts.point_model, Branch::Points)?;
    let baseline_image = open(&opts.baseline_image_model, Branch::Image)?;
    let baseline_point = open(&opts.baseline_point_model, Branch::Points)?;
    ensure!(
        (baseline_image.is_none() || image.is_some())
            && (baseline_point.is_none() || points.is_some()),
        "a baseline model needs the model of its branch"
    );
    let dims: Vec<usize> = [&image, &points, &baseline_image, &baseline_point]
        .iter()
        .filter_map(|m| m.as_ref().map(|m| m.dim))
        .collect();
    ensure!(
        dims.windows(2).all(|w| w[0] == w[1]),
        "the models' descriptors differ in length: {dims:?}"
    );
    let submaps = opts.data.join("submaps");
    let embed = |m: &Embedder, rows: &[&Pose], what: &str| -> Result<Vec<f32>> {
        let paths: Vec<PathBuf> = rows
            .iter()
            .map(|p| match m.branch {
                Branch::Image => dataset::image_path(&opts.data, p.id),
                Branch::Points => dataset::submap_path(&submaps, p.id),
            })
            .collect();
        m.embed_paths(&paths, what)
    };
    let qpos: Vec<[f32; 2]> = queries.iter().map(|p| [p.x, p.y]).collect();
    // (query descriptors, map descriptors) of a model
    let descriptors = |m: &Option<Embedder>, of: &str| {
        m.as_ref()
            .map(|m| {
                let what = match m.branch {
                    Branch::Image => "images",
                    Branch::Points => "sub-maps",
                };
                Ok::<_, anyhow::Error>((
                    embed(m, &queries, &format!("{of}query {what}"))?,
                    embed(m, &map, &format!("{of}map {what}"))?,
                ))
            })
            .transpose()
    };
    // by branch: image, points
    let here = [descriptors(&image, "")?, descriptors(&points, "")?];
    let baseline = [
        descriptors(&baseline_image, "baseline ")?,
        descriptors(&baseline_point, "baseline ")?,
    ];
    let search = |name: &str, q: &[f32], db_desc: &[f32]| -> Result<Vec<Option<eval::Outcome>>> {
        let dim = db_desc.len() / map.len();
        let blob = build_blob(
            &entries_of(&map, db_desc.to_vec(), dim),
            opts.storage,
            radius,
        )?;
        let db = Database::from_blob(blob.bytes()).map_err(|e| anyhow!("{e}"))?;
        eval::outcomes(&db, q, &qpos, radius).with_context(|| name.to_string())
    };
    let mut tasks = Vec::new();
    for (name, qs, ds) in TASKS {
        let (Some((q, _)), Some((_, d))) = (&here[qs], &here[ds]) else {
            continue;
        };
        let outcomes = search(name, q, d)?;
        let against_baseline = if baseline.iter().any(Option::is_some) {
            // A branch without a baseline model is its own baseline.
            let bq = baseline[qs].as_ref().map_or(q, |b| &b.0);
            let bd = baseline[ds].as_ref().map_or(d, |b| &b.1);
            Some(eval::paired(&outcomes, &search(name, bq, bd)?)?)
        } else {
            None
        };
        tasks.push(TaskRecall {
            task: name.into(),
            recall: eval::summarize(&outcomes, map.len(), radius),
            against_baseline,
        });
    }
    Ok(EvalReport {
        precision: crate::database::storage_name(opts.storage).into(),
        radius_m: radius,
        tasks,
        warnings,
    })
}

/// Options of `db localize`.
#[derive(Clone, Debug)]
pub struct LocalizeOptions {
    /// The image model blob (the queries).
    pub image_model: PathBuf,
    /// The point-cloud model blob (the database).
    pub point_model: PathBuf,
    /// Data set directories, one town each.
    pub data: Vec<PathBuf>,
    /// Traversals of the query drives.
    pub query_traversal: String,
    /// Split of the query rows.
    pub query_split: String,
    /// Traversal of the database.
    pub db_traversal: String,
    /// Split of the database rows.
    pub db_split: String,
    /// Positive radius (else `world.json`, else 20 m).
    pub radius: Option<f32>,
    /// Storage of the database.
    pub storage: Storage,
    /// The filter parameters to run (each over every drive).
    pub configs: Vec<panoloc::LocalizerConfig>,
    /// The odometry's error.
    pub odometry: localize::OdometryError,
}

/// One town of `db localize`.
#[derive(Clone, Debug, Serialize)]
pub struct TownRun {
    /// The data set directory.
    pub data: PathBuf,
    /// Database entries.
    pub database: usize,
    /// Positive radius, metres.
    pub radius_m: f32,
    /// Per configuration, per drive: the summary and every frame.
    pub drives: Vec<Vec<(localize::DriveSummary, Vec<localize::FrameResult>)>>,
}

/// What `db localize` reports.
#[derive(Clone, Debug, Serialize)]
pub struct LocalizeReport {
    /// The filter parameters, in the order of [`TownRun::drives`].
    pub configs: Vec<ConfigSummary>,
    /// The towns.
    pub towns: Vec<TownRun>,
}

/// The figures of one filter configuration over every drive of every town.
#[derive(Clone, Debug, Serialize)]
pub struct ConfigSummary {
    /// Likelihood temperature.
    pub temperature: f32,
    /// Likelihood floor.
    pub likelihood_floor: f32,
    /// Uniform mix.
    pub uniform_mix: f32,
    /// Turn probability.
    pub turn_probability: f32,
    /// Report threshold.
    pub report_threshold: f32,
    /// Frames of every drive.
    pub frames: usize,
    /// Single-shot recall@1 over every frame.
    pub single_recall: f64,
    /// Filter recall@1 over every frame.
    pub recall: f64,
    /// Filter recall@1 of the median and the worst drive.
    pub drive_recall: [f64; 2],
    /// Fraction of frames reported.
    pub reported_fraction: f64,
    /// Fraction of reported frames that are right.
    pub reported_precision: f64,
    /// Median over drives of the first right frame's index (`None`: a drive
    /// never right).
    pub median_first_right: Option<usize>,
    /// The median and the largest longest-wrong-run over drives.
    pub longest_wrong_run: [usize; 2],
    /// Kidnapped drives, and the largest number of frames one took to be
    /// right and reported again (`None` if one never was).
    pub kidnapped: usize,
    /// See [`ConfigSummary::kidnapped`].
    pub worst_relocalization: Option<usize>,
    /// The lowest report threshold with 99 % of the reported frames right,
    /// and the fraction of frames it reports.
    pub threshold_99: Option<(f32, f64)>,
    /// Mean filter step, microseconds.
    pub step_us: f64,
}

fn config_summary(
    config: &panoloc::LocalizerConfig,
    runs: &[&(localize::DriveSummary, Vec<localize::FrameResult>)],
    radius: &[f32],
) -> ConfigSummary {
    let drives: Vec<&localize::DriveSummary> = runs.iter().map(|r| &r.0).collect();
    let frames: usize = drives.iter().map(|d| d.frames).sum();
    let sum = |f: fn(&localize::DriveSummary) -> usize| drives.iter().map(|d| f(d)).sum::<usize>();
    let ratio = localize::ratio;
    let mut recalls: Vec<f64> = drives.iter().map(|d| d.recall()).collect();
    recalls.sort_by(f64::total_cmp);
    let median_of = |mut v: Vec<usize>| {
        v.sort_unstable();
        v.get(v.len() / 2).copied()
    };
    let firsts: Option<Vec<usize>> = drives.iter().map(|d| d.first_right).collect();
    let wrong_runs: Vec<usize> = drives.iter().map(|d| d.longest_wrong_run).collect();
    let kidnapped: Vec<&&localize::DriveSummary> =
        drives.iter().filter(|d| d.kidnap_index.is_some()).collect();
    let worst_relocalization = kidnapped
        .iter()
        .map(|d| d.relocalized_after)
        .collect::<Option<Vec<usize>>>()
        .map(|v| v.into_iter().max().unwrap_or(0));
    let pairs: Vec<(f32, bool)> = runs
        .iter()
        .zip(radius)
        .flat_map(|(r, &rad)| r.1.iter().map(move |f| (f.confidence, f.error_m <= rad)))
        .collect();
    ConfigSummary {
        temperature: config.temperature,
        likelihood_floor: config.likelihood_floor,
        uniform_mix: config.uniform_mix,
        turn_probability: config.turn_probability,
        report_threshold: config.report_threshold,
        frames,
        single_recall: ratio(sum(|d| d.single_right), frames),
        recall: ratio(sum(|d| d.right), frames),
        drive_recall: [
            recalls.get(recalls.len() / 2).copied().unwrap_or(0.0),
            recalls.first().copied().unwrap_or(0.0),
        ],
        reported_fraction: ratio(sum(|d| d.reported), frames),
        reported_precision: localize::precision(sum(|d| d.reported_right), sum(|d| d.reported)),
        median_first_right: firsts.and_then(median_of),
        longest_wrong_run: [
            median_of(wrong_runs.clone()).unwrap_or(0),
            wrong_runs.iter().copied().max().unwrap_or(0),
        ],
        kidnapped: kidnapped.len(),
        worst_relocalization,
        threshold_99: localize::threshold_for_precision(&pairs, 0.99),
        step_us: drives
            .iter()
            .map(|d| d.step_us * d.frames as f64)
            .sum::<f64>()
            / frames.max(1) as f64,
    }
}

/// `db localize`: in each town, a database of the chosen map rows' sub-maps
/// and the sequence filter run over each query drive's images in file
/// order, once per configuration.
pub fn localize(opts: &LocalizeOptions) -> Result<LocalizeReport> {
    ensure!(!opts.data.is_empty(), "db localize needs --data");
    ensure!(!opts.configs.is_empty(), "no filter configuration");
    let image = Embedder::open(&opts.image_model)?;
    let points = Embedder::open(&opts.point_model)?;
    ensure!(
        image.branch == Branch::Image && points.branch == Branch::Points,
        "db localize needs an image model blob (--image-model) and a point model blob (--point-model)"
    );
    ensure!(
        image.dim == points.dim,
        "the models' descriptors differ in length: {} and {}",
        image.dim,
        points.dim
    );
    let mut towns = Vec::new();
    for data in &opts.data {
        let poses = dataset::read_poses(&data.join("poses.csv"))?;
        let map = dataset::select(&poses, &opts.db_traversal, &opts.db_split);
        let queries = dataset::select(&poses, &opts.query_traversal, &opts.query_split);
        ensure!(
            map.len() >= 2 && !queries.is_empty(),
            "{}: {} database rows (traversal `{}`, split `{}`) and {} query rows (`{}`, `{}`)",
            data.display(),
            map.len(),
            opts.db_traversal,
            opts.db_split,
            queries.len(),
            opts.query_traversal,
            opts.query_split
        );
        if let Some(shared) = shared_rows(&queries, &map) {
            eprintln!(
                "warning: {}: {shared}: such a frame is matched against its own place",
                data.display()
            );
        }
        let radius = radius_for(opts.radius, Some(data))?;
        let kidnaps = dataset::world_kidnaps(data)?;
        let submaps = data.join("submaps");
        let map_paths: Vec<PathBuf> = map
            .iter()
            .map(|p| dataset::submap_path(&submaps, p.id))
            .collect();
        let map_desc = points.embed_paths(&map_paths, "map sub-maps")?;
        let blob = build_blob(
            &entries_of(&map, map_desc, points.dim),
            opts.storage,
            radius,
        )?;
        let db = Database::from_blob(blob.bytes()).map_err(|e| anyhow!("{e}"))?;
        let query_paths: Vec<PathBuf> = queries
            .iter()
            .map(|p| dataset::image_path(data, p.id))
            .collect();
        let query_desc = image.embed_paths(&query_paths, "query images")?;
        // The drives in order of first appearance, each its rows in file order.
        let mut names: Vec<&str> = Vec::new();
        for q in &queries {
            if !names.contains(&q.traversal.as_str()) {
                names.push(&q.traversal);
            }
        }
        let mut per_config = Vec::new();
        for config in &opts.configs {
            let mut drives = Vec::new();
            for name in &names {
                let (rows, desc): (Vec<&Pose>, Vec<&[f32]>) = queries
                    .iter()
                    .zip(query_desc.chunks_exact(image.dim))
                    .filter(|(q, _)| q.traversal == *name)
                    .map(|(q, d)| (*q, d))
                    .unzip();
                let frames = localize::frames_of(&rows);
                drives.push(localize::run_drive(
                    &db,
                    name,
                    &desc.concat(),
                    &frames,
                    *config,
                    opts.odometry,
                    kidnaps.get(*name).copied(),
                )?);
            }
            per_config.push(drives);
        }
        towns.push(TownRun {
            data: data.clone(),
            database: db.len(),
            radius_m: radius,
            drives: per_config,
        });
    }
    let configs = opts
        .configs
        .iter()
        .enumerate()
        .map(|(c, config)| {
            let runs: Vec<_> = towns.iter().flat_map(|t| t.drives[c].iter()).collect();
            let radius: Vec<f32> = towns
                .iter()
                .flat_map(|t| std::iter::repeat_n(t.radius_m, t.drives[c].len()))
                .collect();
            config_summary(config, &runs, &radius)
        })
        .collect();
    Ok(LocalizeReport { configs, towns })
}

/// The text `db localize` prints: every drive when one configuration ran,
/// else one line per configuration.
pub fn render_localize(r: &LocalizeReport) -> String {
    use std::fmt::Write as _;
    let pct = |v: f64| v * 100.0;
    let mut s = String::new();
    if r.configs.len() == 1 {
        for t in &r.towns {
            let _ = writeln!(
                s,
                "{}: {} database places, {} m rule",
                t.data.display(),
                t.database,
                t.radius_m
            );
            let _ = writeln!(
                s,
                "  {:<10} {:>6} {:>8} {:>8} {:>9} {:>9} {:>6} {:>6} {:>8}",
                "drive",
                "frames",
                "single",
                "filter",
                "reported",
                "precision",
                "first",
                "run",
                "kidnap"
            );
            for (d, _) in &t.drives[0] {
                let kidnap = match (d.kidnap_index, d.relocalized_after) {
                    (None, _) => "-".to_string(),
                    (Some(_), Some(k)) => format!("{k}"),
                    (Some(_), None) => "never".to_string(),
                };
                let first = d.first_right.map_or("never".into(), |f| f.to_string());
                let _ = writeln!(
                    s,
                    "  {:<10} {:>6} {:>7.1}% {:>7.1}% {:>8.1}% {:>8.1}% {:>6} {:>6} {:>8}",
                    d.drive,
                    d.frames,
                    pct(d.single_recall()),
                    pct(d.recall()),
                    pct(d.reported_fraction()),
                    pct(d.reported_precision()),
                    first,
                    d.longest_wrong_run,
                    kidnap
                );
            }
        }
        let _ = writeln!(
            s,
            "(single/filter: recall@1 over every frame; precision: of the reported frames; first: \
             the first right frame; run: the longest run of wrong estimates after it; kidnap: frames \
             until right and reported again)"
        );
    }
    let _ = writeln!(
        s,
        "{:>6} {:>6} {:>7} {:>7} {:>6} | {:>7} {:>7} {:>13} {:>8} {:>9} {:>6} {:>7} {:>7} {:>16} {:>7}",
        "temp", "floor", "mix", "turn", "report", "single", "filter", "median/worst", "reported",
        "precision", "first", "run", "kidnap", "99% threshold", "step us"
    );
    for c in &r.configs {
        let threshold = c
            .threshold_99
            .map_or("none".into(), |(t, f)| format!("{t:.3} ({:.1}%)", pct(f)));
        let kidnap = match (c.kidnapped, c.worst_relocalization) {
            (0, _) => "-".to_string(),
            (_, Some(k)) => k.to_string(),
            (_, None) => "never".to_string(),
        };
        let _ = writeln!(
            s,
            "{:>6} {:>6} {:>7} {:>7} {:>6} | {:>6.1}% {:>6.1}% {:>6.1}/{:>5.1}% {:>7.1}% {:>8.1}% {:>6} {:>3}/{:<3} {:>7} {:>16} {:>7.1}",
            c.temperature,
            c.likelihood_floor,
            c.uniform_mix,
            c.turn_probability,
            c.report_threshold,
            pct(c.single_recall),
            pct(c.recall),
            pct(c.drive_recall[0]),
            pct(c.drive_recall[1]),
            pct(c.reported_fraction),
            pct(c.reported_precision),
            c.median_first_right.map_or("never".into(), |f| f.to_string()),
            c.longest_wrong_run[0],
            c.longest_wrong_run[1],
            kidnap,
            threshold,
            c.step_us
        );
    }
    s
}

/// The table `db eval` prints.
pub fn render_eval(r: &EvalReport) -> String {
    let mut s = format!(
        "positive radius {} m, database precision {}\n",
        r.radius_m, r.precision
    );
    s += &format!(
        "{:<8} {:>8} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>13} {:>8}\n",
        "task",
        "database",
        "queries",
        "R@1",
        "R@5",
        "R@10",
        "R@20",
        "R@1%",
        "(1% = top N)",
        "chance"
    );
    for t in &r.tasks {
        let at = |n| {
            t.recall
                .at(n)
                .map_or(String::from("-"), |v| format!("{:.2}", 100.0 * v))
        };
        s += &format!(
            "{:<8} {:>8} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8.2} {:>13} {:>8.2}\n",
            t.task,
            t.recall.database,
            format!("{}/{}", t.recall.evaluated, t.recall.queries),
            at(1),
            at(5),
            at(10),
            at(20),
            100.0 * t.recall.recall_one_percent,
            t.recall.one_percent_n,
            100.0 * t.recall.chance
        );
    }
    s += "recall and chance in %; queries = evaluated (with a database entry within the radius) / given\n";
    if r.tasks.iter().any(|t| t.against_baseline.is_some()) {
        s += &format!(
            "\nagainst the baseline models\n{:<8} {:>9} {:>15} {:>10} {:>14} {:>8} {:>10}\n",
            "task",
            "queries",
            "nearest differs",
            "found here",
            "found baseline",
            "R@1 +-",
            "McNemar p"
        );
        for t in &r.tasks {
            let Some(p) = &t.against_baseline else {
                continue;
            };
            s += &format!(
                "{:<8} {:>9} {:>15} {:>10} {:>14} {:>+8.2} {:>10.3}\n",
                t.task,
                p.queries,
                p.nearest_differs,
                p.found_only_here,
                p.found_only_baseline,
                100.0 * p.recall_at_1_change(),
                p.p_value
            );
        }
        s += "found here / baseline: queries found at 1 by only one of the two; R@1 +-: the recall@1 change in points\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(id: u32, traversal: &str, split: &str) -> Pose {
        Pose {
            id,
            x: id as f32,
            y: 0.0,
            heading: 0.0,
            traversal: traversal.into(),
            split: split.into(),
            odometry_m: None,
        }
    }

    #[test]
    fn shared_rows_are_query_ids_in_the_database() {
        let poses: Vec<Pose> = (0..4)
            .map(|i| pose(i, "map", "test"))
            .chain((10..17).map(|i| pose(i, "query", "test")))
            .chain([pose(20, "map", "train")])
            .collect();
        let sel = |t, s| dataset::select(&poses, t, s);
        assert_eq!(
            shared_rows(&sel("query", "test"), &sel("map", "test")),
            None
        );
        assert_eq!(shared_rows(&sel("map", "test"), &sel("map", "train")), None);
        let every = Some("every query row is also a database row".to_string());
        assert_eq!(shared_rows(&sel("map", "test"), &sel("map", "test")), every);
        assert_eq!(shared_rows(&sel("map", "test"), &sel("map", "all")), every);
        assert_eq!(shared_rows(&sel("query", "all"), &sel("q*", "test")), every);
        assert_eq!(
            shared_rows(&sel("map", "all"), &sel("map", "train")).as_deref(),
            Some("1 of 5 query rows are also database rows (ids 20)")
        );
        assert_eq!(
            shared_rows(&sel("query,map", "test"), &sel("*", "test")),
            every
        );
        assert_eq!(
            shared_rows(&sel("*", "all"), &sel("query", "test")).as_deref(),
            Some("7 of 12 query rows are also database rows (ids 10, 11, 12, 13, 14, ...)")
        );
    }
}
