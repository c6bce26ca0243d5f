//! The `weights-tool` command line: parses the arguments and runs the
//! subcommand (each in its module of [`cli`]).

mod cli;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Converts AE-CrossModal PyTorch checkpoints into panoloc flash blobs,
/// inspects blobs and runs them on the host.
#[derive(Parser, Debug)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Converts a checkpoint (torch.save file or .safetensors) into a blob.
    Convert(cli::convert::Args),
    /// Describes a blob: branch, variant, per-layer table, flash and arena bytes.
    Inspect(cli::inspect::Args),
    /// Converts a checkpoint to int8 and compares it with its float original:
    /// per-layer signal-to-quantization-noise ratio and descriptor agreement.
    Verify(cli::verify::Args),
    /// Runs a blob on inputs and writes the descriptors as `.npy` `[inputs, D]`.
    Embed(cli::embed::Args),
    /// Times a blob on this machine with a synthetic input (no data set
    /// needed): latency min and median, MAC/s, kernel variant, arena and
    /// flash bytes.
    Bench(cli::bench::Args),
    /// Place databases: build, inspect, query, evaluate.
    Db {
        #[command(subcommand)]
        command: cli::db::DbCommand,
    },
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Convert(args) => cli::convert::run(args),
        Command::Inspect(args) => cli::inspect::run(args),
        Command::Verify(args) => cli::verify::run(args),
        Command::Embed(args) => cli::embed::run(args),
        Command::Bench(args) => cli::bench::run(args),
        Command::Db { command } => cli::db::run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    #[test]
    fn cli_is_well_formed() {
        super::Cli::command().debug_assert();
    }
}
