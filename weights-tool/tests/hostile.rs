//! The `weights-tool` binary on hostile or careless inputs: each case once
//! gave a crash, a huge allocation or a plausible wrong result with exit
//! code 0 (issue 10). Every fixture is generated here, in a temporary folder.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;
use tempfile::TempDir;

mod common;
use common::{golden, run};

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn run_ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(
        o.status.success(),
        "weights-tool {args:?} failed ({}):\n{}\n{}",
        o.status,
        text(&o.stdout),
        text(&o.stderr)
    );
    o
}

/// Expects exit code 1 (an error, not a panic or a signal); returns stderr.
fn run_err(args: &[&str]) -> String {
    let o = run(args);
    assert_eq!(
        o.status.code(),
        Some(1),
        "weights-tool {args:?}: {}\n{}\n{}",
        o.status,
        text(&o.stdout),
        text(&o.stderr)
    );
    text(&o.stderr)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

fn read_npy<T: npyz::Deserialize>(path: &Path) -> (Vec<u64>, Vec<T>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec().unwrap())
}

fn write_npy<T: npyz::Serialize + npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[u64],
    data: &[T],
    fortran: bool,
) {
    use npyz::WriterBuilder;
    let file = std::fs::File::create(path).unwrap();
    let opts = npyz::WriteOptions::<T>::new().default_dtype().shape(shape);
    let opts = if fortran {
        opts.order(npyz::Order::Fortran)
    } else {
        opts
    };
    let mut w = opts
        .writer(std::io::BufWriter::new(file))
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

/// `data` (C order, `shape`) reordered to Fortran order.
fn to_fortran(data: &[f32], shape: &[usize]) -> Vec<f32> {
    let n = data.len();
    let mut out = vec![0.0; n];
    let mut c_stride = vec![1usize; shape.len()];
    for i in (0..shape.len() - 1).rev() {
        c_stride[i] = c_stride[i + 1] * shape[i + 1];
    }
    let mut f_stride = vec![1usize; shape.len()];
    for i in 1..shape.len() {
        f_stride[i] = f_stride[i - 1] * shape[i - 1];
    }
    for (c, &v) in data.iter().enumerate() {
        let f: usize = (0..shape.len())
            .map(|d| (c / c_stride[d]) % shape[d] * f_stride[d])
            .sum();
        out[f] = v;
    }
    out
}

/// Embeds `inputs` with `blob`, returns the descriptors.
fn embed(dir: &Path, blob: &Path, inputs: &[&Path]) -> Vec<Vec<f32>> {
    let out = dir.join("desc.npy");
    let mut args = vec!["embed", s(blob)];
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend(["-o", s(&out)]);
    run_ok(&args);
    let (shape, data) = read_npy::<f32>(&out);
    data.chunks(shape[1] as usize)
        .map(<[f32]>::to_vec)
        .collect()
}

fn convert(dir: &Path, checkpoint: &Path, out: &str, extra: &[&str]) -> PathBuf {
    let blob = dir.join(out);
    let mut args = vec!["convert", s(checkpoint), "-o", s(&blob)];
    args.extend(extra);
    run_ok(&args);
    blob
}

fn image_blob(dir: &Path) -> PathBuf {
    convert(
        dir,
        &golden("image_resnet.pth.tar"),
        "image.blob",
        &["--input-size", "64x128"],
    )
}

fn point_blob(dir: &Path) -> PathBuf {
    convert(
        dir,
        &golden("point_plain.ckpt"),
        "point.blob",
        &["--points", "512"],
    )
}

/// The golden image tensors `[2, 3, 64, 128]`.
fn image_tensors() -> Vec<f32> {
    let (shape, data) = read_npy::<f32>(&golden("image_inputs.npy"));
    assert_eq!(shape, [2, 3, 64, 128]);
    data
}

/// The golden clouds `[12, 512, 3]`.
fn clouds() -> Vec<f32> {
    let (shape, data) = read_npy::<f32>(&golden("points.npy"));
    assert_eq!(shape, [12, 512, 3]);
    data
}

type Tensors = BTreeMap<String, (String, Vec<u64>, Vec<u8>)>;

fn read_safetensors(path: &Path) -> Tensors {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: BTreeMap<String, Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .into_iter()
        .filter(|(name, _)| name != "__metadata__")
        .map(|(name, t)| {
            let u = |v: &Value| -> Vec<u64> {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_u64().unwrap())
                    .collect()
            };
            let offsets = u(&t["data_offsets"]);
            let dtype = t["dtype"].as_str().unwrap().to_string();
            (
                name,
                (
                    dtype,
                    u(&t["shape"]),
                    data[offsets[0] as usize..offsets[1] as usize].to_vec(),
                ),
            )
        })
        .collect()
}

fn write_safetensors(path: &Path, tensors: &Tensors) {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, (dtype, shape, raw)) in tensors {
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": dtype, "shape": shape,
                "data_offsets": [data.len(), data.len() + raw.len()]}),
        );
        data.extend_from_slice(raw);
    }
    let header = serde_json::to_vec(&Value::Object(header)).unwrap();
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header);
    bytes.extend(data);
    std::fs::write(path, bytes).unwrap();
}

// ---------------------------------------------------------------------------
// Memory bounded by the input

#[test]
fn deflate_bomb_checkpoint_is_refused_without_inflating() {
    let dir = TempDir::new().unwrap();
    let mut pkl = vec![0x80, 2];
    pkl.extend(std::iter::repeat_n(b'}', 50_000_000));
    pkl.push(b'.');
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    w.start_file("bomb/data.pkl", opts).unwrap();
    w.write_all(&pkl).unwrap();
    let bytes = w.finish().unwrap().into_inner();
    let ck = dir.path().join("bomb.pth");
    std::fs::write(&ck, &bytes).unwrap();
    let err = run_err(&["convert", s(&ck), "-o", s(&dir.path().join("b.blob"))]);
    assert!(err.contains("decompression budget"), "{err}");
}

#[test]
fn huge_input_sizes_are_refused_with_the_figure() {
    let dir = TempDir::new().unwrap();
    let out = dir.path().join("x.blob");
    let scnn = golden("image_scnn.pth.tar");
    let start = std::time::Instant::now();
    let err = run_err(&[
        "convert",
        s(&scnn),
        "-o",
        s(&out),
        "--input-size",
        "4096x8192",
    ]);
    assert!(
        err.contains("needs about") && err.contains("MiB") && err.contains("--max-memory"),
        "{err}"
    );
    assert!(start.elapsed().as_secs() < 10);
    for size in ["4294967296x4294967296", "65536x65536"] {
        let err = run_err(&[
            "convert",
            s(&golden("image_resnet.pth.tar")),
            "-o",
            s(&out),
            "--input-size",
            size,
        ]);
        assert!(
            err.contains(size) && err.contains("arena limit of 4294967295 bytes"),
            "{err}"
        );
    }
    let err = run_err(&[
        "convert",
        s(&golden("point_plain.ckpt")),
        "-o",
        s(&out),
        "--points",
        "4294967808",
    ]);
    assert!(
        err.contains("4294967808 points") && err.contains("arena limit"),
        "{err}"
    );
    assert!(!out.exists());
}

/// Rewrites a header field of a blob and fixes its checksum.
fn patch_header(blob: &mut [u8], field: usize, value: u32) {
    use panoloc::format;
    blob[field..field + 4].copy_from_slice(&value.to_le_bytes());
    let crc = format::crc32_skipping(blob, format::field::CRC);
    blob[format::field::CRC..format::field::CRC + 4].copy_from_slice(&crc.to_le_bytes());
}

#[test]
fn embed_limits_arena_and_work() {
    let dir = TempDir::new().unwrap();
    let blob = image_blob(dir.path());
    let input = dir.path().join("in.npy");
    write_npy(
        &input,
        &[3, 64, 128],
        &image_tensors()[..3 * 64 * 128],
        false,
    );
    let out = dir.path().join("d.npy");
    let err = run_err(&[
        "embed",
        s(&blob),
        s(&input),
        "-o",
        s(&out),
        "--max-arena",
        "4096",
    ]);
    assert!(
        err.contains("byte arena") && err.contains("--max-arena"),
        "{err}"
    );
    // A header that claims a larger arena than its plan is refused at load.
    let mut bytes = std::fs::read(&blob).unwrap();
    patch_header(&mut bytes, panoloc::format::field::ARENA_BYTES, !63u32);
    let big = dir.path().join("big_arena.blob");
    std::fs::write(&big, &bytes).unwrap();
    let err = run_err(&["embed", s(&big), s(&input), "-o", s(&out)]);
    assert!(err.contains("header"), "{err}");
    let err = run_err(&[
        "embed",
        s(&blob),
        s(&input),
        "-o",
        s(&out),
        "--max-macs",
        "1000",
    ]);
    assert!(
        err.contains("multiply-accumulates") && err.contains("--max-macs"),
        "{err}"
    );
    assert!(!out.exists());
    run_ok(&["embed", s(&blob), s(&input), "-o", s(&out)]);
}

/// Two op records swapped (checksum fixed): refused, naming the op that
/// reads what no earlier op wrote.
#[test]
fn a_broken_dataflow_is_refused_naming_the_op() {
    use panoloc::format::{self, OP_RECORD_BYTES};
    let dir = TempDir::new().unwrap();
    let blob = image_blob(dir.path());
    let input = dir.path().join("in.npy");
    write_npy(
        &input,
        &[3, 64, 128],
        &image_tensors()[..3 * 64 * 128],
        false,
    );
    let mut bytes = std::fs::read(&blob).unwrap();
    let entry = format::HEADER_BYTES + 4;
    let ops = u32::from_le_bytes(bytes[entry..entry + 4].try_into().unwrap()) as usize;
    let (a, b) = (ops + OP_RECORD_BYTES, ops + 2 * OP_RECORD_BYTES);
    let first = bytes[a..b].to_vec();
    bytes.copy_within(b..b + OP_RECORD_BYTES, a);
    bytes[b..b + OP_RECORD_BYTES].copy_from_slice(&first);
    patch_header(&mut bytes, format::field::CRC, 0);
    let swapped = dir.path().join("swapped.blob");
    std::fs::write(&swapped, &bytes).unwrap();
    let out = dir.path().join("d.npy");
    let err = run_err(&["embed", s(&swapped), s(&input), "-o", s(&out)]);
    assert!(
        err.contains("at op 1: reads arena bytes that no earlier op wrote"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------
// No silent wrong results

#[test]
fn corrupt_weights_are_refused_naming_the_tensor() {
    let dir = TempDir::new().unwrap();
    let clean = read_safetensors(&golden("image_scnn.safetensors"));
    let conv = "encoder.layer2.0.conv1.weight";
    let var = "encoder.layer3.0.bn1.running_var";
    assert_eq!(clean[conv].0, "F32");
    let cases: [(&str, &str, f32, &str); 4] = [
        ("nan", conv, f32::NAN, "NaN"),
        ("inf", conv, f32::INFINITY, "inf"),
        ("huge", conv, 3e38, "3e38"),
        ("negvar", var, -0.5, "negative variance"),
    ];
    for (tag, name, value, says) in cases {
        let mut t = clean.clone();
        t.get_mut(name).unwrap().2[12..16].copy_from_slice(&value.to_le_bytes());
        let ck = dir.path().join(format!("{tag}.safetensors"));
        write_safetensors(&ck, &t);
        let out = dir.path().join(format!("{tag}.blob"));
        let err = run_err(&["convert", s(&ck), "-o", s(&out), "--input-size", "64x128"]);
        assert!(
            err.contains(&format!("`{name}`")) && err.contains("element 3") && err.contains(says),
            "{tag}: {err}"
        );
        assert!(!out.exists());
    }
}

#[test]
fn fortran_order_npy_inputs_are_read_in_their_order() {
    let dir = TempDir::new().unwrap();
    let (iblob, pblob) = (image_blob(dir.path()), point_blob(dir.path()));
    let img = &image_tensors()[..3 * 64 * 128];
    let (c, f) = (dir.path().join("c.npy"), dir.path().join("f.npy"));
    write_npy(&c, &[3, 64, 128], img, false);
    write_npy(&f, &[3, 64, 128], &to_fortran(img, &[3, 64, 128]), true);
    assert_eq!(
        embed(dir.path(), &iblob, &[&f]),
        embed(dir.path(), &iblob, &[&c])
    );
    let cloud = &clouds()[..512 * 3];
    write_npy(&c, &[512, 3], cloud, false);
    write_npy(&f, &[512, 3], &to_fortran(cloud, &[512, 3]), true);
    assert_eq!(
        embed(dir.path(), &pblob, &[&f]),
        embed(dir.path(), &pblob, &[&c])
    );
}

#[test]
fn truncated_or_corrupt_images_are_refused() {
    let dir = TempDir::new().unwrap();
    let blob = image_blob(dir.path());
    let (_, px) = read_npy::<u8>(&golden("images.npy"));
    let img = image::RgbImage::from_raw(128, 64, px[..64 * 128 * 3].to_vec()).unwrap();
    let (jpg, png) = (dir.path().join("a.jpg"), dir.path().join("a.png"));
    img.save(&jpg).unwrap();
    img.save(&png).unwrap();
    embed(dir.path(), &blob, &[&jpg, &png]);
    let out = dir.path().join("d.npy");
    for (path, bad) in [
        (&jpg, "truncated.jpg"),
        (&jpg, "corrupt.jpg"),
        (&png, "truncated.png"),
        (&png, "corrupt.png"),
    ] {
        let mut bytes = std::fs::read(path).unwrap();
        if bad.starts_with("truncated") {
            bytes.truncate(bytes.len() * 2 / 3);
        } else if bad.ends_with(".png") {
            // Caught by the chunk CRC.
            let mid = bytes.len() / 2;
            bytes[mid..mid + 64].iter_mut().for_each(|b| *b = 0xA5);
        } else {
            // A marker in the middle of the entropy-coded data (as a
            // damaged transfer leaves one): the scan ends before its last
            // MCU. JPEG has no checksum, so a damaged scan that stays
            // decodable cannot be detected by any decoder.
            let mid = bytes.len() / 2;
            bytes[mid..mid + 2].copy_from_slice(&[0xFF, 0xD9]);
        }
        let p = dir.path().join(bad);
        std::fs::write(&p, &bytes).unwrap();
        let err = run_err(&["embed", s(&blob), s(&p), "-o", s(&out)]);
        assert!(err.contains(bad), "{bad}: {err}");
    }
}

#[test]
fn point_inputs_need_their_extension_and_finite_values() {
    let dir = TempDir::new().unwrap();
    let blob = point_blob(dir.path());
    let out = dir.path().join("d.npy");
    // A blob is a multiple of 16 bytes long: it once passed for a KITTI scan.
    let err = run_err(&["embed", s(&blob), s(&blob), "-o", s(&out)]);
    assert!(
        err.contains("point blob") && err.contains("KITTI .bin"),
        "{err}"
    );
    let mut cloud = clouds()[..512 * 3].to_vec();
    let good = dir.path().join("good.npy");
    write_npy(&good, &[512, 3], &cloud, false);
    cloud[22] = f32::NAN;
    let bad = dir.path().join("bad.npy");
    write_npy(&bad, &[512, 3], &cloud, false);
    let err = run_err(&["embed", s(&blob), s(&good), s(&bad), "-o", s(&out)]);
    assert!(
        err.contains("bad.npy") && err.contains("element 22 is NaN"),
        "{err}"
    );
    // An image given to a point blob says what the blob takes.
    let img = dir.path().join("img.png");
    image::RgbImage::new(8, 8).save(&img).unwrap();
    let err = run_err(&["embed", s(&blob), s(&img), "-o", s(&out)]);
    assert!(err.contains("this is a point blob"), "{err}");
    let iblob = image_blob(dir.path());
    let err = run_err(&["embed", s(&iblob), s(&good), "-o", s(&out)]);
    assert!(err.contains("this is an image blob"), "{err}");
}

#[test]
fn degenerate_calibration_is_refused() {
    let dir = TempDir::new().unwrap();
    let out = dir.path().join("q.blob");
    let pts = golden("point_plain.ckpt");
    let zero = dir.path().join("zero.npy");
    write_npy(&zero, &[512, 3], &[0.0f32; 512 * 3], false);
    let huge = dir.path().join("huge.npy");
    write_npy(&huge, &[512, 3], &[1e36f32; 512 * 3], false);
    let base = ["convert", s(&pts), "-o", s(&out), "--points", "512"];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter().chain(extra).map(|x| x.to_string()).collect()
    };
    let args = with(&["--precision", "int8", "--calib", s(&zero)]);
    let err = run_err(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("constant"), "{err}");
    let args = with(&["--precision", "int8", "--calib", s(&huge)]);
    let err = run_err(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("1e36"), "{err}");
    let args = with(&["--calib", s(&zero)]);
    let err = run_err(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        err.contains("--calib is only used by --precision int8"),
        "{err}"
    );
    assert!(!out.exists());
}

// ---------------------------------------------------------------------------
// Careless-user mistakes

#[test]
fn sizes_are_stated_and_options_that_do_not_apply_refused() {
    let dir = TempDir::new().unwrap();
    let out = dir.path().join("x.blob");
    let resnet = golden("image_resnet.pth.tar");
    let o = run_ok(&["convert", s(&resnet), "-o", s(&out)]);
    assert!(
        text(&o.stderr).contains("input size 512x1024") && text(&o.stderr).contains("--input-size"),
        "{}",
        text(&o.stderr)
    );
    assert!(text(&o.stdout).contains("input [3, 512, 1024]"));
    let err = run_err(&["convert", s(&resnet), "-o", s(&out), "--points", "100"]);
    assert!(
        err.contains("--points is for point-cloud checkpoints"),
        "{err}"
    );
    let err = run_err(&[
        "convert",
        s(&golden("point_plain.ckpt")),
        "-o",
        s(&out),
        "--input-size",
        "64x128",
    ]);
    assert!(
        err.contains("--input-size is for image checkpoints"),
        "{err}"
    );
    let err = run_err(&[
        "convert",
        s(&golden("image_scnn.pth.tar")),
        "-o",
        s(&out),
        "--input-size",
        "128x64",
    ]);
    assert!(err.contains("swapped"), "{err}");

    // A PNG of another size is resized with a warning that names the blob's size.
    let blob = image_blob(dir.path());
    let png = dir.path().join("small.png");
    image::RgbImage::new(64, 32).save(&png).unwrap();
    let o = run_ok(&[
        "embed",
        s(&blob),
        s(&png),
        "-o",
        s(&dir.path().join("d.npy")),
    ]);
    let e = text(&o.stderr);
    assert!(
        e.contains("warning: resizing") && e.contains("64x128"),
        "{e}"
    );
}

#[test]
fn batched_npy_inputs_embed_like_single_files() {
    let dir = TempDir::new().unwrap();
    let (iblob, pblob) = (image_blob(dir.path()), point_blob(dir.path()));
    // [B, 3, H, W]
    let t = image_tensors();
    let batch = dir.path().join("b.npy");
    write_npy(&batch, &[2, 3, 64, 128], &t, false);
    let singles: Vec<PathBuf> = t
        .chunks(3 * 64 * 128)
        .enumerate()
        .map(|(i, c)| {
            let p = dir.path().join(format!("i{i}.npy"));
            write_npy(&p, &[3, 64, 128], c, false);
            p
        })
        .collect();
    let one: Vec<&Path> = singles.iter().map(PathBuf::as_path).collect();
    assert_eq!(
        embed(dir.path(), &iblob, &[&batch]),
        embed(dir.path(), &iblob, &one)
    );
    // u8 [B, H, W, 3] against PNGs of the same pixels.
    let (_, px) = read_npy::<u8>(&golden("images.npy"));
    let n = 64 * 128 * 3;
    let u8s = dir.path().join("u8.npy");
    write_npy(&u8s, &[3, 64, 128, 3], &px[..3 * n], false);
    let pngs: Vec<PathBuf> = (0..3)
        .map(|i| {
            let p = dir.path().join(format!("p{i}.png"));
            image::RgbImage::from_raw(128, 64, px[i * n..(i + 1) * n].to_vec())
                .unwrap()
                .save(&p)
                .unwrap();
            p
        })
        .collect();
    let one: Vec<&Path> = pngs.iter().map(PathBuf::as_path).collect();
    assert_eq!(
        embed(dir.path(), &iblob, &[&u8s]),
        embed(dir.path(), &iblob, &one)
    );
    // [B, N, 3]
    let c = clouds();
    write_npy(&batch, &[4, 512, 3], &c[..4 * 512 * 3], false);
    let singles: Vec<PathBuf> = c
        .chunks(512 * 3)
        .take(4)
        .enumerate()
        .map(|(i, c)| {
            let p = dir.path().join(format!("c{i}.npy"));
            write_npy(&p, &[512, 3], c, false);
            p
        })
        .collect();
    let one: Vec<&Path> = singles.iter().map(PathBuf::as_path).collect();
    let got = embed(dir.path(), &pblob, &[&batch]);
    assert_eq!(got.len(), 4);
    assert_eq!(got, embed(dir.path(), &pblob, &one));
}

#[test]
fn verify_gates_exit_non_zero_and_write_the_verified_blob() {
    let dir = TempDir::new().unwrap();
    let ck = golden("point_plain.ckpt");
    let c = clouds();
    let calib = dir.path().join("calib.npy");
    write_npy(&calib, &[6, 512, 3], &c[..6 * 512 * 3], false);
    let inputs = dir.path().join("inputs.npy");
    write_npy(&inputs, &[6, 512, 3], &c[6 * 512 * 3..], false);
    let out = dir.path().join("verified.blob");
    let base = [
        "verify",
        s(&ck),
        "--points",
        "512",
        "--calib",
        s(&calib),
        "--inputs",
        s(&inputs),
    ];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter().chain(extra).map(|x| x.to_string()).collect()
    };
    let args = with(&["--min-cosine", "1.01", "-o", s(&out)]);
    let err = run_err(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(err.contains("below --min-cosine 1.01"), "{err}");
    assert!(!out.exists());
    let args = with(&["--min-cosine", "0.5", "--min-top1", "0.5", "-o", s(&out)]);
    let o = run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(text(&o.stdout).contains("top-1 agreement"));
    // The verified blob is the one `convert` writes from the same calibration.
    let q = convert(
        dir.path(),
        &ck,
        "q.blob",
        &[
            "--points",
            "512",
            "--precision",
            "int8",
            "--calib",
            s(&calib),
        ],
    );
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&q).unwrap());
}

// ---------------------------------------------------------------------------
// Nothing lost

#[test]
fn outputs_are_atomic_and_never_overwrite_an_input() {
    let dir = TempDir::new().unwrap();
    let blob = image_blob(dir.path());
    let before = std::fs::read(&blob).unwrap();
    // --emit-rs into a missing folder: the existing blob stays as it was.
    let err = run_err(&[
        "convert",
        s(&golden("image_scnn.pth.tar")),
        "-o",
        s(&blob),
        "--input-size",
        "64x128",
        "--emit-rs",
        s(&dir.path().join("missing/consts.rs")),
    ]);
    assert!(err.contains("consts.rs"), "{err}");
    assert_eq!(std::fs::read(&blob).unwrap(), before);
    // -o equal to an input.
    let input = dir.path().join("in.npy");
    write_npy(
        &input,
        &[3, 64, 128],
        &image_tensors()[..3 * 64 * 128],
        false,
    );
    let kept = std::fs::read(&input).unwrap();
    let err = run_err(&["embed", s(&blob), s(&input), "-o", s(&input)]);
    assert!(err.contains("is also an input"), "{err}");
    assert_eq!(std::fs::read(&input).unwrap(), kept);
    let ck = dir.path().join("ck.pth.tar");
    std::fs::copy(golden("image_resnet.pth.tar"), &ck).unwrap();
    let err = run_err(&["convert", s(&ck), "-o", s(&ck), "--input-size", "64x128"]);
    assert!(err.contains("is also an input"), "{err}");
    // No temporary files are left behind.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with(".tmp")), "{names:?}");
}

// ---------------------------------------------------------------------------
// The image normalisation lives in the blob

fn cos(a: &[f32], b: &[f32]) -> f32 {
    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let n = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    dot / (n(a) * n(b))
}

#[test]
fn normalisation_is_stored_in_the_blob_and_used() {
    let dir = TempDir::new().unwrap();
    let ck = golden("image_resnet.pth.tar");
    let custom = panoloc::format::Normalisation {
        mean: [0.5, 0.4, 0.3],
        std: [0.2, 0.25, 0.3],
    };
    let blob = convert(
        dir.path(),
        &ck,
        "custom.blob",
        &[
            "--input-size",
            "64x128",
            "--mean",
            "0.5,0.4,0.3",
            "--std",
            "0.2,0.25,0.3",
        ],
    );
    let report: Value =
        serde_json::from_slice(&run_ok(&["inspect", s(&blob), "--json"]).stdout).unwrap();
    assert_eq!(report["format_version"], 3);
    let stored = &report["normalisation"];
    let vals = |k: &str| -> Vec<f32> {
        stored[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect()
    };
    assert_eq!(vals("mean"), custom.mean);
    assert_eq!(vals("std"), custom.std);
    let table = text(&run_ok(&["inspect", s(&blob)]).stdout);
    assert!(
        table.contains("mean [0.5, 0.4, 0.3], std [0.2, 0.25, 0.3]"),
        "{table}"
    );
    // A PNG embedded with the blob is normalised with its values: the same
    // descriptor as the tensor normalised so by hand, not as the reference's.
    let (_, px) = read_npy::<u8>(&golden("images.npy"));
    let n = 64 * 128 * 3;
    let png = dir.path().join("p.png");
    image::RgbImage::from_raw(128, 64, px[..n].to_vec())
        .unwrap()
        .save(&png)
        .unwrap();
    let by_hand = dir.path().join("t.npy");
    let chw = weights_tool::io::inputs::normalize_rgb(&px[..n], 64, 128, &custom);
    write_npy(&by_hand, &[3, 64, 128], &chw, false);
    let from_png = embed(dir.path(), &blob, &[&png]);
    assert_eq!(from_png, embed(dir.path(), &blob, &[&by_hand]));
    let default_blob = image_blob(dir.path());
    let reference = embed(dir.path(), &default_blob, &[&png]);
    assert!(cos(&from_png[0], &reference[0]) < 0.999);
    // The int8 u8-input blob folds the same values: close to the float blob.
    let calib = dir.path().join("calib.npy");
    write_npy(&calib, &[8, 64, 128, 3], &px[..8 * n], false);
    let u8_blob = convert(
        dir.path(),
        &ck,
        "custom8.blob",
        &[
            "--input-size",
            "64x128",
            "--mean",
            "0.5,0.4,0.3",
            "--std",
            "0.2,0.25,0.3",
            "--precision",
            "int8",
            "--u8-input",
            "--calib",
            s(&calib),
        ],
    );
    let q = embed(dir.path(), &u8_blob, &[&png]);
    let c_custom = cos(&q[0], &from_png[0]);
    let c_reference = cos(&q[0], &reference[0]);
    assert!(
        c_custom > 0.95 && c_custom > c_reference,
        "int8 vs its float blob {c_custom}, vs the reference-normalised one {c_reference}"
    );
    // Values that cannot normalise, and options that do not apply.
    let out = dir.path().join("bad.blob");
    for (flag, value, says) in [
        ("--std", "0.2,0,0.3", "must be > 0"),
        ("--std", "0.2,-1,0.3", "must be > 0"),
        ("--mean", "0.5,0.4", "three values"),
        ("--mean", "0.5,nan,0.3", "finite"),
    ] {
        let args = [
            "convert",
            s(&ck),
            "-o",
            s(&out),
            "--input-size",
            "64x128",
            flag,
            value,
        ];
        // Values that do not parse are usage errors (exit code 2).
        let o = run(&args);
        let err = text(&o.stderr);
        assert!(
            !o.status.success() && err.contains(says),
            "{flag} {value}: {err}"
        );
    }
    let err = run_err(&[
        "convert",
        s(&golden("point_plain.ckpt")),
        "-o",
        s(&out),
        "--mean",
        "0.5,0.4,0.3",
    ]);
    assert!(err.contains("point-cloud checkpoint"), "{err}");
    assert!(!out.exists());
}
