//! `weights-tool inspect`: what a blob holds and what it costs.

use std::path::PathBuf;

use anyhow::Result;
use weights_tool::{inspect, AlignedBytes};

/// Arguments of `inspect`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The blob.
    pub blob: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `inspect`.
pub fn run(args: Args) -> Result<()> {
    let Args { blob, json } = args;
    let report = inspect::inspect(AlignedBytes::read(&blob)?.bytes())?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", inspect::render(&report));
    }
    Ok(())
}
