//! Deterministic mutation fuzzing of the host-side parsers (the entry points
//! of `weights_tool::fuzzing`, which the libFuzzer targets of `fuzz/` also
//! call). Seeds are the checkpoint fixtures, inputs that once crashed or
//! exhausted memory (a deflate bomb, an entry larger than it declares, a
//! pickle of a million objects), a converted blob and generated `.npy`,
//! PNG and JPEG files. Every execution must return within 5 s without
//! panicking; a failing input is written to `target/fuzz-findings/`.
//!
//! By default each target runs for `PANOLOC_FUZZ_SECS` = 4 seconds (CI);
//! set it to e.g. 3600 to fuzz for an hour, and `PANOLOC_FUZZ_SEED` to vary
//! the sequence. The number of executions is printed. With
//! `PANOLOC_FUZZ_CORPUS=DIR` the seeds of each target are also written to
//! `DIR/<target>/` (the seed corpus of the libFuzzer targets in `fuzz/`).

use std::io::Write;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use weights_tool::fuzzing;

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name),
    )
    .unwrap()
}

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../host-tests/golden")
        .join(name)
}

/// Values that often sit on a boundary of a length or count check.
const INTERESTING: [u32; 10] = [
    0,
    1,
    0x7F,
    0x80,
    0xFF,
    0xFFFF,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFF,
    0x1000_0000,
];

/// One random mutation of `data` (some bytes changed, a range removed,
/// duplicated or spliced from another seed, an interesting word written).
fn mutate(rng: &mut ChaCha8Rng, data: &mut Vec<u8>, other: &[u8]) {
    if data.is_empty() {
        data.push(rng.gen());
        return;
    }
    match rng.gen_range(0..7) {
        0 => {
            for _ in 0..rng.gen_range(1..8) {
                let i = rng.gen_range(0..data.len());
                data[i] ^= 1 << rng.gen_range(0..8);
            }
        }
        1 => {
            for _ in 0..rng.gen_range(1..4) {
                let i = rng.gen_range(0..data.len());
                data[i] = rng.gen();
            }
        }
        2 => {
            let i = rng.gen_range(0..data.len());
            let v = INTERESTING[rng.gen_range(0..INTERESTING.len())].to_le_bytes();
            for (j, b) in v.iter().enumerate().take(data.len() - i) {
                data[i + j] = *b;
            }
        }
        3 => {
            let cut = rng.gen_range(0..data.len());
            data.truncate(cut);
        }
        4 => {
            let a = rng.gen_range(0..data.len());
            let b = rng.gen_range(a..=data.len().min(a + 64));
            data.drain(a..b);
        }
        5 => {
            let a = rng.gen_range(0..data.len());
            let b = rng.gen_range(a..=data.len().min(a + 64));
            let chunk = data[a..b].to_vec();
            let at = rng.gen_range(0..=data.len());
            data.splice(at..at, chunk);
        }
        _ => {
            if !other.is_empty() {
                let a = rng.gen_range(0..other.len());
                let b = rng.gen_range(a..=other.len().min(a + 256));
                let at = rng.gen_range(0..=data.len());
                data.splice(at..at, other[a..b].iter().copied());
            }
        }
    }
}

/// Runs `target` on mutations of `seeds` for the time budget; panics (after
/// saving the input) on a panic or an execution over 5 s (a hang; the
/// slowest seen is printed, about 2 s for a blob on a loaded 2-core machine).
fn fuzz(name: &str, seeds: &[Vec<u8>], target: fn(&[u8])) {
    let mut rng = ChaCha8Rng::seed_from_u64(fuzzing::seed(10) ^ name.len() as u64);
    let (start, budget) = (Instant::now(), fuzzing::budget());
    let (mut execs, mut slowest) = (0u64, Duration::ZERO);
    if let Some(dir) = std::env::var_os("PANOLOC_FUZZ_CORPUS") {
        let dir = Path::new(&dir).join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for s in seeds {
            let file = dir.join(format!("seed-{:08x}", panoloc::format::crc32(s)));
            std::fs::write(file, s).unwrap();
        }
    }
    for s in seeds {
        check(name, s, target, &mut slowest);
        execs += 1;
    }
    while start.elapsed() < budget {
        let mut data = seeds[rng.gen_range(0..seeds.len())].clone();
        let other = &seeds[rng.gen_range(0..seeds.len())];
        for _ in 0..rng.gen_range(1..5) {
            mutate(&mut rng, &mut data, other);
        }
        check(name, &data, target, &mut slowest);
        execs += 1;
    }
    println!(
        "fuzz {name}: {execs} executions in {:.1} s, slowest {:.3} s, no findings",
        start.elapsed().as_secs_f64(),
        slowest.as_secs_f64()
    );
}

fn check(name: &str, data: &[u8], target: fn(&[u8]), slowest: &mut Duration) {
    let t = Instant::now();
    let result = catch_unwind(AssertUnwindSafe(|| target(data)));
    let took = t.elapsed();
    *slowest = (*slowest).max(took);
    if result.is_err() || took > Duration::from_secs(5) {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/fuzz-findings");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("{name}-{:08x}.bin", panoloc::format::crc32(data)));
        std::fs::write(&path, data).unwrap();
        panic!(
            "fuzz {name}: {} on the input saved as {}",
            if result.is_err() {
                "panic".to_string()
            } else {
                format!("{:.1} s execution", took.as_secs_f64())
            },
            path.display()
        );
    }
}

fn deflated_zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, data) in entries {
        w.start_file(*name, opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// The data.pkl of a checkpoint fixture.
fn pickle_of(zip_bytes: &[u8]) -> Vec<u8> {
    let mut a = zip::ZipArchive::new(std::io::Cursor::new(zip_bytes)).unwrap();
    let name = a
        .file_names()
        .map(|n| n.unwrap().into_owned())
        .find(|n| n.ends_with("data.pkl"))
        .unwrap();
    let mut buf = Vec::new();
    std::io::Read::read_to_end(&mut a.by_name(&name).unwrap(), &mut buf).unwrap();
    buf
}

/// `bytes` (a safetensors file of f32 tensors) with element 3 of tensor
/// `name` set to `value`.
fn patch_safetensors(bytes: &[u8], name: &str, value: f32) -> Vec<u8> {
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    let start = header[name]["data_offsets"][0].as_u64().unwrap() as usize;
    let at = 8 + header_len + start + 12;
    let mut out = bytes.to_vec();
    out[at..at + 4].copy_from_slice(&value.to_le_bytes());
    out
}

fn crash_seeds() -> Vec<Vec<u8>> {
    let mut bomb = vec![0x80, 2];
    bomb.extend(std::iter::repeat_n(b'}', 2_000_000));
    bomb.push(b'.');
    let mut liar = deflated_zip(&[("liar/data.pkl", &vec![b'N'; 100_000])]);
    liar[22..26].copy_from_slice(&100u32.to_le_bytes());
    let cd = liar.windows(4).position(|w| w == b"PK\x01\x02").unwrap();
    liar[cd + 24..cd + 28].copy_from_slice(&100u32.to_le_bytes());
    vec![deflated_zip(&[("bomb/data.pkl", &bomb)]), liar]
}

#[test]
fn fuzz_checkpoint_reader() {
    let mut seeds = vec![
        fixture("ckpt_dict.pth.tar"),
        fixture("bare_module.pt"),
        fixture("bare_module_proto5.pt"),
        fixture("tiny.safetensors"),
    ];
    seeds.extend(crash_seeds());
    // Whole checkpoints that convert, so that mutations reach the import's
    // checks (shapes, non-finite weights, BatchNorm variances), and the
    // corrupt-weight cases of tests/hostile.rs.
    let scnn = std::fs::read(golden("image_scnn.safetensors")).unwrap();
    seeds.push(scnn.clone());
    seeds.push(std::fs::read(golden("point_plain.ckpt")).unwrap());
    for (name, value) in [
        ("encoder.layer2.0.conv1.weight", f32::NAN),
        ("encoder.layer3.0.bn1.running_var", -0.5),
    ] {
        seeds.push(patch_safetensors(&scnn, name, value));
    }
    fuzz("checkpoint", &seeds, fuzzing::checkpoint);
}

#[test]
fn fuzz_pickle_reader() {
    let mut seeds: Vec<Vec<u8>> = [
        "ckpt_dict.pth.tar",
        "bare_module.pt",
        "bare_module_proto5.pt",
    ]
    .iter()
    .map(|n| pickle_of(&fixture(n)))
    .collect();
    // A pickle of more objects than the budget allows.
    let mut many = vec![0x80, 2];
    many.extend(std::iter::repeat_n(
        b'}',
        weights_tool::checkpoint::MAX_PICKLE_OBJECTS + 2,
    ));
    many.push(b'.');
    fuzzing::pickle(&many);
    seeds
        .push(b"\x80\x02}q\x00(X\x01\x00\x00\x00acos\nsystem\nX\x02\x00\x00\x00ls\x85Ru.".to_vec());
    fuzz("pickle", &seeds, fuzzing::pickle);
}

#[test]
fn fuzz_blob_loader() {
    let opts = weights_tool::ImportOptions {
        input_size: (16, 32),
        points: 64,
        no_attention: false,
        max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
        normalisation: weights_tool::io::inputs::REFERENCE_NORMALISATION,
    };
    let seeds: Vec<Vec<u8>> = ["image_scnn.pth.tar", "point_plain.ckpt"]
        .iter()
        .flat_map(|n| {
            [
                panoloc::format::Precision::F32,
                panoloc::format::Precision::F16,
            ]
            .map(|p| {
                weights_tool::convert(&golden(n), &weights_tool::ConvertOptions::float(opts, p))
                    .unwrap()
                    .0
            })
        })
        .collect();
    fuzz("blob", &seeds, fuzzing::blob);
}

#[test]
fn fuzz_input_readers() {
    let npy = |fortran: bool, shape: &[u64]| -> Vec<u8> {
        use npyz::WriterBuilder;
        let mut bytes = Vec::new();
        let n: u64 = shape.iter().product();
        let opts = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(shape);
        let opts = if fortran {
            opts.order(npyz::Order::Fortran)
        } else {
            opts
        };
        let mut w = opts
            .writer(std::io::Cursor::new(&mut bytes))
            .begin_nd()
            .unwrap();
        w.extend((0..n).map(|i| i as f32 * 0.5)).unwrap();
        w.finish().unwrap();
        bytes
    };
    let img = image::RgbImage::from_fn(24, 12, |x, y| image::Rgb([x as u8 * 9, y as u8 * 20, 77]));
    let encode = |f: image::ImageFormat| {
        let mut c = std::io::Cursor::new(Vec::new());
        img.write_to(&mut c, f).unwrap();
        c.into_inner()
    };
    let jpeg = encode(image::ImageFormat::Jpeg);
    // KITTI scans: exactly the 16 points drawn, more, and one with a NaN.
    let scan = |points: usize, nan_at: Option<usize>| -> Vec<u8> {
        (0..points * 4)
            .flat_map(|i| {
                let v = if Some(i) == nan_at {
                    f32::NAN
                } else {
                    i as f32 * 0.25
                };
                v.to_le_bytes()
            })
            .collect()
    };
    let seeds = vec![
        npy(false, &[3, 4, 8]),
        npy(true, &[2, 3, 4, 8]),
        npy(false, &[16, 3]),
        encode(image::ImageFormat::Png),
        // The truncated JPEG of tests/hostile.rs.
        jpeg[..jpeg.len() * 2 / 3].to_vec(),
        jpeg,
        scan(16, None),
        scan(40, None),
        scan(16, Some(5)),
    ];
    fuzz("input", &seeds, fuzzing::input);
}

#[test]
fn fuzz_database_loader() {
    use panoloc::format::database::Storage;
    use weights_tool::db::blob::{build_blob, DatabaseEntries};
    let (n, dim) = (6, 8);
    let entries = DatabaseEntries {
        dim,
        descriptors: (0..n * dim).map(|i| ((i * 7) % 11) as f32 - 5.0).collect(),
        place_ids: (0..n as u32).collect(),
        positions: (0..n).map(|i| [i as f32 * 10.0, 3.0]).collect(),
        headings: None,
    };
    let with_headings = DatabaseEntries {
        headings: Some((0..n).map(|i| i as f32 * 0.5).collect()),
        ..entries.clone()
    };
    let seeds: Vec<Vec<u8>> = [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine]
        .iter()
        .flat_map(|&s| {
            [&entries, &with_headings].map(|e| build_blob(e, s, 20.0).unwrap().bytes().to_vec())
        })
        .collect();
    fuzz("database", &seeds, fuzzing::database);
}
