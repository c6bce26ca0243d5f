//! End-to-end tests of the `weights-tool` binary (`convert`, `inspect`,
//! `embed`, `bench`) on the golden checkpoints and inputs of `host-tests/golden`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;
use tempfile::TempDir;

mod common;
use common::{golden, run};

/// Image input size of the golden image models.
const SIZE: &str = "64x128";
/// Point count of the golden point models.
const POINTS: &str = "512";

// ---------------------------------------------------------------------------
// helpers

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs the tool and panics with its output unless it succeeds.
fn run_ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(
        o.status.success(),
        "weights-tool {args:?} failed ({}):\nstdout:\n{}\nstderr:\n{}",
        o.status,
        stdout(&o),
        stderr(&o)
    );
    o
}

/// Runs the tool, expects a non-zero exit and returns its stderr.
fn run_err(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        !o.status.success(),
        "weights-tool {args:?} unexpectedly succeeded:\nstdout:\n{}\nstderr:\n{}",
        stdout(&o),
        stderr(&o)
    );
    assert_ne!(o.status.code(), Some(0));
    stderr(&o)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

/// The conversion options of a golden checkpoint (image size or point count).
fn size_args(checkpoint: &str) -> [&'static str; 2] {
    if checkpoint.starts_with("point") {
        ["--points", POINTS]
    } else {
        ["--input-size", SIZE]
    }
}

/// Converts a golden checkpoint into `dir/out` with extra arguments and
/// returns the blob path and the tool's output.
fn convert_in(dir: &Path, checkpoint: &str, out: &str, extra: &[&str]) -> (PathBuf, Output) {
    let blob = dir.join(out);
    let ck = golden(checkpoint);
    let mut args = vec!["convert", s(&ck), "-o", s(&blob)];
    args.extend(size_args(checkpoint));
    args.extend(extra);
    let o = run_ok(&args);
    (blob, o)
}

/// Converts a golden checkpoint into `dir/out` with default options.
fn convert(dir: &Path, checkpoint: &str, out: &str) -> PathBuf {
    convert_in(dir, checkpoint, out, &[]).0
}

/// `inspect --json` of a blob.
fn inspect_json(blob: &Path) -> Value {
    let o = run_ok(&["inspect", "--json", s(blob)]);
    serde_json::from_slice(&o.stdout).expect("inspect --json prints JSON")
}

/// Reads an `.npy` file: shape and data.
fn read_npy<T: npyz::Deserialize>(path: &Path) -> (Vec<u64>, Vec<T>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec().unwrap())
}

/// Writes an f32 `.npy` file.
fn write_npy(path: &Path, shape: &[u64], data: &[f32]) {
    use npyz::WriterBuilder;
    assert_eq!(shape.iter().product::<u64>() as usize, data.len());
    let file = std::fs::File::create(path).unwrap();
    let mut w = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(shape)
        .writer(std::io::BufWriter::new(file))
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

/// Runs `embed` on `inputs` and returns the descriptors `[rows, cols]` and
/// the tool's output.
fn embed(dir: &Path, blob: &Path, inputs: &[&Path], extra: &[&str]) -> (Vec<Vec<f32>>, Output) {
    let out = dir.join(format!("desc_{}.npy", next_id()));
    let mut args = vec!["embed", s(blob)];
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend(["-o", s(&out)]);
    args.extend(extra);
    let o = run_ok(&args);
    let (shape, data) = read_npy::<f32>(&out);
    assert_eq!(shape, [inputs.len() as u64, 64], "descriptor array shape");
    (data.chunks(64).map(<[f32]>::to_vec).collect(), o)
}

/// A number unique within the test binary, for output file names.
fn next_id() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

/// Relative L2 distance `|a - b| / |b|`.
fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let d: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
        .sum();
    let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (d / n).sqrt()
}

/// Row `i` of an expected descriptor file `[12, 64]`.
fn expected_row(name: &str, i: usize) -> Vec<f32> {
    let (shape, data) = read_npy::<f32>(&golden(name));
    assert_eq!(shape, [12, 64]);
    data[i * 64..(i + 1) * 64].to_vec()
}

/// Image `i` of `images.npy` (u8 HWC 64x128) as an RGB image.
fn golden_image(i: usize) -> image::RgbImage {
    let (shape, data) = read_npy::<u8>(&golden("images.npy"));
    assert_eq!(shape, [12, 64, 128, 3]);
    let n = 64 * 128 * 3;
    image::RgbImage::from_raw(128, 64, data[i * n..(i + 1) * n].to_vec()).unwrap()
}

/// Writes the normalised tensors of `image_inputs.npy` as `dir/input{i}.npy` [3, 64, 128].
fn golden_image_tensors(dir: &Path) -> Vec<PathBuf> {
    let (shape, data) = read_npy::<f32>(&golden("image_inputs.npy"));
    assert_eq!(shape, [2, 3, 64, 128]);
    data.chunks(3 * 64 * 128)
        .enumerate()
        .map(|(i, t)| {
            let p = dir.join(format!("input{i}.npy"));
            write_npy(&p, &[3, 64, 128], t);
            p
        })
        .collect()
}

/// Writes clouds `0..count` of `points.npy` as `dir/cloud{i}.npy` [512, 3].
fn golden_clouds(dir: &Path, count: usize) -> Vec<PathBuf> {
    let (shape, data) = read_npy::<f32>(&golden("points.npy"));
    assert_eq!(shape, [12, 512, 3]);
    data.chunks(512 * 3)
        .take(count)
        .enumerate()
        .map(|(i, c)| {
            let p = dir.join(format!("cloud{i}.npy"));
            write_npy(&p, &[512, 3], c);
            p
        })
        .collect()
}

/// The `NAME = VALUE;` pairs of the `pub const` lines of generated Rust source,
/// checking each line's shape (`pub const NAME: TYPE = VALUE;`).
fn parse_consts(src: &str) -> BTreeMap<String, (String, String)> {
    let mut consts = BTreeMap::new();
    for line in src.lines() {
        let line = line.trim();
        if line.is_empty() || line.starts_with("//") || line == "#[allow(dead_code)]" {
            continue;
        }
        let rest = line
            .strip_prefix("pub const ")
            .unwrap_or_else(|| panic!("unexpected line in generated source: {line:?}"));
        let rest = rest
            .strip_suffix(';')
            .unwrap_or_else(|| panic!("missing `;`: {line:?}"));
        let (name, rest) = rest.split_once(": ").expect("`NAME: TYPE`");
        let (ty, value) = rest.split_once(" = ").expect("`TYPE = VALUE`");
        assert!(
            name.chars()
                .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_'),
            "constant name {name:?}"
        );
        assert!(consts
            .insert(name.to_string(), (ty.to_string(), value.to_string()))
            .is_none());
    }
    consts
}

/// Parses `[a, b, c]` into numbers.
fn parse_array(v: &str) -> Vec<usize> {
    v.strip_prefix('[')
        .and_then(|v| v.strip_suffix(']'))
        .expect("array literal")
        .split(',')
        .map(|x| x.trim().parse().expect("usize literal"))
        .collect()
}

fn json_usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_u64().expect("integer") as usize)
        .collect()
}

fn ops(report: &Value) -> Vec<String> {
    report["ops"]
        .as_array()
        .expect("ops array")
        .iter()
        .map(|o| o["op"].as_str().expect("op name").to_string())
        .collect()
}

/// A safetensors state dict: name -> (dtype, shape, raw little-endian bytes).
type Tensors = BTreeMap<String, (String, Vec<u64>, Vec<u8>)>;

/// Reads a safetensors file by hand (header length, JSON header, data).
fn read_safetensors(path: &Path) -> Tensors {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: BTreeMap<String, Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .into_iter()
        .filter(|(name, _)| name != "__metadata__")
        .map(|(name, t)| {
            let offsets = json_usizes(&t["data_offsets"]);
            let shape = json_usizes(&t["shape"]).iter().map(|&d| d as u64).collect();
            let dtype = t["dtype"].as_str().unwrap().to_string();
            (name, (dtype, shape, data[offsets[0]..offsets[1]].to_vec()))
        })
        .collect()
}

/// Writes a safetensors file by hand.
fn write_safetensors(path: &Path, tensors: &Tensors) {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, (dtype, shape, raw)) in tensors {
        header.insert(
            name.clone(),
            serde_json::json!({
                "dtype": dtype,
                "shape": shape,
                "data_offsets": [data.len(), data.len() + raw.len()],
            }),
        );
        data.extend_from_slice(raw);
    }
    let header = serde_json::to_vec(&Value::Object(header)).unwrap();
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header);
    bytes.extend(data);
    std::fs::write(path, bytes).unwrap();
}

/// Writes a u8 `.npy` file.
fn write_npy_u8(path: &Path, shape: &[u64], data: &[u8]) {
    use npyz::WriterBuilder;
    let file = std::fs::File::create(path).unwrap();
    let mut w = npyz::WriteOptions::<u8>::new()
        .default_dtype()
        .shape(shape)
        .writer(std::io::BufWriter::new(file))
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

/// Writes `n` KITTI records (x, y, z, intensity) to `path`.
fn write_kitti(path: &Path, n: usize) {
    let bytes: Vec<u8> = (0..n)
        .flat_map(|i| {
            let t = i as f32 * 0.37;
            [t.cos() * 10.0, t.sin() * 10.0, (t * 0.1).sin(), 0.5]
        })
        .flat_map(f32::to_le_bytes)
        .collect();
    std::fs::write(path, bytes).unwrap();
}

// ---------------------------------------------------------------------------
// 1. convert

/// `convert` of an image and a point checkpoint writes a blob and prints a
/// summary naming the variant, flash and arena bytes; `--emit-rs` writes Rust
/// constants consistent with `inspect --json` (ARENA_BYTES is what
/// `Model::arena_bytes` asks for: the plan's arena plus 63 alignment bytes).
#[test]
fn convert_prints_summary_and_emits_rust_constants() {
    let dir = TempDir::new().unwrap();
    for (checkpoint, variant, input_shape) in [
        (
            "image_ae_spherical.pth.tar",
            "AE-Spherical",
            vec![3, 64, 128],
        ),
        ("point_ae.ckpt", "AE-PointNetVLAD", vec![512, 3]),
    ] {
        let rs = dir.path().join(format!("{checkpoint}.rs"));
        let (blob, o) = convert_in(
            dir.path(),
            checkpoint,
            &format!("{checkpoint}.blob"),
            &["--emit-rs", s(&rs)],
        );
        let blob_len = std::fs::metadata(&blob).unwrap().len() as usize;
        let report = inspect_json(&blob);
        let arena = report["arena_bytes"].as_u64().unwrap() as usize;

        let summary = stdout(&o);
        assert_eq!(summary.lines().count(), 1, "one summary line: {summary}");
        assert!(summary.contains(variant), "{summary}");
        assert!(summary.contains(s(&blob)), "{summary}");
        assert!(
            summary.contains(&format!("{blob_len} bytes flash")),
            "{summary}"
        );
        assert!(
            summary.contains(&format!("{arena} bytes arena")),
            "{summary}"
        );
        assert!(stderr(&o).is_empty(), "no warnings: {}", stderr(&o));

        let src = std::fs::read_to_string(&rs).unwrap();
        assert!(src.contains(&format!(
            "pub const ARENA_BYTES: usize = {};",
            arena + panoloc::aligned::ALIGN - 1
        )));
        let consts = parse_consts(&src);
        let get = |name: &str| {
            consts
                .get(name)
                .unwrap_or_else(|| panic!("no {name}: {src}"))
        };
        assert_eq!(get("ARENA_BYTES").0, "usize");
        assert_eq!(
            get("ARENA_BYTES").1,
            (arena + panoloc::aligned::ALIGN - 1).to_string()
        );
        assert_eq!(
            get("INPUT_SHAPE").0,
            format!("[usize; {}]", input_shape.len())
        );
        assert_eq!(parse_array(&get("INPUT_SHAPE").1), input_shape);
        assert_eq!(json_usizes(&report["input_shape"]), input_shape);
        assert_eq!(
            get("INPUT_LEN").1,
            input_shape.iter().product::<usize>().to_string()
        );
        assert_eq!(get("U8_INPUT").1, "false");
        assert_eq!(report["u8_input"], false);
        assert_eq!(
            report["input_len"].as_u64().unwrap().to_string(),
            get("INPUT_LEN").1
        );
        assert_eq!(get("DESCRIPTOR_LEN").1, "64");
        assert_eq!(report["descriptor_len"], 64);
        assert_eq!(get("BLOB_BYTES").1, blob_len.to_string());
    }
}

// ---------------------------------------------------------------------------
// 2. inspect

/// `inspect` prints a header, one table row per op and the flash/arena lines,
/// matching the JSON report.
#[test]
fn inspect_table_has_one_row_per_op() {
    let dir = TempDir::new().unwrap();
    let blob = convert(dir.path(), "image_ae_spherical.pth.tar", "s.blob");
    let report = inspect_json(&blob);
    let table = stdout(&run_ok(&["inspect", s(&blob)]));
    let lines: Vec<&str> = table.lines().collect();
    assert!(
        lines[0].starts_with("image branch, AE-Spherical, f32 weights"),
        "{table}"
    );
    assert!(
        lines[1].contains("input [3, 64, 128] (24576 f32), descriptor 64"),
        "{table}"
    );
    let header = lines
        .iter()
        .position(|l| l.contains("op") && l.contains("MACs"))
        .expect("column header");
    let ops = ops(&report);
    let rows: Vec<&str> = lines[header + 1..]
        .iter()
        .take_while(|l| !l.trim().is_empty())
        .copied()
        .collect();
    assert_eq!(rows.len(), ops.len(), "{table}");
    for (i, (row, op)) in rows.iter().zip(&ops).enumerate() {
        let mut cells = row.split_whitespace();
        assert_eq!(cells.next(), Some(i.to_string().as_str()), "{row}");
        assert!(row.contains(op.as_str()), "{row} lacks {op}");
        let o = &report["ops"][i];
        let params = o["params"].as_u64().unwrap().to_string();
        let macs = o["macs"].as_u64().unwrap().to_string();
        let tail: Vec<&str> = row.split_whitespace().rev().take(2).collect();
        assert_eq!(tail, [macs.as_str(), params.as_str()], "{row}");
    }
    let flash = format!(
        "flash bytes: weights {}, tables {}, total {}",
        report["weight_bytes"], report["table_bytes"], report["flash_bytes"]
    );
    assert!(table.contains(&flash), "{table}");
    assert!(
        table.contains(&format!("arena bytes {}", report["arena_bytes"])),
        "{table}"
    );
    assert!(table.contains(&format!("total MACs {}", report["macs"])));
}

/// `inspect --json` has every field with consistent values for each golden
/// checkpoint: flash bytes are the file size, spherical blobs carry tables,
/// plain ones none, and f16 blobs are smaller than f32 ones.
#[test]
fn inspect_json_reports_every_field() {
    let dir = TempDir::new().unwrap();
    for (checkpoint, branch, variant, spherical) in [
        ("image_resnet.pth.tar", "image", "ResNet baseline", false),
        ("image_scnn.pth.tar", "image", "SCNN (spherical)", true),
        ("image_ae_resnet.pth.tar", "image", "AE-ResNet", false),
        ("image_ae_spherical.pth.tar", "image", "AE-Spherical", true),
        ("point_plain.ckpt", "points", "PointNetVLAD", false),
        ("point_ae.ckpt", "points", "AE-PointNetVLAD", false),
    ] {
        let mut sizes = Vec::new();
        for precision in ["f32", "f16"] {
            let (blob, _) = convert_in(
                dir.path(),
                checkpoint,
                &format!("{checkpoint}.{precision}"),
                &["--precision", precision],
            );
            let r = inspect_json(&blob);
            let file_len = std::fs::metadata(&blob).unwrap().len();
            assert_eq!(r["branch"], branch, "{checkpoint}");
            assert_eq!(r["variant"], variant, "{checkpoint}");
            assert_eq!(r["precision"], precision, "{checkpoint}");
            let shape = json_usizes(&r["input_shape"]);
            if branch == "image" {
                assert_eq!(shape, [3, 64, 128]);
            } else {
                assert_eq!(shape, [512, 3]);
            }
            assert_eq!(r["descriptor_len"], 64);
            let list = r["ops"].as_array().unwrap();
            assert!(!list.is_empty());
            for op in list {
                assert!(op["op"].is_string(), "{op}");
                assert!(op["input"].is_array() && op["output"].is_array(), "{op}");
                assert!(op["params"].is_u64() && op["macs"].is_u64(), "{op}");
            }
            let has_se = ops(&r).iter().any(|o| o == "squeeze_excite");
            assert_eq!(has_se, variant.starts_with("AE-"), "{checkpoint}");
            assert_eq!(r["flash_bytes"].as_u64(), Some(file_len), "{checkpoint}");
            let weights = r["weight_bytes"].as_u64().unwrap();
            let tables = r["table_bytes"].as_u64().unwrap();
            assert!(weights > 0 && weights + tables <= file_len, "{checkpoint}");
            assert_eq!(tables > 0, spherical, "{checkpoint}: table_bytes {tables}");
            assert!(r["arena_bytes"].as_u64().unwrap() > 0);
            sizes.push(file_len);
        }
        assert!(sizes[1] < sizes[0], "{checkpoint}: f16 {sizes:?}");
    }
}

// ---------------------------------------------------------------------------
// 3. embed

/// `embed` of an image blob on normalised `.npy` tensors [3, 64, 128] writes
/// `[2, 64]` descriptors matching the reference rows 0 and 1.
#[test]
fn embed_image_npy_matches_reference() {
    let dir = TempDir::new().unwrap();
    let inputs = golden_image_tensors(dir.path());
    let inputs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    for (checkpoint, expected) in [
        ("image_resnet.pth.tar", "expected_image_resnet.npy"),
        ("image_scnn.pth.tar", "expected_image_scnn.npy"),
        ("image_ae_resnet.pth.tar", "expected_image_ae_resnet.npy"),
        (
            "image_ae_spherical.pth.tar",
            "expected_image_ae_spherical.npy",
        ),
    ] {
        let blob = convert(dir.path(), checkpoint, &format!("{checkpoint}.blob"));
        let (desc, o) = embed(dir.path(), &blob, &inputs, &[]);
        assert!(
            stdout(&o).contains("wrote 2 descriptors of 64 floats"),
            "{}",
            stdout(&o)
        );
        for (i, d) in desc.iter().enumerate() {
            let err = rel_l2(d, &expected_row(expected, i));
            assert!(err < 1e-4, "{checkpoint} image {i}: relative L2 {err:e}");
        }
    }
}

/// PNG inputs are normalised exactly as the reference (same descriptors as the
/// `.npy` tensors); JPEG inputs run; other sizes are resized with a note.
#[test]
fn embed_image_files() {
    let dir = TempDir::new().unwrap();
    let blob = convert(dir.path(), "image_ae_spherical.pth.tar", "s.blob");
    let tensors = golden_image_tensors(dir.path());
    let tensors: Vec<&Path> = tensors.iter().map(PathBuf::as_path).collect();
    let (from_npy, _) = embed(dir.path(), &blob, &tensors, &[]);

    let pngs: Vec<PathBuf> = (0..2)
        .map(|i| {
            let p = dir.path().join(format!("image{i}.png"));
            golden_image(i).save(&p).unwrap();
            p
        })
        .collect();
    let pngs: Vec<&Path> = pngs.iter().map(PathBuf::as_path).collect();
    let (from_png, o) = embed(dir.path(), &blob, &pngs, &[]);
    assert_eq!(from_png, from_npy, "PNG and .npy preprocessing differ");
    assert!(!stderr(&o).contains("resizing"), "{}", stderr(&o));

    let jpg = dir.path().join("image0.jpg");
    let file = std::io::BufWriter::new(std::fs::File::create(&jpg).unwrap());
    golden_image(0)
        .write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(file, 95))
        .unwrap();
    let (from_jpg, o) = embed(dir.path(), &blob, &[&jpg], &[]);
    assert!(!stderr(&o).contains("resizing"), "{}", stderr(&o));
    assert!(from_jpg[0].iter().all(|v| v.is_finite()));
    // Lossy, but still closer to its own picture than to the other one.
    let own = rel_l2(&from_jpg[0], &from_npy[0]);
    let other = rel_l2(&from_jpg[0], &from_npy[1]);
    println!("JPEG q95: relative L2 {own} to its PNG, {other} to the other image");
    assert!(own < other, "JPEG descriptor: {own} vs {other}");

    let big = dir.path().join("big.png");
    image::imageops::resize(
        &golden_image(0),
        256,
        128,
        image::imageops::FilterType::Nearest,
    )
    .save(&big)
    .unwrap();
    let (from_big, o) = embed(dir.path(), &blob, &[&big], &[]);
    let note = stderr(&o);
    assert!(
        note.contains("resizing") && note.contains("256x128") && note.contains("128x64"),
        "{note}"
    );
    assert!(from_big[0].iter().all(|v| v.is_finite()));
    assert!(from_big[0].iter().any(|&v| v != 0.0));
}

/// `embed` of a point blob on `.npy` clouds [512, 3] matches the reference.
#[test]
fn embed_points_npy_matches_reference() {
    let dir = TempDir::new().unwrap();
    let clouds = golden_clouds(dir.path(), 3);
    let clouds: Vec<&Path> = clouds.iter().map(PathBuf::as_path).collect();
    for (checkpoint, expected) in [
        ("point_plain.ckpt", "expected_point_plain.npy"),
        ("point_ae.ckpt", "expected_point_ae.npy"),
    ] {
        let blob = convert(dir.path(), checkpoint, &format!("{checkpoint}.blob"));
        let (desc, o) = embed(dir.path(), &blob, &clouds, &[]);
        assert!(
            !stderr(&o).contains("seed"),
            ".npy clouds are not subsampled"
        );
        for (i, d) in desc.iter().enumerate() {
            let err = rel_l2(d, &expected_row(expected, i));
            assert!(err < 1e-4, "{checkpoint} cloud {i}: relative L2 {err:e}");
        }
    }
}

/// A KITTI scan larger than the model's point count is subsampled with the
/// printed seed: the same seed repeats, another seed differs; a scan with too
/// few points fails clearly.
#[test]
fn embed_kitti_scan_seeded_subset() {
    let dir = TempDir::new().unwrap();
    let blob = convert(dir.path(), "point_plain.ckpt", "p.blob");
    let scan = golden("points.bin");
    let (default_seed, o) = embed(dir.path(), &blob, &[&scan], &[]);
    let note = stderr(&o);
    assert!(
        note.contains("random subset of 512 of 1000 points, seed 0"),
        "{note}"
    );
    let (a, o) = embed(dir.path(), &blob, &[&scan], &["--seed", "7"]);
    assert!(stderr(&o).contains("seed 7"), "{}", stderr(&o));
    let (b, _) = embed(dir.path(), &blob, &[&scan], &["--seed", "7"]);
    let (c, _) = embed(dir.path(), &blob, &[&scan], &["--seed", "8"]);
    assert_eq!(a, b, "same seed, same subset");
    assert_ne!(a, c, "different seeds, different subsets");
    assert_ne!(a, default_seed);
    assert!(a[0].iter().all(|v| v.is_finite()));

    let small = dir.path().join("small.bin");
    write_kitti(&small, 100);
    let out = dir.path().join("small.npy");
    let err = run_err(&["embed", s(&blob), s(&small), "-o", s(&out)]);
    assert!(
        err.contains("small.bin") && err.contains("100 points") && err.contains("512"),
        "{err}"
    );
    assert!(!out.exists());

    let ragged = dir.path().join("ragged.bin");
    std::fs::write(&ragged, vec![0u8; 16 * 600 + 5]).unwrap();
    let err = run_err(&["embed", s(&blob), s(&ragged), "-o", s(&out)]);
    assert!(err.contains("not a KITTI scan"), "{err}");
    assert!(!out.exists());
}

/// Inputs of the wrong shape fail with a message naming the expected shape.
#[test]
fn embed_rejects_wrong_shapes() {
    let dir = TempDir::new().unwrap();
    let out = dir.path().join("out.npy");

    let image_blob = convert(dir.path(), "image_scnn.pth.tar", "i.blob");
    let small = dir.path().join("small.npy");
    write_npy(&small, &[3, 32, 64], &vec![0.0; 3 * 32 * 64]);
    let err = run_err(&["embed", s(&image_blob), s(&small), "-o", s(&out)]);
    assert!(
        err.contains("small.npy") && err.contains("[3, 64, 128]") && err.contains("[3, 32, 64]"),
        "{err}"
    );
    assert!(!out.exists());

    let hwc = dir.path().join("hwc.npy");
    write_npy(&hwc, &[64, 128, 3], &vec![0.0; 3 * 64 * 128]);
    let err = run_err(&["embed", s(&image_blob), s(&hwc), "-o", s(&out)]);
    assert!(err.contains("[3, 64, 128]"), "{err}");

    // u8 RGB batches are accepted (see tests/hostile.rs), of the blob's size only.
    let u8_small = dir.path().join("u8_small.npy");
    write_npy_u8(&u8_small, &[2, 32, 64, 3], &vec![7; 2 * 32 * 64 * 3]);
    let err = run_err(&["embed", s(&image_blob), s(&u8_small), "-o", s(&out)]);
    assert!(
        err.contains("u8_small.npy") && err.contains("u8") && err.contains("[2, 32, 64, 3]"),
        "{err}"
    );

    let point_blob = convert(dir.path(), "point_plain.ckpt", "p.blob");
    let few = dir.path().join("few.npy");
    write_npy(&few, &[100, 3], &vec![0.5; 300]);
    let err = run_err(&["embed", s(&point_blob), s(&few), "-o", s(&out)]);
    assert!(
        err.contains("few.npy") && err.contains("[512, 3]") && err.contains("[100, 3]"),
        "{err}"
    );
    assert!(!out.exists());

    // An image tensor given to a point blob.
    let err = run_err(&["embed", s(&point_blob), s(&small), "-o", s(&out)]);
    assert!(err.contains("[512, 3]"), "{err}");
    assert!(!out.exists());
}

// ---------------------------------------------------------------------------
// 4. convert errors

/// A checkpoint missing a tensor or with a mis-shaped one fails naming the
/// tensor (and the expected and found shapes) and writes no blob; so does a
/// file that is no checkpoint.
#[test]
fn convert_rejects_broken_checkpoints() {
    let dir = TempDir::new().unwrap();
    let tensors = read_safetensors(&golden("image_scnn.safetensors"));
    assert!(tensors.contains_key("pool.centroids"));

    // The hand-written copy converts like the original.
    let copy = dir.path().join("copy.safetensors");
    write_safetensors(&copy, &tensors);
    let out = dir.path().join("copy.blob");
    run_ok(&["convert", s(&copy), "-o", s(&out), "--input-size", SIZE]);
    let reference = convert(dir.path(), "image_scnn.safetensors", "reference.blob");
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(&reference).unwrap()
    );

    let convert_err = |checkpoint: &Path| {
        let out = dir.path().join("broken.blob");
        let err = run_err(&[
            "convert",
            s(checkpoint),
            "-o",
            s(&out),
            "--input-size",
            SIZE,
        ]);
        assert!(!out.exists(), "a blob was written despite: {err}");
        assert!(err.starts_with("error: "), "{err}");
        err
    };

    let mut missing = tensors.clone();
    missing.remove("pool.centroids");
    let path = dir.path().join("missing.safetensors");
    write_safetensors(&path, &missing);
    let err = convert_err(&path);
    assert!(err.contains("missing tensor `pool.centroids`"), "{err}");

    let mut misshaped = tensors.clone();
    let name = "encoder.layer1.0.conv1.weight";
    let (_, shape, raw) = misshaped.get_mut(name).unwrap();
    assert_eq!(shape, &[8, 8, 3, 3]);
    *shape = vec![8, 8, 3, 2];
    raw.truncate(8 * 8 * 3 * 2 * 4);
    let path = dir.path().join("misshaped.safetensors");
    write_safetensors(&path, &misshaped);
    let err = convert_err(&path);
    assert!(
        err.contains(&format!("`{name}`"))
            && err.contains("expected shape [8, 8, 3, 3]")
            && err.contains("found [8, 8, 3, 2]"),
        "{err}"
    );

    let mut centroids = tensors.clone();
    let (_, shape, raw) = centroids.get_mut("pool.centroids").unwrap();
    assert_eq!(shape, &[16, 64]);
    *shape = vec![16, 32];
    raw.truncate(16 * 32 * 4);
    let path = dir.path().join("centroids.safetensors");
    write_safetensors(&path, &centroids);
    let err = convert_err(&path);
    assert!(
        err.contains("`pool.centroids`")
            && err.contains("expected shape [16, 64]")
            && err.contains("found [16, 32]"),
        "{err}"
    );

    let noise = dir.path().join("noise.pth.tar");
    let bytes: Vec<u8> = (0u32..4096)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    std::fs::write(&noise, bytes).unwrap();
    let err = convert_err(&noise);
    assert!(
        err.contains("noise.pth.tar") && err.contains("unrecognised checkpoint format"),
        "{err}"
    );

    let missing_file = dir.path().join("does-not-exist.pth");
    let err = convert_err(&missing_file);
    assert!(err.contains("does-not-exist.pth"), "{err}");
}

/// `--no-attention` on an attention checkpoint warns and leaves out the
/// squeeze-excite op (the blob is no AE-* variant); on a checkpoint without
/// attention it is silent and changes nothing.
#[test]
fn convert_no_attention() {
    let dir = TempDir::new().unwrap();
    for (checkpoint, plain_variant) in [
        ("image_ae_spherical.pth.tar", "SCNN (spherical)"),
        ("image_ae_resnet.pth.tar", "ResNet baseline"),
        ("point_ae.ckpt", "PointNetVLAD"),
    ] {
        let (blob, o) = convert_in(
            dir.path(),
            checkpoint,
            &format!("{checkpoint}.blob"),
            &["--no-attention"],
        );
        let warning = stderr(&o);
        assert!(
            warning.starts_with("warning: --no-attention"),
            "{checkpoint}: {warning}"
        );
        let r = inspect_json(&blob);
        assert!(
            !ops(&r).iter().any(|o| o == "squeeze_excite"),
            "{checkpoint}"
        );
        assert_eq!(r["variant"], plain_variant, "{checkpoint}");
        assert!(!r["variant"].as_str().unwrap().starts_with("AE-"));
    }

    for checkpoint in ["image_scnn.pth.tar", "point_plain.ckpt"] {
        let (with_flag, o) = convert_in(
            dir.path(),
            checkpoint,
            &format!("{checkpoint}.no-attention"),
            &["--no-attention"],
        );
        assert!(stderr(&o).is_empty(), "{checkpoint}: {}", stderr(&o));
        let without = convert(dir.path(), checkpoint, &format!("{checkpoint}.blob"));
        assert_eq!(
            std::fs::read(&with_flag).unwrap(),
            std::fs::read(&without).unwrap(),
            "{checkpoint}"
        );
    }
}

/// The summary line of `convert --no-attention` names the variant of the blob
/// written (no AE-*), not the checkpoint's.
#[test]
fn convert_no_attention_summary_names_blob_variant() {
    let dir = TempDir::new().unwrap();
    let (blob, o) = convert_in(dir.path(), "point_ae.ckpt", "p.blob", &["--no-attention"]);
    let summary = stdout(&o);
    let variant = inspect_json(&blob)["variant"].as_str().unwrap().to_string();
    assert!(summary.contains(&format!(": {variant} -> ")), "{summary}");
}

// ---------------------------------------------------------------------------
// 5. determinism

/// Converting the same checkpoint twice, or the `.pth.tar` and `.safetensors`
/// of the same state dict, gives byte-identical blobs.
#[test]
fn conversions_are_deterministic() {
    let dir = TempDir::new().unwrap();
    for checkpoint in ["image_ae_spherical.pth.tar", "point_ae.ckpt"] {
        for precision in ["f32", "f16"] {
            let a = convert_in(
                dir.path(),
                checkpoint,
                "a.blob",
                &["--precision", precision],
            )
            .0;
            let b = convert_in(
                dir.path(),
                checkpoint,
                "b.blob",
                &["--precision", precision],
            )
            .0;
            assert_eq!(
                std::fs::read(a).unwrap(),
                std::fs::read(b).unwrap(),
                "{checkpoint} {precision}"
            );
        }
    }
    for precision in ["f32", "f16"] {
        let pth = convert_in(
            dir.path(),
            "image_scnn.pth.tar",
            "pth.blob",
            &["--precision", precision],
        )
        .0;
        let st = convert_in(
            dir.path(),
            "image_scnn.safetensors",
            "st.blob",
            &["--precision", precision],
        )
        .0;
        assert_eq!(
            std::fs::read(pth).unwrap(),
            std::fs::read(st).unwrap(),
            "{precision}"
        );
    }
}

/// `convert --precision int8` refuses to run without calibration inputs, and
/// with them writes a smaller int8 blob whose `inspect` shows per-layer scales;
/// `--u8-input` blobs embed PNG inputs; `verify` prints per-layer SQNR.
#[test]
fn int8_convert_inspect_embed_and_verify() {
    let dir = TempDir::new().unwrap();
    let ck = golden("image_ae_spherical.pth.tar");
    let blob = dir.path().join("q.blob");
    let err = run_err(&[
        "convert",
        s(&ck),
        "-o",
        s(&blob),
        "--input-size",
        SIZE,
        "--precision",
        "int8",
    ]);
    assert!(err.contains("--calib"), "{err}");
    assert!(!blob.exists());

    let pngs: Vec<PathBuf> = (0..4)
        .map(|i| {
            let p = dir.path().join(format!("img{i}.png"));
            golden_image(i).save(&p).unwrap();
            p
        })
        .collect();
    let mut args = vec![
        "convert",
        s(&ck),
        "-o",
        s(&blob),
        "--input-size",
        SIZE,
        "--precision",
        "int8",
        "--u8-input",
        "--calib",
    ];
    args.extend(pngs.iter().map(|p| s(p)));
    run_ok(&args);
    let report = inspect_json(&blob);
    assert_eq!(report["precision"], "int8");
    let scaled = report["ops"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["scale"].as_f64().is_some_and(|s| s > 0.0))
        .count();
    assert!(scaled >= 20, "only {scaled} ops report an int8 scale");
    let float = convert(dir.path(), "image_ae_spherical.pth.tar", "f.blob");
    assert!(std::fs::metadata(&blob).unwrap().len() * 3 < std::fs::metadata(&float).unwrap().len());

    let (q, _) = embed(dir.path(), &blob, &[&pngs[0], &pngs[1]], &[]);
    assert_eq!(q.len(), 2);
    assert!(q.iter().flatten().all(|v| v.is_finite()));

    let mut args = vec!["verify", s(&ck), "--input-size", SIZE, "--calib"];
    args.extend(pngs.iter().map(|p| s(p)));
    args.push("--inputs");
    args.extend(pngs.iter().map(|p| s(p)));
    let out = stdout(&run_ok(&args));
    assert!(
        out.contains("SQNR dB")
            && out.contains("encoder.layer4.1.conv2")
            && out.contains("descriptor: cosine mean"),
        "{out}"
    );
}

/// `bench --json` on an int8 u8-input image blob and a float point blob:
/// every field present, the sizes and MAC count those of `inspect`, the times
/// consistent (0 < min <= median, MAC/s = MACs / median); `--threads 2` runs
/// both threads' inferences; the text form and bad options.
#[test]
fn bench_reports_consistent_times_and_inspect_figures() {
    let dir = TempDir::new().unwrap();
    let pngs: Vec<PathBuf> = (0..2)
        .map(|i| {
            let p = dir.path().join(format!("img{i}.png"));
            golden_image(i).save(&p).unwrap();
            p
        })
        .collect();
    let mut extra = vec!["--precision", "int8", "--u8-input", "--calib"];
    extra.extend(pngs.iter().map(|p| s(p)));
    let (image8, _) = convert_in(dir.path(), "image_ae_spherical.pth.tar", "i8.blob", &extra);
    let points = convert(dir.path(), "point_ae.ckpt", "p.blob");

    for (blob, precision, u8_input) in [(&image8, "int8", true), (&points, "f32", false)] {
        for threads in ["1", "2"] {
            let o = run_ok(&[
                "bench",
                s(blob),
                "--iters",
                "2",
                "--threads",
                threads,
                "--json",
            ]);
            let b: Value = serde_json::from_slice(&o.stdout).expect("bench --json prints JSON");
            let i = inspect_json(blob);
            for key in [
                "branch",
                "variant",
                "precision",
                "input_shape",
                "u8_input",
                "macs",
            ] {
                assert_eq!(b[key], i[key], "{key} of {}", blob.display());
            }
            assert_eq!(b["arena_bytes"], i["arena_bytes"]);
            assert_eq!(b["flash_bytes"], i["flash_bytes"]);
            assert_eq!(
                b["flash_bytes"].as_u64(),
                Some(std::fs::metadata(blob).unwrap().len())
            );
            assert_eq!(b["precision"], precision);
            assert_eq!(b["u8_input"], u8_input);
            assert_eq!(b["synthetic_input"], true);
            assert_eq!(b["iters"], 2);
            assert_eq!(b["warmup"], 1);
            assert_eq!(b["threads"].to_string(), threads);
            let kernel = b["kernel"].as_str().unwrap();
            assert_eq!(
                kernel.contains("int8 gemm"),
                precision == "int8",
                "{kernel}"
            );
            let macs = b["macs"].as_u64().unwrap();
            assert!(macs > 1_000_000, "{macs}");
            let min = b["latency_min_s"].as_f64().unwrap();
            let median = b["latency_median_s"].as_f64().unwrap();
            assert!(
                min > 0.0 && min <= median && median < 60.0,
                "{min} {median}"
            );
            let rate = b["macs_per_s"].as_f64().unwrap();
            assert!((rate * median / macs as f64 - 1.0).abs() < 1e-9, "{rate}");
            // The timed runs of all threads take at least the shortest one each.
            let throughput = b["throughput_per_s"].as_f64().unwrap();
            let threads: f64 = threads.parse().unwrap();
            assert!(
                throughput > 0.0 && throughput <= threads / min,
                "{throughput}"
            );
            assert!(b.get("ops").is_none());
        }
    }

    let o = run_ok(&["bench", s(&points), "--iters", "2", "--ops", "--json"]);
    let b: Value = serde_json::from_slice(&o.stdout).unwrap();
    let i = inspect_json(&points);
    let (bench_ops, ops) = (b["ops"].as_array().unwrap(), i["ops"].as_array().unwrap());
    assert_eq!(bench_ops.len(), ops.len());
    for (b, i) in bench_ops.iter().zip(ops) {
        assert_eq!((&b["op"], &b["macs"]), (&i["op"], &i["macs"]));
        assert!(b["min_s"].as_f64().unwrap() >= 0.0);
    }

    let text = stdout(&run_ok(&["bench", s(&image8), "--iters", "2", "--ops"]));
    for needle in [
        "AE-Spherical",
        "int8",
        "u8 RGB",
        "synthetic",
        "median",
        "GMAC/s",
        "arena",
    ] {
        assert!(text.contains(needle), "{needle} missing from:\n{text}");
    }
    assert!(text.contains("conv_i8"), "{text}");

    let err = run_err(&["bench", s(&points), "--iters", "0"]);
    assert!(err.contains("--iters"), "{err}");
    let err = run_err(&["bench", s(&points), "--threads", "0"]);
    assert!(err.contains("--threads"), "{err}");
    let err = run_err(&["bench", s(&golden("points.npy"))]);
    assert!(err.contains("not a panoloc blob"), "{err}");
    let err = run_err(&["bench", s(&points), "--max-macs", "1000"]);
    assert!(err.contains("--max-macs"), "{err}");

    // A forced kernel variant is the one reported; every machine has the
    // portable one, and an unknown name is refused with the list.
    let o = run_ok(&[
        "bench",
        s(&image8),
        "--iters",
        "1",
        "--isa",
        "portable",
        "--json",
    ]);
    let b: Value = serde_json::from_slice(&o.stdout).unwrap();
    let kernel = b["kernel"].as_str().unwrap();
    assert!(kernel.starts_with("portable (int8 gemm "), "{kernel}");
    let err = run_err(&["bench", s(&points), "--isa", "mmx"]);
    assert!(err.contains("avx512-vnni"), "{err}");
    // Every variant runs where the CPU has it and is refused with
    // `Error::UnsupportedIsa` where it lacks it (the x86 ones on AArch64).
    for isa in panoloc::Isa::ALL {
        let args = ["bench", s(&points), "--iters", "1", "--isa", isa.name()];
        if isa.is_supported() {
            run_ok(&args);
        } else {
            let err = run_err(&args);
            let want = panoloc::Error::UnsupportedIsa.as_str();
            assert!(err.contains(want), "{}: {err}", isa.name());
        }
    }
}
