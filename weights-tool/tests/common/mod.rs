//! Helpers shared by the CLI integration tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A file of `host-tests/golden`.
pub fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../host-tests/golden")
        .join(name)
}

/// Runs the tool with `args` (in the current directory; all paths are absolute).
///
/// When the tests run under an emulator (a cross target, whose runner in
/// `.cargo/config.toml` sets `PANOLOC_EXE_RUNNER`), the tool is run through
/// `PANOLOC_EXE_RUNNER` (a program and its arguments, split at whitespace)
/// too: the host cannot execute the target's binary by itself.
pub fn run(args: &[&str]) -> Output {
    let exe = env!("CARGO_BIN_EXE_weights-tool");
    let runner = std::env::var("PANOLOC_EXE_RUNNER").unwrap_or_default();
    let mut runner = runner.split_whitespace();
    let mut command = match runner.next() {
        Some(program) => {
            let mut c = Command::new(program);
            c.args(runner).arg(exe);
            c
        }
        None => Command::new(exe),
    };
    command.args(args).output().expect("running weights-tool")
}
