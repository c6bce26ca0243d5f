//! The main job on bundled data: localize every frame of a demo town's query
//! drive in the LiDAR map of the whole town, with the bundled demo models at
//! int8, and draw the result (see the library docs).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;
use panoloc_demo::{picture, run, Options, TOWN};

/// Localizes a demo town's query drive in the LiDAR map of the whole town.
#[derive(Parser, Debug)]
struct Cli {
    /// The town (`demo-world --seed`); the demo models never saw 1-99.
    #[arg(long, default_value_t = TOWN)]
    seed: u64,
    /// Carry the robot once to another part of the route, odometry unaware.
    #[arg(long)]
    kidnap: bool,
    /// Localize only the first N frames.
    #[arg(long)]
    queries: Option<usize>,
    /// Where to write the PNG picture of the result.
    #[arg(long, default_value = "target/demo-localization.png")]
    map: PathBuf,
    /// Exit non-zero if the filter's recall@1 over all frames (in %) is below this.
    #[arg(long)]
    min_recall: Option<f64>,
}

fn main() -> Result<ExitCode> {
    let cli = Cli::parse();
    let opts = Options {
        town: cli.seed,
        kidnap: cli.kidnap,
        max_queries: cli.queries,
        ..Options::default()
    };
    let report = run(&opts)?;
    let [image, points, db] = report.flash_bytes;
    println!(
        "demo town {}: {} database places (the whole mapping drive), {} frames of the query drive",
        cli.seed,
        report.database_entries,
        report.frames.len()
    );
    println!(
        "int8 blobs: image {image} B (arena {} B), points {points} B; database {db} B; flash total {} B",
        report.image_arena_bytes,
        image + points + db
    );
    println!(
        "{:>6} {:>17} {:>7} {:>8} {:>7} {:>8} {:>6} {:>4} {:>8}",
        "frame",
        "true x, y (m)",
        "single",
        "error m",
        "filter",
        "error m",
        "conf",
        "rep",
        "time ms"
    );
    for (r, time) in report.frames.iter().zip(&report.times) {
        println!(
            "{:>6} {:>8.1},{:>8.1} {:>7} {:>8.1} {:>7} {:>8.1} {:>6.3} {:>4} {:>8.2}",
            r.id,
            r.position[0],
            r.position[1],
            r.single_place,
            r.single_error_m,
            r.place,
            r.error_m,
            r.confidence,
            if r.reported { "yes" } else { "no" },
            time.as_secs_f64() * 1e3
        );
    }
    let rc = &report.recall;
    let s = &report.summary;
    let pct = |v: f64| v * 100.0;
    println!(
        "\n2D->3D, {} m rule, {} frames, {} database places (chance {:.1} %):",
        report.radius_m,
        rc.evaluated,
        rc.database,
        pct(rc.chance)
    );
    println!(
        "  single shot: @1 {:.1} %  @5 {:.1} %  @10 {:.1} %",
        rc.at(1).map_or(f64::NAN, pct),
        rc.at(5).map_or(f64::NAN, pct),
        rc.at(10).map_or(f64::NAN, pct)
    );
    let frames_or_none = |v: Option<usize>| v.map_or("never".to_string(), |v| v.to_string());
    println!(
        "  filter: @1 {:.1} % of all frames; first right at frame {}, longest wrong run after it {}",
        pct(s.recall()),
        frames_or_none(s.first_right),
        s.longest_wrong_run
    );
    println!(
        "  reported: {:.1} % of the frames, {:.1} % of them right (threshold {})",
        pct(s.reported_fraction()),
        pct(s.reported_precision()),
        opts.filter.report_threshold
    );
    if let Some(k) = s.kidnap_index {
        println!(
            "  kidnapped at frame {k}: right and reported again after {} frames",
            frames_or_none(s.relocalized_after)
        );
    }
    let per_query = report.stages[3].as_secs_f64() * 1e3 / report.frames.len().max(1) as f64;
    println!(
        "time: towns {:.1} s, image conversion {:.1} s, database {:.1} s, localization {:.1} s \
         ({per_query:.1} ms a frame, of which the filter step {:.0} us)",
        report.stages[0].as_secs_f64(),
        report.stages[1].as_secs_f64(),
        report.stages[2].as_secs_f64(),
        report.stages[3].as_secs_f64(),
        s.step_us
    );
    if let Some(dir) = cli.map.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    picture::draw(&report)
        .save(&cli.map)
        .with_context(|| format!("writing {}", cli.map.display()))?;
    println!("picture of the result: {}", cli.map.display());
    if let Some(min) = cli.min_recall {
        let got = pct(s.recall());
        if got < min {
            eprintln!("filter recall@1 {got:.1} % is below --min-recall {min} %");
            return Ok(ExitCode::FAILURE);
        }
    }
    Ok(ExitCode::SUCCESS)
}
