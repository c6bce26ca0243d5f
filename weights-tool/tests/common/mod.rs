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
pub fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_weights-tool"))
        .args(args)
        .output()
        .expect("running weights-tool")
}
