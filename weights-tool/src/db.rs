//! The `db` commands: build a place database from a data set's sub-maps,
//! inspect it, query it with images or clouds, and evaluate retrieval.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use panoloc::format::database::Storage;
use panoloc::{Branch, Database, Model};
use serde::Serialize;

use crate::database::{build_blob, DatabaseEntries};
use crate::dataset::{self, Pose};
use crate::eval::{self, Paired, Recall};
use crate::{embed_all, inputs, AlignedBytes};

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
        let model =
            Model::from_blob(blob.bytes()).map_err(|e| anyhow!("{}: {e}", path.display()))?;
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
}

/// `db build`: embeds the selected sub-maps and returns the database blob.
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
    let desc = model.embed_paths(&paths, "embedding sub-maps")?;
    let radius = radius_for(opts.radius, opts.poses.parent())?;
    build_blob(&entries_of(&rows, desc, model.dim), opts.storage, radius)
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
    /// Split of both (`test`, `train` or `all`).
    pub split: String,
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
    let map = dataset::select(&poses, &opts.db_traversal, &opts.split);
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
        opts.split
    );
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
    })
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
