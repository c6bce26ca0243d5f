//! `db eval`: recall@N of a data set, for every task the models allow.

use std::path::PathBuf;

use anyhow::{anyhow, ensure, Context, Result};
use panoloc::format::database::Storage;
use panoloc::{Branch, Database};
use serde::Serialize;

use super::shared::{entries_of, radius_for, shared_rows, Embedder};
use crate::db::blob::build_blob;
use crate::db::dataset::{self, Pose};
use crate::db::recall::{self, Paired, Recall};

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
    let search = |name: &str, q: &[f32], db_desc: &[f32]| -> Result<Vec<Option<recall::Outcome>>> {
        let dim = db_desc.len() / map.len();
        let blob = build_blob(
            &entries_of(&map, db_desc.to_vec(), dim),
            opts.storage,
            radius,
        )?;
        let db = Database::from_blob(blob.bytes()).map_err(|e| anyhow!("{e}"))?;
        recall::outcomes(&db, q, &qpos, radius).with_context(|| name.to_string())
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
            Some(recall::paired(&outcomes, &search(name, bq, bd)?)?)
        } else {
            None
        };
        tasks.push(TaskRecall {
            task: name.into(),
            recall: recall::summarize(&outcomes, map.len(), radius),
            against_baseline,
        });
    }
    Ok(EvalReport {
        precision: crate::db::blob::storage_name(opts.storage).into(),
        radius_m: radius,
        tasks,
        warnings,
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
