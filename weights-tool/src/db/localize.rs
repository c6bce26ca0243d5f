//! `db localize`: the sequence filter over query drives of one or more towns,
//! for each combination of filter parameters.

use std::path::PathBuf;

use anyhow::{anyhow, ensure, Result};
use panoloc::format::database::Storage;
use panoloc::{Branch, Database};
use serde::Serialize;

use super::shared::{entries_of, radius_for, shared_rows, Embedder};
use crate::db::blob::build_blob;
use crate::db::dataset::{self, Pose};
use crate::db::drive;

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
    pub odometry: drive::OdometryError,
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
    pub drives: Vec<Vec<(drive::DriveSummary, Vec<drive::FrameResult>)>>,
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
    runs: &[&(drive::DriveSummary, Vec<drive::FrameResult>)],
    radius: &[f32],
) -> ConfigSummary {
    let drives: Vec<&drive::DriveSummary> = runs.iter().map(|r| &r.0).collect();
    let frames: usize = drives.iter().map(|d| d.frames).sum();
    let sum = |f: fn(&drive::DriveSummary) -> usize| drives.iter().map(|d| f(d)).sum::<usize>();
    let ratio = drive::ratio;
    let mut recalls: Vec<f64> = drives.iter().map(|d| d.recall()).collect();
    recalls.sort_by(f64::total_cmp);
    let median_of = |mut v: Vec<usize>| {
        v.sort_unstable();
        v.get(v.len() / 2).copied()
    };
    let firsts: Option<Vec<usize>> = drives.iter().map(|d| d.first_right).collect();
    let wrong_runs: Vec<usize> = drives.iter().map(|d| d.longest_wrong_run).collect();
    let kidnapped: Vec<&&drive::DriveSummary> =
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
        reported_precision: drive::precision(sum(|d| d.reported_right), sum(|d| d.reported)),
        median_first_right: firsts.and_then(median_of),
        longest_wrong_run: [
            median_of(wrong_runs.clone()).unwrap_or(0),
            wrong_runs.iter().copied().max().unwrap_or(0),
        ],
        kidnapped: kidnapped.len(),
        worst_relocalization,
        threshold_99: drive::threshold_for_precision(&pairs, 0.99),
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
                let frames = drive::frames_of(&rows);
                drives.push(drive::run_drive(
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
