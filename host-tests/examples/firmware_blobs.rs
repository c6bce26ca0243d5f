//! Writes the files the firmware example includes (blob, constants, query
//! images) into `examples/firmware/blobs/`, or the folder given.
//!
//! ```sh
//! cargo run --release -p host-tests --example firmware_blobs [-- DIR] [--model NAME] [--f32]
//! ```
//!
//! `--model NAME` takes a committed small model instead of the demo model
//! (`ae_spherical`, `ae_resnet`, `scnn`, `resnet`: `SMALL_MODELS` in
//! `host-tests/src/firmware.rs`); `--f32` writes an f32 blob and normalised
//! queries, for the firmware's `f32-input` feature.

use std::path::PathBuf;

use anyhow::{bail, Context};
use host_tests::firmware::{default_dir, write_firmware_files_for, MODEL, SMALL_MODELS};

fn main() -> anyhow::Result<()> {
    let mut dir = None;
    let mut model = &MODEL;
    let mut f32 = false;
    let mut args = std::env::args_os().skip(1);
    while let Some(arg) = args.next() {
        match arg.to_str() {
            Some("--f32") => f32 = true,
            Some("--model") => {
                let name = args.next().context("--model needs a name")?;
                let name = name.to_string_lossy();
                model = SMALL_MODELS
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map(|(_, m)| m)
                    .with_context(|| format!("no small model {name}"))?;
            }
            Some(a) if a.starts_with("--") => bail!("unknown option {a}"),
            _ => dir = Some(PathBuf::from(arg)),
        }
    }
    let dir = dir.unwrap_or_else(default_dir);
    let files = write_firmware_files_for(model, f32, &dir)?;
    println!(
        "{} ({}): {} bytes of blob and {} queries in {}",
        model.checkpoint,
        if f32 { "f32" } else { "int8, u8 input" },
        files.blob.bytes().len(),
        files.queries.len(),
        dir.display()
    );
    Ok(())
}
