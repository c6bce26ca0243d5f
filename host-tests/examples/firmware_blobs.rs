//! Writes the files the firmware example includes (blob, constants, query
//! images) into `examples/firmware/blobs/`, or the folder given.
//!
//! ```sh
//! cargo run --release -p host-tests --example firmware_blobs [-- DIR]
//! ```

use std::path::PathBuf;

use host_tests::firmware::{default_dir, write_firmware_files, MODEL};

fn main() -> anyhow::Result<()> {
    let dir = std::env::args_os()
        .nth(1)
        .map_or_else(default_dir, PathBuf::from);
    let files = write_firmware_files(&dir)?;
    println!(
        "{} (int8, u8 input): {} bytes of blob and {} queries in {}",
        MODEL.checkpoint,
        files.blob.bytes().len(),
        files.queries.len(),
        dir.display()
    );
    Ok(())
}
