//! `weights-tool bench`: how fast a blob runs on this machine.

use std::path::PathBuf;

use anyhow::{Context, Result};
use weights_tool::{bench, AlignedBytes, RunLimits};

use super::parse_isa;

/// Arguments of `bench`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The blob.
    pub blob: PathBuf,
    /// Timed inferences per thread.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..))]
    pub iters: u32,
    /// Untimed inferences per thread before the timed ones.
    #[arg(long, default_value_t = 1)]
    pub warmup: u32,
    /// Threads running independent inferences at once, each on its own
    /// arena (one inference always runs on one thread: more threads
    /// measure throughput).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub threads: u32,
    /// Also time every op (best of --iters traced runs).
    #[arg(long)]
    pub ops: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Kernel variant to run (portable, sse2, avx2-fma, avx512,
    /// avx512-vnni; default the fastest this CPU has).
    #[arg(long, value_parser = parse_isa)]
    pub isa: Option<panoloc::Isa>,
    /// Refuse a blob whose arena is larger than this many bytes.
    #[arg(long, default_value_t = RunLimits::default().max_arena_bytes)]
    pub max_arena: usize,
    /// Refuse a blob whose inference takes more multiply-accumulates than this.
    #[arg(long, default_value_t = RunLimits::default().max_macs)]
    pub max_macs: u64,
}

/// Runs `bench`.
pub fn run(args: Args) -> Result<()> {
    let Args {
        blob,
        iters,
        warmup,
        threads,
        ops,
        json,
        isa,
        max_arena,
        max_macs,
    } = args;
    let bytes = AlignedBytes::read(&blob)?;
    let options = bench::Options {
        iters: iters as usize,
        warmup: warmup as usize,
        threads: threads as usize,
        per_op: ops,
        limits: RunLimits {
            max_arena_bytes: max_arena,
            max_macs,
        },
        isa,
    };
    let report = bench::run(&bytes, None, &options)
        .with_context(|| format!("benchmarking {}", blob.display()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", bench::render(&report));
    }
    Ok(())
}
