//! Entry points for fuzzing the host-side parsers: each takes arbitrary
//! bytes and must return (any result) without panicking, hanging or
//! allocating more than the input allows. Used by the libFuzzer targets of
//! `fuzz/` and by the deterministic mutation test `tests/fuzz.rs`.

use std::time::Duration;

use crate::io::inputs;
use crate::{checkpoint, import, inspect, AlignedBytes, EmbedOptions, RunLimits};

/// How long each deterministic fuzz target runs: `PANOLOC_FUZZ_SECS`
/// seconds, default 4 (the mutation tests of weights-tool and host-tests).
pub fn budget() -> Duration {
    let secs = std::env::var("PANOLOC_FUZZ_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4.0);
    Duration::from_secs_f64(secs)
}

/// The seed of a deterministic fuzz run: `PANOLOC_FUZZ_SEED`, else
/// `default`.
pub fn seed(default: u64) -> u64 {
    std::env::var("PANOLOC_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// The checkpoint reader (zip, pickle, safetensors, told apart by content),
/// loading everything and loading the model tensors only; a state dict that
/// loads is then converted (variant detection, import with its weight checks,
/// BatchNorm folding, blob writing) at a small input size.
pub fn checkpoint(bytes: &[u8]) {
    let _ = checkpoint::load_bytes(bytes);
    if let Ok(sd) = checkpoint::load_bytes_filtered(bytes, &import::is_model_tensor) {
        let opts = import::ImportOptions {
            input_size: (16, 32),
            points: 64,
            no_attention: false,
            max_memory: 256 << 20,
            normalisation: crate::io::inputs::REFERENCE_NORMALISATION,
        };
        let opts = crate::ConvertOptions::float(opts, panoloc::format::Precision::F32);
        let _ = crate::convert_state_dict(&sd, &opts);
    }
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
    let opts = EmbedOptions {
        limits: RunLimits {
            max_arena_bytes: 16 << 20,
            max_macs: 50_000_000,
        },
        ..EmbedOptions::default()
    };
    let _ = crate::embed_all(&blob, &[vec![0.0; len]], &opts);
}

/// The database loader, `db inspect`, a top-k search and a sequence filter
/// step with a query of ones: once as given and once with the checksum made
/// to match.
pub fn database(bytes: &[u8]) {
    run_database(bytes);
    let crc = panoloc::format::database::field::CRC;
    if bytes.len() >= crc + 4 {
        let mut fixed = bytes.to_vec();
        let sum = panoloc::format::crc32_skipping(&fixed, crc);
        fixed[crc..crc + 4].copy_from_slice(&sum.to_le_bytes());
        run_database(&fixed);
    }
}

fn run_database(bytes: &[u8]) {
    let blob = AlignedBytes::new(bytes);
    let Ok(db) = panoloc::Database::from_blob(blob.bytes()) else {
        return;
    };
    let _ = crate::db::blob::inspect(blob.bytes());
    let query = vec![1.0f32; db.dim()];
    let mut scratch = vec![0i8; db.scratch_bytes()];
    let _ = db.top_k::<8>(&query, &mut scratch);
    let _ = db.top_k_refined_within::<2, 4>(&query, &mut scratch, 1.0);
    let _ = db.exact_distance(&query, db.len() - 1);
    let mut buffer = vec![0.0f32; panoloc::Localizer::buffer_len(db.len())];
    let config = panoloc::LocalizerConfig::DEFAULT;
    if let Ok(mut filter) = panoloc::Localizer::new(db, &mut buffer, config) {
        let _ = filter.step(&query, &mut scratch, None);
        let _ = filter.step(&query, &mut scratch, Some(panoloc::Motion::MaxTravel(5.0)));
    }
}

/// The input readers: `.npy` (f32 and u8, either order), PNG/JPEG, and
/// KITTI `.bin` scans (16 points drawn).
pub fn input(bytes: &[u8]) {
    let _ = inputs::npy_from_bytes::<f32>(bytes);
    let _ = inputs::npy_from_bytes::<u8>(bytes);
    let _ = inputs::decode_strict(bytes);
    let _ = inputs::kitti_from_bytes(std::path::Path::new("fuzz.bin"), bytes, 16, 7);
}
