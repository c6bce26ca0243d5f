//! Puts `memory.x` where the linker finds it and points the firmware at its
//! blob folder (`PANOLOC_FIRMWARE_BLOBS`, default `blobs/`).

use std::path::PathBuf;

fn main() {
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    std::fs::copy("memory.x", out.join("memory.x")).expect("copying memory.x to OUT_DIR");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");

    println!("cargo:rerun-if-env-changed=PANOLOC_FIRMWARE_BLOBS");
    let dir = std::env::var_os("PANOLOC_FIRMWARE_BLOBS")
        .map_or_else(|| PathBuf::from("blobs"), PathBuf::from);
    let dir = std::fs::canonicalize(&dir).unwrap_or_else(|_| {
        panic!(
            "no blob folder {}: make it with `cargo run --release -p host-tests --example firmware_blobs` \
             in the repository root (or set PANOLOC_FIRMWARE_BLOBS)",
            dir.display()
        )
    });
    for file in [
        "image.blob",
        "image_blob.rs",
        "queries.rgb",
        "database.blob",
    ] {
        let path = dir.join(file);
        assert!(path.is_file(), "{} is missing", path.display());
        println!("cargo:rerun-if-changed={}", path.display());
    }
    println!("cargo:rustc-env=PANOLOC_FIRMWARE_BLOBS={}", dir.display());
}
