//! The device API against structured mutations of real blobs and databases,
//! their checksums recomputed so that every mutation reaches the loader's
//! checks behind the CRC.
//!
//! Blobs (the golden checkpoints converted at 64 x 128 and 512 points): the
//! spherical image autoencoder in f32, f16, int8 and int8 with u8 input, the
//! plain ResNet image model in int8, the point autoencoder in f32 and int8.
//! Mutations: an op record copied over another, two records swapped, a
//! record word changed, a float constant set to Inf, NaN or an extreme, an
//! integer parameter, an int8 weight, a header field or a section-table
//! word changed. A mutated blob must load on every kernel variant or on
//! none, with the same result; a blob that loads is run on every variant
//! with two arena fills. Every run gives the same result on one variant
//! whatever the arena held, every descriptor is finite, and an int8 blob's
//! descriptors are the same bits on every variant.
//!
//! Databases (64 random unit descriptors of 256 values in each storage):
//! header, section-table, scale, code and value mutations; one that loads is
//! searched and followed by the sequence filter, whose answers must be
//! finite and in range.
//!
//! Each target runs for `PANOLOC_FUZZ_SECS` seconds (default 4; CI 30; set
//! 3600 to fuzz for an hour), `PANOLOC_FUZZ_SEED` varies the sequence. The
//! executions, blobs accepted and findings are printed; a finding is saved in
//! `target/fuzz-findings/` and fails the test.

use std::path::Path;
use std::time::{Duration, Instant};

use host_tests::blob_edit::{find_op, fix_crc, get, op_count, op_word, put, sections, Entry};
use host_tests::{golden, image_inputs, point_inputs};
use panoloc::format::database::Storage;
use panoloc::format::{
    field, DType, Precision, HEADER_BYTES, OP_RECORD_BYTES, SECTION_ENTRY_BYTES,
};
use panoloc::graph::{flag, opcode, word, NONE};
use panoloc::{Branch, Database, Error, Kernels, Localizer, LocalizerConfig, Model, Motion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use weights_tool::db::blob::{build_blob, DatabaseEntries};
use weights_tool::{convert, fuzzing, AlignedBytes, ConvertOptions, ImportOptions};

const OPTS: ImportOptions = host_tests::GOLDEN_OPTS;

/// The arena fills every accepted blob runs with.
const FILLS: [u8; 2] = [0x00, 0xA5];

/// Values that often sit on the edge of a check.
const INTERESTING: [u32; 12] = [
    0,
    1,
    2,
    3,
    0x7F,
    0x80,
    0xFF,
    0xFFFF,
    0x7FFF_FFFF,
    0x8000_0000,
    0xFFFF_FFFF,
    0x1000_0000,
];

/// Float constants to plant.
const EXTREMES: [f32; 10] = [
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::NAN,
    f32::MAX,
    -f32::MAX,
    1e30,
    -1e30,
    f32::MIN_POSITIVE,
    1e-42,
    0.0,
];

// ---------------------------------------------------------------------------
// Blobs, inputs and their layout
// ---------------------------------------------------------------------------

/// What a blob is given to embed.
#[derive(Clone)]
enum Input {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

/// A seed blob, its input and whether its descriptors must be the same bits
/// on every kernel variant (int8).
struct Seed {
    name: &'static str,
    blob: Vec<u8>,
    input: Input,
    int8: bool,
}

fn seeds() -> Vec<Seed> {
    let images = image_inputs(&golden("extra_images.npy")).unwrap();
    let points = point_inputs(&golden("extra_points.npy")).unwrap();
    let float = |name: &str, precision| {
        convert(&golden(name), &ConvertOptions::float(OPTS, precision))
            .unwrap()
            .0
    };
    let int8 = |name: &str, calib: &[Vec<f32>], u8_input| {
        convert(
            &golden(name),
            &ConvertOptions {
                u8_input,
                ..ConvertOptions::int8(OPTS, calib)
            },
        )
        .unwrap()
        .0
    };
    let rgb: Vec<u8> = (0..3 * 64 * 128).map(|i| (i * 37 % 251) as u8).collect();
    let sph = "image_ae_spherical.pth.tar";
    let image = Input::F32(images[30].clone());
    vec![
        Seed {
            name: "image ae spherical f32",
            blob: float(sph, Precision::F32),
            input: image.clone(),
            int8: false,
        },
        Seed {
            name: "image ae spherical f16",
            blob: float(sph, Precision::F16),
            input: image.clone(),
            int8: false,
        },
        Seed {
            name: "image ae spherical int8",
            blob: int8(sph, &images[..8], false),
            input: image.clone(),
            int8: true,
        },
        Seed {
            name: "image ae spherical int8 u8 input",
            blob: int8(sph, &images[..8], true),
            input: Input::U8(rgb),
            int8: true,
        },
        Seed {
            name: "image resnet int8",
            blob: int8("image_resnet.pth.tar", &images[..8], false),
            input: image,
            int8: true,
        },
        Seed {
            name: "points ae f32",
            blob: float("point_ae.ckpt", Precision::F32),
            input: Input::F32(points[30].clone()),
            int8: false,
        },
        Seed {
            name: "points ae int8",
            blob: int8("point_ae.ckpt", &points[..8], false),
            input: Input::F32(points[30].clone()),
            int8: true,
        },
    ]
}

// ---------------------------------------------------------------------------
// Running a blob everywhere
// ---------------------------------------------------------------------------

/// The result of one blob on every kernel variant: `Err(Error)` if it does
/// not load (on any), else per variant the results of each arena fill.
type Runs = Result<Vec<(Kernels, Vec<Result<Vec<u32>, Error>>)>, Error>;

fn embed(model: &Model<'_>, input: &Input, arena: &mut [u8], out: &mut [f32]) -> Result<(), Error> {
    match (input, model.header().branch) {
        (Input::U8(rgb), _) => model.embed_image_u8(rgb, arena, out),
        (Input::F32(x), Branch::Image) => model.embed_image(x, arena, out),
        (Input::F32(x), Branch::Points) => model.embed_points(x, arena, out),
    }
}

/// Loads `blob` on every kernel variant and runs what loads with every
/// arena fill; `Err(finding)` if the variants disagree on loading, a run
/// depends on the arena fill, a descriptor is not finite, or an int8 blob's
/// variants disagree.
fn check_everywhere(blob: &[u8], input: &Input, int8: bool) -> Result<Runs, String> {
    let aligned = AlignedBytes::new(blob);
    let loads: Vec<(Kernels, Result<Model<'_>, Error>)> = Kernels::supported()
        .map(|k| (k, Model::from_blob_with(aligned.bytes(), k)))
        .collect();
    let first = loads[0].1.as_ref().map(|_| ()).map_err(|e| *e);
    if let Some((k, other)) = loads
        .iter()
        .find(|(_, l)| l.as_ref().map(|_| ()).map_err(|e| *e) != first)
    {
        return Err(format!(
            "loads as {first:?} on {:?} but as {:?} on {:?}",
            loads[0].0.isa(),
            other.as_ref().map(|_| ()),
            k.isa()
        ));
    }
    if let Err(e) = first {
        return Ok(Err(e));
    }
    let mut runs = Vec::new();
    for (k, model) in &loads {
        let model = model.as_ref().unwrap();
        if model.arena_bytes() > 64 << 20 {
            return Ok(Err(Error::ArenaTooSmall));
        }
        let mut results = Vec::new();
        for fill in FILLS {
            let mut arena = vec![fill; model.arena_bytes()];
            let mut out = vec![0.0f32; model.descriptor_len()];
            let r = embed(model, input, &mut arena, &mut out);
            if r.is_ok() && !out.iter().all(|v| v.is_finite()) {
                return Err(format!("{:?}: Ok with a non-finite descriptor", k.isa()));
            }
            results.push(r.map(|()| out.iter().map(|v| v.to_bits()).collect()));
        }
        if results.iter().any(|r| *r != results[0]) {
            return Err(format!(
                "{:?}: the result depends on what the arena held",
                k.isa()
            ));
        }
        runs.push((*k, results));
    }
    if int8 {
        if let Some((k, _)) = runs.iter().find(|(_, r)| r[0] != runs[0].1[0]) {
            return Err(format!(
                "int8 results differ between {:?} and {:?}",
                runs[0].0.isa(),
                k.isa()
            ));
        }
    }
    Ok(Ok(runs))
}

/// Saves a finding under `target/fuzz-findings/` and returns its path.
fn save(target: &str, bytes: &[u8], n: usize) -> String {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/fuzz-findings");
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join(format!("{target}-{n}.bin"));
    let _ = std::fs::write(&path, bytes);
    path.display().to_string()
}

// ---------------------------------------------------------------------------
// The cases the loader must refuse (or run consistently)
// ---------------------------------------------------------------------------

/// Every record copied over the next one and every pair of neighbouring
/// records swapped, in every seed blob: refused at load, or runs that give
/// the same finite result on every variant and arena fill.
#[test]
fn copied_and_swapped_records_are_refused_or_consistent() {
    for seed in seeds() {
        let n = op_count(&seed.blob);
        let (mut refused, mut accepted) = (0, 0);
        for i in 0..n - 1 {
            let (a, b) = (op_word(&seed.blob, i, 0), op_word(&seed.blob, i + 1, 0));
            let rec_a = seed.blob[a..a + OP_RECORD_BYTES].to_vec();
            let rec_b = seed.blob[b..b + OP_RECORD_BYTES].to_vec();
            let mut copied = seed.blob.clone();
            copied[b..b + OP_RECORD_BYTES].copy_from_slice(&rec_a);
            let mut swapped = copied.clone();
            swapped[a..a + OP_RECORD_BYTES].copy_from_slice(&rec_b);
            for (what, mut m) in [("copied over the next", copied), ("swapped", swapped)] {
                fix_crc(&mut m, field::CRC);
                match check_everywhere(&m, &seed.input, seed.int8) {
                    Err(finding) => panic!("{}: op {i} {what}: {finding}", seed.name),
                    Ok(Err(_)) => refused += 1,
                    Ok(Ok(_)) => accepted += 1,
                }
            }
        }
        println!(
            "{}: {} ops, {refused} copies and swaps refused, {accepted} accepted and consistent",
            seed.name, n
        );
    }
}

/// The stem's padding changed (pad 3 -> 0: a smaller output feeds a pool
/// that reads the larger one), DENSE_I8's OUTPUT_F32 flag cleared, and
/// every float section's first constant set to Inf or NaN: refused.
#[test]
fn shape_type_and_non_finite_constants_are_refused() {
    let seeds = seeds();
    let resnet = seeds
        .iter()
        .find(|s| s.name == "image resnet int8")
        .unwrap();
    let conv = find_op(&resnet.blob, |r| r[0] == opcode::CONV_I8);
    let stem = op_word(&resnet.blob, conv, word::GEOMETRY);
    let geometry = get(&resnet.blob, stem);
    assert_eq!(geometry >> 16, 3, "the plain stem pads by 3");
    let mut m = resnet.blob.clone();
    put(&mut m, stem, geometry & 0xFFFF);
    fix_crc(&mut m, field::CRC);
    assert_eq!(
        check_everywhere(&m, &resnet.input, true),
        Ok(Err(Error::BadGraph))
    );
    for seed in &seeds {
        let b = &seed.blob;
        for i in 0..op_count(b) {
            let flags = op_word(b, i, word::FLAGS);
            if get(b, op_word(b, i, 0)) == opcode::DENSE_I8 && get(b, flags) & flag::OUTPUT_F32 != 0
            {
                let mut m = b.clone();
                put(&mut m, flags, get(b, flags) & !flag::OUTPUT_F32);
                fix_crc(&mut m, field::CRC);
                let got = check_everywhere(&m, &seed.input, seed.int8);
                assert!(
                    matches!(got, Ok(Err(Error::BadGraph))),
                    "{} op {i}: OUTPUT_F32 cleared: {got:?}",
                    seed.name
                );
            }
        }
        let mut planted = 0;
        for (index, section) in sections(b).iter().enumerate() {
            let (dtype, offset) = (DType::from_code(section.dtype), section.offset);
            let bits = match dtype {
                Some(DType::F32) => [f32::INFINITY.to_bits(), f32::NAN.to_bits()],
                Some(DType::F16) => [0x7C00, 0x7E00],
                _ => continue,
            };
            if section.elems == 0 {
                continue;
            }
            for v in bits {
                let mut m = b.clone();
                match dtype {
                    Some(DType::F16) => {
                        m[offset..offset + 2].copy_from_slice(&(v as u16).to_le_bytes())
                    }
                    _ => put(&mut m, offset, v),
                }
                fix_crc(&mut m, field::CRC);
                let got = check_everywhere(&m, &seed.input, seed.int8);
                assert_eq!(
                    got,
                    Ok(Err(Error::BadValue)),
                    "{} section {index}",
                    seed.name
                );
                planted += 1;
            }
        }
        assert!(planted > 0, "{}: no float section", seed.name);
    }
}

// ---------------------------------------------------------------------------
// Structured mutation
// ---------------------------------------------------------------------------

/// A new value for the word `old`: an interesting one, a small change, or
/// random bits.
fn new_word(rng: &mut ChaCha8Rng, old: u32) -> u32 {
    match rng.gen_range(0..4) {
        0 => INTERESTING[rng.gen_range(0..INTERESTING.len())],
        1 => old.wrapping_add([1, 2, 16, 64, u32::MAX, 0u32.wrapping_sub(16)][rng.gen_range(0..6)]),
        2 => old ^ (1 << rng.gen_range(0..32)),
        _ => rng.gen(),
    }
}

/// A random non-empty section of one of `dtypes` among `secs`: its dtype,
/// byte offset and element count.
fn pick_section(
    rng: &mut ChaCha8Rng,
    secs: &[Entry],
    dtypes: &[DType],
) -> Option<(DType, usize, usize)> {
    let found: Vec<_> = secs
        .iter()
        .filter_map(|s| {
            let dtype = DType::from_code(s.dtype).filter(|d| dtypes.contains(d))?;
            (s.elems > 0).then_some((dtype, s.offset, s.elems))
        })
        .collect();
    (!found.is_empty()).then(|| found[rng.gen_range(0..found.len())])
}

/// One structured mutation of `b`, a copy of a blob whose section table is
/// `secs` (read from the unmutated blob, so that a changed section table
/// does not move the next mutation), described.
fn mutate_blob(rng: &mut ChaCha8Rng, b: &mut [u8], secs: &[Entry]) -> String {
    let n = secs[0].elems;
    let op_word = |_: &[u8], i: usize, w: usize| secs[0].offset + i * OP_RECORD_BYTES + 4 * w;
    let record = |b: &[u8], i: usize| {
        let at = op_word(b, i, 0);
        b[at..at + OP_RECORD_BYTES].to_vec()
    };
    match rng.gen_range(0..8) {
        0 => {
            let (i, j) = (rng.gen_range(0..n), rng.gen_range(0..n));
            let r = record(b, i);
            let at = op_word(b, j, 0);
            b[at..at + OP_RECORD_BYTES].copy_from_slice(&r);
            format!("op {i} copied over op {j}")
        }
        1 => {
            let i = rng.gen_range(0..n);
            let j = if rng.gen_bool(0.5) {
                (i + 1).min(n - 1)
            } else {
                rng.gen_range(0..n)
            };
            let (ri, rj) = (record(b, i), record(b, j));
            let (ai, aj) = (op_word(b, i, 0), op_word(b, j, 0));
            b[ai..ai + OP_RECORD_BYTES].copy_from_slice(&rj);
            b[aj..aj + OP_RECORD_BYTES].copy_from_slice(&ri);
            format!("ops {i} and {j} swapped")
        }
        2 | 3 => {
            let (i, w) = (rng.gen_range(0..n), rng.gen_range(0..16));
            let at = op_word(b, i, w);
            let v = if rng.gen_bool(0.2) {
                NONE
            } else if rng.gen_bool(0.2) {
                get(b, op_word(b, rng.gen_range(0..n), w))
            } else {
                new_word(rng, get(b, at))
            };
            put(b, at, v);
            format!("op {i} word {w} = {v:#x}")
        }
        4 => {
            let Some((dtype, offset, elems)) = pick_section(rng, secs, &[DType::F32, DType::F16])
            else {
                return "no float section".into();
            };
            let e = rng.gen_range(0..elems);
            let v = EXTREMES[rng.gen_range(0..EXTREMES.len())];
            if dtype == DType::F16 {
                let h = half::f16::from_f32(v).to_bits();
                b[offset + 2 * e..offset + 2 * e + 2].copy_from_slice(&h.to_le_bytes());
            } else {
                put(b, offset + 4 * e, v.to_bits());
            }
            format!("float {e} at {offset} = {v}")
        }
        5 => {
            let Some((_, offset, elems)) = pick_section(rng, secs, &[DType::I32, DType::U32])
            else {
                return "no integer section".into();
            };
            // Parameter headers and the first channels most often.
            let e = if rng.gen_bool(0.5) {
                rng.gen_range(0..elems.min(12))
            } else {
                rng.gen_range(0..elems)
            };
            let v = new_word(rng, get(b, offset + 4 * e));
            put(b, offset + 4 * e, v);
            format!("word {e} at {offset} = {v:#x}")
        }
        6 => {
            let Some((_, offset, elems)) = pick_section(rng, secs, &[DType::I8]) else {
                return "no int8 section".into();
            };
            let e = rng.gen_range(0..elems);
            b[offset + e] = [0x80, 0x7F, 0, rng.gen()][rng.gen_range(0..4)];
            format!("int8 {e} at {offset}")
        }
        _ => {
            // A header field or a section-table word (the CRC excepted).
            let end = HEADER_BYTES + secs.len() * SECTION_ENTRY_BYTES;
            let at = loop {
                let at = 4 * rng.gen_range(0..end / 4);
                if at != field::CRC {
                    break at;
                }
            };
            let v = new_word(rng, get(b, at));
            put(b, at, v);
            format!("header word at {at} = {v:#x}")
        }
    }
}

#[test]
fn fuzz_blobs() {
    let seeds = seeds();
    let mut rng = ChaCha8Rng::seed_from_u64(fuzzing::seed(29));
    let (start, budget) = (Instant::now(), fuzzing::budget());
    let (mut execs, mut accepted) = (0usize, 0usize);
    let mut findings = Vec::new();
    while start.elapsed() < budget {
        let seed = &seeds[rng.gen_range(0..seeds.len())];
        let mut m = seed.blob.clone();
        let layout = sections(&m);
        let what: Vec<String> = (0..rng.gen_range(1..=3))
            .map(|_| mutate_blob(&mut rng, &mut m, &layout))
            .collect();
        fix_crc(&mut m, field::CRC);
        let t = Instant::now();
        match check_everywhere(&m, &seed.input, seed.int8) {
            Ok(Ok(_)) => accepted += 1,
            Ok(Err(_)) => {}
            Err(finding) => {
                let path = save("device-blob", &m, findings.len());
                findings.push(format!(
                    "{}: {}: {finding} ({path})",
                    seed.name,
                    what.join(", ")
                ));
            }
        }
        if t.elapsed() > Duration::from_secs(10) {
            let path = save("device-blob-slow", &m, findings.len());
            findings.push(format!(
                "{}: {} took {:?} ({path})",
                seed.name,
                what.join(", "),
                t.elapsed()
            ));
        }
        execs += 1;
    }
    println!(
        "device blobs: {execs} executions, {accepted} accepted and run on {} kernel variants x {} arena fills, {} findings",
        Kernels::supported().count(),
        FILLS.len(),
        findings.len()
    );
    assert!(findings.is_empty(), "{}", findings.join("\n"));
}

// ---------------------------------------------------------------------------
// Databases
// ---------------------------------------------------------------------------

/// 64 random unit descriptors of 256 values along a 64-place route.
fn database_seeds() -> Vec<(Storage, Vec<u8>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (n, dim) = (64, 256);
    let mut descriptors = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let v: Vec<f32> = (0..dim).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        descriptors.extend(v.iter().map(|x| x / norm));
    }
    let entries = DatabaseEntries {
        dim,
        descriptors,
        place_ids: (0..n as u32).collect(),
        positions: (0..n).map(|i| [2.0 * i as f32, 0.0]).collect(),
        headings: Some(vec![0.0; n]),
    };
    [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine]
        .into_iter()
        .map(|s| (s, build_blob(&entries, s, 15.0).unwrap().bytes().to_vec()))
        .collect()
}

/// Searches a database that loaded and runs the sequence filter on it;
/// `Err(finding)` if an answer is out of range or not finite.
fn check_database(bytes: &[u8], rng: &mut ChaCha8Rng) -> Result<bool, String> {
    let aligned = AlignedBytes::new(bytes);
    let Ok(db) = Database::from_blob(aligned.bytes()) else {
        return Ok(false);
    };
    let mut scratch = vec![0i8; db.scratch_bytes()];
    let query: Vec<f32> = (0..db.dim()).map(|_| rng.gen_range(-0.1f32..0.1)).collect();
    let best = db
        .top_k::<8>(&query, &mut scratch)
        .map_err(|e| format!("top_k: {e:?}"))?;
    let mut last = 0.0f32;
    for m in &best {
        if m.index >= db.len() || !m.distance.is_finite() || m.distance < last {
            return Err(format!("top_k answer {m:?} after distance {last}"));
        }
        if !(0.0..=1.0).contains(&m.confidence) {
            return Err(format!("confidence {}", m.confidence));
        }
        last = m.distance;
    }
    let mut out = vec![0.0f32; db.dim()];
    db.descriptor(db.len() - 1, &mut out)
        .map_err(|e| format!("{e:?}"))?;
    if !out.iter().all(|v| v.is_finite()) {
        return Err("a stored descriptor reads back non-finite".into());
    }
    let mut buffer = vec![0.0f32; Localizer::buffer_len(db.len())];
    // A map the filter cannot use (positions too far apart for f32
    // distances, say) is an error, as it should be.
    let Ok(mut filter) = Localizer::new(db, &mut buffer, LocalizerConfig::DEFAULT) else {
        return Ok(true);
    };
    for _ in 0..3 {
        let estimate = filter
            .step(&query, &mut scratch, Some(Motion::MaxTravel(4.0)))
            .map_err(|e| format!("step: {e:?}"))?;
        if estimate.index >= db.len() || !(0.0..=1.0).contains(&estimate.confidence) {
            return Err(format!("estimate {estimate:?}"));
        }
    }
    Ok(true)
}

#[test]
fn fuzz_databases() {
    use panoloc::format::database::{field as dbf, HEADER_BYTES as DB_HEADER};
    let seeds = database_seeds();
    let mut rng = ChaCha8Rng::seed_from_u64(fuzzing::seed(29));
    let (start, budget) = (Instant::now(), fuzzing::budget());
    let (mut execs, mut accepted) = (0usize, 0usize);
    let mut findings = Vec::new();
    while start.elapsed() < budget {
        let (storage, seed) = &seeds[rng.gen_range(0..seeds.len())];
        let mut m = seed.clone();
        let count = get(&m, dbf::SECTION_COUNT) as usize;
        for _ in 0..rng.gen_range(1..=3) {
            let section = rng.gen_range(0..count);
            let e = DB_HEADER + section * SECTION_ENTRY_BYTES;
            let (offset, elems) = (get(&m, e + 4) as usize, get(&m, e + 12) as usize);
            let size = DType::from_code(get(&m, e)).map_or(1, |d| d.size());
            match rng.gen_range(0..4) {
                // A header or section-table word.
                0 => {
                    let at = 4 * rng.gen_range(0..(DB_HEADER + count * SECTION_ENTRY_BYTES) / 4);
                    if at != dbf::CRC {
                        let v = new_word(&mut rng, get(&m, at));
                        put(&mut m, at, v);
                    }
                }
                // A stored value: a float extreme or an int8 code.
                _ if elems > 0 && offset + size * elems <= m.len() => {
                    let at = offset + size * rng.gen_range(0..elems);
                    match size {
                        4 => put(
                            &mut m,
                            at,
                            EXTREMES[rng.gen_range(0..EXTREMES.len())].to_bits(),
                        ),
                        2 => m[at..at + 2].copy_from_slice(&[0x00, 0x7C]),
                        _ => m[at] = [0x80, 0x7F, 0x81][rng.gen_range(0..3)],
                    }
                }
                _ => {}
            }
        }
        fix_crc(&mut m, dbf::CRC);
        match std::panic::catch_unwind(|| check_database(&m, &mut ChaCha8Rng::seed_from_u64(1))) {
            Ok(Ok(loaded)) => accepted += usize::from(loaded),
            Ok(Err(finding)) => {
                let path = save("device-database", &m, findings.len());
                findings.push(format!("{storage:?}: {finding} ({path})"));
            }
            Err(_) => {
                let path = save("device-database-panic", &m, findings.len());
                findings.push(format!("{storage:?}: panicked ({path})"));
            }
        }
        execs += 1;
    }
    println!(
        "device databases: {execs} executions, {accepted} accepted and searched, {} findings",
        findings.len()
    );
    assert!(findings.is_empty(), "{}", findings.join("\n"));
}
