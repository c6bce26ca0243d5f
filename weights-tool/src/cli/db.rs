//! `weights-tool db`: place databases: build, inspect, query, evaluate, localize.

use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use clap::{Subcommand, ValueEnum};
use weights_tool::db;
use weights_tool::AlignedBytes;

/// Descriptor storage of a database.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DbPrecisionArg {
    /// 32-bit floats.
    F32,
    /// 16-bit floats.
    F16,
    /// Int8 with one scale per entry.
    Int8,
    /// Int8 plus an int8 residual per value (16-bit): searched in int8, a
    /// shortlist re-ranked by exact distance (as faiss IndexRefine).
    Int8Refine,
}

impl DbPrecisionArg {
    fn storage(self) -> panoloc::format::database::Storage {
        use panoloc::format::database::Storage;
        match self {
            DbPrecisionArg::F32 => Storage::F32,
            DbPrecisionArg::F16 => Storage::F16,
            DbPrecisionArg::Int8 => Storage::I8,
            DbPrecisionArg::Int8Refine => Storage::I8Refine,
        }
    }
}

/// Which rows of `poses.csv` to use.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum SplitArg {
    /// The test split.
    Test,
    /// The training split.
    Train,
    /// Every row.
    All,
}

impl SplitArg {
    fn name(self) -> &'static str {
        match self {
            SplitArg::Test => "test",
            SplitArg::Train => "train",
            SplitArg::All => "all",
        }
    }
}

#[derive(Subcommand, Debug)]
pub enum DbCommand {
    /// Embeds the sub-maps of the chosen rows of poses.csv with a point
    /// model blob and writes a database blob.
    Build {
        /// The point-cloud model blob.
        #[arg(long)]
        model: PathBuf,
        /// Directory of `<id>.bin` sub-maps (KITTI float32 x,y,z,intensity,
        /// normalised, exactly the model's point count).
        #[arg(long)]
        submaps: PathBuf,
        /// `poses.csv` (header `id,x,y,heading,traversal,split`).
        #[arg(long)]
        poses: PathBuf,
        /// Where to write the database.
        #[arg(short, long)]
        output: PathBuf,
        /// Descriptor storage.
        #[arg(long, value_enum, default_value = "f32")]
        precision: DbPrecisionArg,
        /// Traversal whose rows make the database (several: comma-separated; `name*`: every
        /// traversal whose name starts with `name`).
        #[arg(long, default_value = "map")]
        traversal: String,
        /// Split of the rows (`all`: the whole map).
        #[arg(long, visible_alias = "db-split", value_enum, default_value = "test")]
        split: SplitArg,
        /// Positive radius in metres stored in the database (default:
        /// `positive_radius_m` of world.json beside poses.csv, else 20).
        #[arg(long)]
        radius: Option<f32>,
    },
    /// Describes a database: entries, dimension, precision, sizes, ranges.
    Inspect {
        /// The database blob.
        db: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The nearest database entries of each input (image or point cloud).
    Query {
        /// The model blob the inputs are embedded with.
        #[arg(long)]
        model: PathBuf,
        /// The database blob.
        #[arg(long)]
        db: PathBuf,
        /// Inputs, as `embed` reads them.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Number of entries per input.
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
        top_k: u32,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Recall@1/5/10/20 and @1% of a data set directory (poses.csv,
    /// images/<id>.png, submaps/<id>.bin, optional world.json): 2D->3D and
    /// 3D->2D with both models, 2D->2D with the image model, 3D->3D with the
    /// point model.
    Eval {
        /// The image model blob.
        #[arg(long)]
        image_model: Option<PathBuf>,
        /// The point-cloud model blob.
        #[arg(long)]
        point_model: Option<PathBuf>,
        /// The data set directory.
        #[arg(long)]
        data: PathBuf,
        /// Traversal of the queries (several: comma-separated, e.g. `query,query2`; `query*`:
        /// every traversal whose name starts with `query`).
        #[arg(long, default_value = "query")]
        query_traversal: String,
        /// Traversal of the database (several: comma-separated; `name*` as above).
        #[arg(long, default_value = "map")]
        db_traversal: String,
        /// Split of the queries (and of the database, without --db-split).
        #[arg(long, value_enum, default_value = "test")]
        split: SplitArg,
        /// Split of the database (`all`: the whole map).
        #[arg(long, value_enum)]
        db_split: Option<SplitArg>,
        /// Positive radius in metres (default: world.json, else 20).
        #[arg(long)]
        radius: Option<f32>,
        /// Storage of the searched databases.
        #[arg(long, value_enum, default_value = "f32")]
        precision: DbPrecisionArg,
        /// Compare every task query by query with this image model (say the
        /// f32 blob of an int8 one): how many nearest entries differ, how
        /// many queries only one of the two finds at 1, and McNemar's exact
        /// p-value of the difference.
        #[arg(long)]
        baseline_image_model: Option<PathBuf>,
        /// The same with this point model (a branch without a baseline
        /// model is compared with itself).
        #[arg(long)]
        baseline_point_model: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Runs the sequence filter over query drives of one or more data sets
    /// (one town each), frame by frame in poses.csv order, against a
    /// database of each town's map: per frame the single-shot match and the
    /// filter's estimate, confidence and report; per drive and overall the
    /// recall over every frame, reports, runs of wrong estimates and
    /// kidnap recovery. Several values of a filter parameter run each
    /// combination (descriptors are computed once): the way to choose them.
    Localize {
        /// The image model blob (the queries).
        #[arg(long)]
        image_model: PathBuf,
        /// The point-cloud model blob (the database).
        #[arg(long)]
        point_model: PathBuf,
        /// Data set directories (comma-separated or repeated), one town each.
        #[arg(long, required = true, value_delimiter = ',')]
        data: Vec<PathBuf>,
        /// Traversals of the query drives (comma-separated; `name*`: every traversal whose
        /// name starts with `name`).
        #[arg(long, default_value = "query*")]
        query_traversal: String,
        /// Split of the query rows.
        #[arg(long, value_enum, default_value = "all")]
        split: SplitArg,
        /// Traversal of the database.
        #[arg(long, default_value = "map")]
        db_traversal: String,
        /// Split of the database rows (`all`: the whole map).
        #[arg(long, value_enum, default_value = "all")]
        db_split: SplitArg,
        /// Positive radius in metres (default: world.json, else 20).
        #[arg(long)]
        radius: Option<f32>,
        /// Storage of the database.
        #[arg(long, value_enum, default_value = "int8")]
        precision: DbPrecisionArg,
        /// Likelihood temperature, relative to each frame's distance spread (comma-separated:
        /// each value).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.temperature])]
        temperature: Vec<f32>,
        /// Likelihood floor, in (0, 1] (comma-separated: each value).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.likelihood_floor])]
        likelihood_floor: Vec<f32>,
        /// Share of the belief spread uniformly each step, in [0, 1) (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.uniform_mix])]
        uniform_mix: Vec<f32>,
        /// Share of the belief that changes direction each step, in [0, 1] (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.turn_probability])]
        turn_probability: Vec<f32>,
        /// The confidence from which an estimate is reported (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [panoloc::LocalizerConfig::DEFAULT.report_threshold])]
        report_threshold: Vec<f32>,
        /// Odometry error: the standard deviation's constant part, metres.
        #[arg(long, default_value_t = weights_tool::db::drive::OdometryError::DEFAULT.sigma_m)]
        odometry_sigma: f32,
        /// Odometry error: the standard deviation's part proportional to the distance.
        #[arg(long, default_value_t = weights_tool::db::drive::OdometryError::DEFAULT.fraction)]
        odometry_fraction: f32,
        /// Exit non-zero if the filter's recall@1 over every frame (in %) is below this.
        #[arg(long)]
        min_recall: Option<f64>,
        /// Print JSON (every frame).
        #[arg(long)]
        json: bool,
    },
}

/// Runs `db` subcommand `command`.
pub fn run(command: DbCommand) -> Result<()> {
    match command {
        DbCommand::Build {
            model,
            submaps,
            poses,
            output,
            precision,
            traversal,
            split,
            radius,
        } => {
            let blob = db::build(&db::BuildOptions {
                model,
                submaps,
                poses,
                storage: precision.storage(),
                traversal,
                split: split.name().into(),
                radius,
                output: output.clone(),
            })?;
            let r = db::blob::inspect(blob.bytes())?;
            println!(
                "wrote {}: {} entries of {} values ({}), {} bytes",
                output.display(),
                r.entries,
                r.dim,
                r.precision,
                r.total_bytes
            );
        }
        DbCommand::Inspect { db, json } => {
            let r = db::blob::inspect(AlignedBytes::read(&db)?.bytes())
                .with_context(|| db.display().to_string())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", db::blob::render(&r));
            }
        }
        DbCommand::Query {
            model,
            db: db_path,
            inputs,
            top_k,
            json,
        } => {
            let blob = AlignedBytes::read(&db_path)?;
            let results = db::query(&model, &blob, &inputs, top_k as usize)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&results)?);
            } else {
                print!("{}", db::render_query(&results));
            }
        }
        DbCommand::Eval {
            image_model,
            point_model,
            data,
            query_traversal,
            db_traversal,
            split,
            db_split,
            radius,
            precision,
            baseline_image_model,
            baseline_point_model,
            json,
        } => {
            let report = db::evaluate(&db::EvalOptions {
                image_model,
                point_model,
                data,
                query_traversal,
                db_traversal,
                split: split.name().into(),
                db_split: db_split.unwrap_or(split).name().into(),
                radius,
                storage: precision.storage(),
                baseline_image_model,
                baseline_point_model,
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", db::render_eval(&report));
            }
        }
        DbCommand::Localize {
            image_model,
            point_model,
            data,
            query_traversal,
            split,
            db_traversal,
            db_split,
            radius,
            precision,
            temperature,
            likelihood_floor,
            uniform_mix,
            turn_probability,
            report_threshold,
            odometry_sigma,
            odometry_fraction,
            min_recall,
            json,
        } => {
            // Every combination of the values given.
            let mut configs = vec![panoloc::LocalizerConfig::DEFAULT];
            type Setter = fn(&mut panoloc::LocalizerConfig, f32);
            let grid: [(&[f32], Setter); 5] = [
                (&temperature, |c, v| c.temperature = v),
                (&likelihood_floor, |c, v| c.likelihood_floor = v),
                (&uniform_mix, |c, v| c.uniform_mix = v),
                (&turn_probability, |c, v| c.turn_probability = v),
                (&report_threshold, |c, v| c.report_threshold = v),
            ];
            for (values, set) in grid {
                configs = configs
                    .iter()
                    .flat_map(|c| {
                        values.iter().map(move |&v| {
                            let mut c = *c;
                            set(&mut c, v);
                            c
                        })
                    })
                    .collect();
            }
            ensure!(
                odometry_sigma.is_finite()
                    && odometry_sigma >= 0.0
                    && odometry_fraction.is_finite()
                    && odometry_fraction >= 0.0,
                "--odometry-sigma and --odometry-fraction must be finite and >= 0"
            );
            let report = db::localize(&db::LocalizeOptions {
                image_model,
                point_model,
                data,
                query_traversal,
                query_split: split.name().into(),
                db_traversal,
                db_split: db_split.name().into(),
                radius,
                storage: precision.storage(),
                configs,
                odometry: weights_tool::db::drive::OdometryError {
                    sigma_m: odometry_sigma,
                    fraction: odometry_fraction,
                },
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", db::render_localize(&report));
            }
            if let Some(min) = min_recall {
                let worst = report
                    .configs
                    .iter()
                    .map(|c| c.recall * 100.0)
                    .fold(f64::INFINITY, f64::min);
                ensure!(
                    worst >= min,
                    "filter recall@1 {worst:.1} % is below --min-recall {min} %"
                );
            }
        }
    }
    Ok(())
}
