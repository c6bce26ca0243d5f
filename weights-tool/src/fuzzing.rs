//! Entry points for fuzzing the host-side parsers: each takes arbitrary
//! bytes and must return (any result) without panicking, hanging or
//! allocating more than the input allows. Used by the libFuzzer targets of
//! `fuzz/` and by the deterministic mutation test `tests/fuzz.rs`.

use crate::{checkpoint, import, inputs, inspect, AlignedBytes, RunLimits};

/// The checkpoint reader (zip, pickle, safetensors, told apart by content),
/// loading everything and loading the model tensors only.
pub fn checkpoint(bytes: &[u8]) {
    let _ = checkpoint::load_bytes(bytes);
    let _ = checkpoint::load_bytes_filtered(bytes, &import::is_model_tensor);
}

/// The restricted pickle reader on its own, then inside a valid zip archive
/// (stored, CRC correct) so that the interpretation of torch globals runs.
pub fn pickle(bytes: &[u8]) {
    let _ = checkpoint::pickle::parse(bytes);
    let _ = checkpoint::load_bytes(&stored_zip(&[("fuzz/data.pkl", bytes)]));
}

/// A zip archive of uncompressed entries.
pub fn stored_zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    use std::io::Write;
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        // Writing to memory cannot fail.
        let _ = w.start_file(*name, opts);
        let _ = w.write_all(data);
    }
    w.finish().map(|c| c.into_inner()).unwrap_or_default()
}

/// The blob loader, `inspect`, and (within small limits) inference on a
/// zero input: once as given and once with the checksum made to match, so
/// that mutations get past the CRC check.
pub fn blob(bytes: &[u8]) {
    run_blob(bytes);
    let crc = panoloc::format::field::CRC;
    if bytes.len() >= crc + 4 {
        let mut fixed = bytes.to_vec();
        let sum = panoloc::format::crc32_skipping(&fixed, crc);
        fixed[crc..crc + 4].copy_from_slice(&sum.to_le_bytes());
        run_blob(&fixed);
    }
}

fn run_blob(bytes: &[u8]) {
    let blob = AlignedBytes::new(bytes);
    let Ok(model) = panoloc::Model::from_blob(blob.bytes()) else {
        return;
    };
    let _ = inspect::inspect(blob.bytes());
    let h = model.header();
    let len = match h.branch {
        panoloc::Branch::Image => 3 * h.input_dims[1] * h.input_dims[2],
        panoloc::Branch::Points => 3 * h.input_dims[0],
    };
    if len > 1 << 20 {
        return;
    }
    let limits = RunLimits {
        max_arena_bytes: 16 << 20,
        max_macs: 50_000_000,
    };
    let _ = crate::embed_all_within(&blob, &[vec![0.0; len]], &limits);
}

/// The input readers: `.npy` (f32 and u8, either order) and PNG/JPEG.
pub fn input(bytes: &[u8]) {
    let _ = inputs::npy_from_bytes::<f32>(bytes);
    let _ = inputs::npy_from_bytes::<u8>(bytes);
    let _ = inputs::decode_strict(bytes);
}
