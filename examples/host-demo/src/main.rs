//! The main job on bundled data: localize every held-out query image of the
//! demo world in a database of LiDAR sub-map descriptors, with the bundled
//! demo models at int8, and draw the result (see the library docs).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;
use panoloc_demo::{run, write_map, Options};

/// Localizes the demo world's held-out query drive in its LiDAR map.
#[derive(Parser, Debug)]
struct Cli {
    /// Localize only the first N queries.
    #[arg(long)]
    queries: Option<usize>,
    /// Where to write the PNG map of the result.
    #[arg(long, default_value = "target/demo-localization.png")]
    map: PathBuf,
    /// Likelihood temperature of the sequence filter (descriptor distance).
    #[arg(long, default_value_t = Options::default().temperature)]
    temperature: f32,
    /// Exit non-zero if single-shot recall@1 (in %) is below this.
    #[arg(long)]
    min_recall: Option<f64>,
}

fn main() -> Result<ExitCode> {
    let cli = Cli::parse();
    let opts = Options {
        max_queries: cli.queries,
        temperature: cli.temperature,
        ..Options::default()
    };
    let report = run(&opts)?;
    let [image, points, db] = report.flash_bytes;
    println!(
        "demo world: {} database places (mapping drive, held-out region), {} query images",
        report.database_entries,
        report.queries.len()
    );
    println!(
        "int8 blobs: image {image} B (arena {} B), points {points} B; database {db} B; flash total {} B",
        report.image_arena_bytes,
        image + points + db
    );
    println!(
        "{:>6} {:>17} {:>7} {:>8} {:>6} {:>7} {:>8} {:>8}",
        "query", "true x, y (m)", "match", "error m", "conf", "filter", "error m", "time ms"
    );
    for r in &report.queries {
        println!(
            "{:>6} {:>8.1},{:>8.1} {:>7} {:>8.1} {:>6.2} {:>7} {:>8.1} {:>8.2}",
            r.pose.id,
            r.pose.x,
            r.pose.y,
            r.matched.entry.place_id,
            r.error_m,
            r.matched.confidence,
            r.filtered.entry.place_id,
            r.filtered_error_m,
            r.time.as_secs_f64() * 1e3
        );
    }
    let rc = &report.recall;
    let pct = |v: Option<f64>| v.map_or(f64::NAN, |v| v * 100.0);
    println!(
        "\n2D->3D recall ({} m rule, {} queries, {} database entries, chance {:.1} %):",
        report.radius_m,
        rc.evaluated,
        rc.database,
        rc.chance * 100.0
    );
    println!(
        "  single shot: @1 {:.1} %  @5 {:.1} %  @10 {:.1} %  @1% (N={}) {:.1} %",
        pct(rc.at(1)),
        pct(rc.at(5)),
        pct(rc.at(10)),
        rc.one_percent_n,
        rc.recall_one_percent * 100.0
    );
    println!(
        "  sequence filter: @1 {:.1} %",
        report.sequence_recall_at_1 * 100.0
    );
    println!("  confidence threshold: answered, and correct among answered (single shot):");
    for t in [0.0f32, 0.05, 0.1, 0.2, 0.3] {
        let answered: Vec<_> = report
            .queries
            .iter()
            .filter(|r| r.matched.confidence >= t)
            .collect();
        let correct = answered
            .iter()
            .filter(|r| r.error_m <= report.radius_m)
            .count();
        println!(
            "    >= {t:.2}: {:5.1} % answered, {:5.1} % correct",
            answered.len() as f64 * 100.0 / report.queries.len().max(1) as f64,
            correct as f64 * 100.0 / answered.len().max(1) as f64
        );
    }
    let per_query = report.stages[3].as_secs_f64() * 1e3 / report.queries.len().max(1) as f64;
    println!(
        "time: world {:.1} s, image conversion {:.1} s, database {:.1} s, localization {:.1} s ({per_query:.1} ms per query)",
        report.stages[0].as_secs_f64(),
        report.stages[1].as_secs_f64(),
        report.stages[2].as_secs_f64(),
        report.stages[3].as_secs_f64()
    );
    write_map(&report, &cli.map)?;
    println!("map of the result: {}", cli.map.display());
    if let Some(min) = cli.min_recall {
        let got = pct(rc.at(1));
        if got.is_nan() || got < min {
            eprintln!("recall@1 {got:.1} % is below --min-recall {min} %");
            return Ok(ExitCode::FAILURE);
        }
    }
    Ok(ExitCode::SUCCESS)
}
