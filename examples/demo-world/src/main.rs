//! Writes the demo-world data set: `cargo run --release -p demo-world -- --out DIR`.

use anyhow::{bail, Context, Result};
use clap::Parser;
use demo_world::{write_dataset, PoseFilter, Split, Traversal, World, WorldConfig};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// Generates the synthetic town and writes its place-recognition data set (world.json,
/// poses.csv, images/<id>.png, submaps/<id>.bin, map.png). The defaults are the canonical set.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// World seed.
    #[arg(long, default_value_t = WorldConfig::default().seed)]
    seed: u64,
    /// Image size as HxW.
    #[arg(long, default_value = "64x128", value_parser = parse_size)]
    image_size: (u32, u32),
    /// Records per sub-map.
    #[arg(long, default_value_t = WorldConfig::default().points)]
    points: usize,
    /// Write only this split (train or test).
    #[arg(long)]
    split: Option<Split>,
    /// Query drives: the canonical set's two, or more for a finer evaluation (the demo
    /// models were trained on the first two; write further ones with `--split test`).
    #[arg(long, default_value_t = WorldConfig::default().query_drives,
          value_parser = clap::value_parser!(u8).range(1..))]
    query_drives: u8,
    /// Write only these traversals (comma separated: map,query,query2,...).
    #[arg(long, value_delimiter = ',', value_parser = parse_traversal)]
    traversals: Vec<Traversal>,
    /// Carry each query drive once, at its middle, to a part of the route at least 200 m
    /// back, the odometry unaware (world.json's kidnap_index says where).
    #[arg(long)]
    kidnap: bool,
    /// Rays per pixel along each axis (anti-aliasing).
    #[arg(long, default_value_t = WorldConfig::default().supersample)]
    supersample: u32,
    /// Worker threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (h, w) = s
        .split_once('x')
        .ok_or_else(|| format!("`{s}` is not HxW"))?;
    let parse = |v: &str| v.parse::<u32>().map_err(|e| format!("`{v}`: {e}"));
    let (h, w) = (parse(h)?, parse(w)?);
    if h == 0 || w == 0 {
        return Err("image size must be positive".into());
    }
    Ok((h, w))
}

fn parse_traversal(s: &str) -> Result<Traversal, String> {
    Traversal::from_name(s)
        .ok_or_else(|| format!("unknown traversal `{s}` (map, query, query2, query3, ...)"))
}

fn run(cli: Cli) -> Result<()> {
    if cli.points == 0 || cli.supersample == 0 {
        bail!("--points and --supersample must be positive");
    }
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting up threads")?;
    }
    let start = Instant::now();
    let config = WorldConfig {
        seed: cli.seed,
        image_height: cli.image_size.0,
        image_width: cli.image_size.1,
        points: cli.points,
        supersample: cli.supersample,
        query_drives: cli.query_drives,
        kidnap: cli.kidnap,
        ..WorldConfig::default()
    };
    let world = World::generate(&config);
    let filter = PoseFilter {
        split: cli.split,
        traversals: cli.traversals,
    };
    let summary = write_dataset(&world, &cli.out, &filter)?;
    let test: usize = summary
        .counts
        .iter()
        .filter(|(k, _)| k.1 == Split::Test)
        .map(|(_, v)| v)
        .sum();
    let per_drive: Vec<String> = config
        .traversals()
        .into_iter()
        .map(|t| format!("{} {}", t.name(), summary.of(t)))
        .collect();
    println!(
        "demo-world seed {}: {} places ({}; test {}), {}x{} images, {} points, \
         route {:.0} m -> {} in {:.1} s",
        config.seed,
        summary.total(),
        per_drive.join(", "),
        test,
        config.image_height,
        config.image_width,
        config.points,
        world.route().length(),
        cli.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_consistent() {
        Cli::command().debug_assert();
        let cli = Cli::parse_from([
            "demo-world",
            "--out",
            "x",
            "--split",
            "test",
            "--traversals",
            "map,query",
        ]);
        assert_eq!(cli.split, Some(Split::Test));
        assert_eq!(cli.traversals, vec![Traversal::Map, Traversal::Query(1)]);
        assert_eq!(cli.query_drives, 2);
        assert!(parse_traversal("query12").is_ok() && parse_traversal("query1").is_err());
        assert_eq!(cli.image_size, (64, 128));
        assert!(parse_size("64by128").is_err());
    }
}
