//! Tests of the checkpoint readers.

use super::torch_zip::gather;
use super::*;
use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn expected(name: &str) -> StateDict {
    #[derive(serde::Deserialize)]
    struct T {
        shape: Vec<usize>,
        data: Vec<f64>,
    }
    let text = std::fs::read_to_string(fixture(name)).unwrap();
    let m: BTreeMap<String, T> = serde_json::from_str(&text).unwrap();
    m.into_iter()
        .map(|(k, t)| {
            let data = t.data.iter().map(|&x| x as f32).collect();
            (
                k,
                Tensor {
                    shape: t.shape,
                    data,
                },
            )
        })
        .collect()
}

fn assert_same(got: &StateDict, want: &StateDict) {
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (k, w) in want {
        let g = &got[k];
        assert_eq!(g.shape, w.shape, "{k}");
        assert_eq!(g.data.len(), w.data.len(), "{k}");
        for (a, b) in g.data.iter().zip(&w.data) {
            assert_eq!(a.to_bits(), b.to_bits(), "{k}: {a} vs {b}");
        }
    }
}

/// The entries of a zip archive, in order.
fn zip_entries(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut a = zip::ZipArchive::new(Cursor::new(bytes)).unwrap();
    (0..a.len())
        .map(|i| {
            let mut f = a.by_index(i).unwrap();
            let mut buf = Vec::new();
            f.read_to_end(&mut buf).unwrap();
            (f.name().unwrap().to_string(), buf)
        })
        .collect()
}

fn make_zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn make_deflated_zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, data) in entries {
        w.start_file(*name, opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

#[test]
fn checkpoint_deflate_bomb_is_refused_before_inflating() {
    // 20 MB of EMPTY_DICT opcodes deflate to about 20 KB.
    let mut pkl = vec![0x80, 2];
    pkl.extend(std::iter::repeat_n(b'}', 20_000_000));
    pkl.push(b'.');
    let bytes = make_deflated_zip(&[("bomb/data.pkl", &pkl)]);
    assert!(bytes.len() < 100_000, "{}", bytes.len());
    let err = format!("{:#}", load_bytes(&bytes).unwrap_err());
    assert!(err.contains("decompression budget"), "{err}");
}

#[test]
fn checkpoint_entry_is_read_up_to_its_declared_size() {
    let big = vec![b'N'; 1 << 20];
    let mut bytes = make_deflated_zip(&[("liar/data.pkl", &big)]);
    // Declare 100 bytes in the local header and the central directory.
    bytes[22..26].copy_from_slice(&100u32.to_le_bytes());
    let cd = bytes.windows(4).position(|w| w == b"PK\x01\x02").unwrap();
    bytes[cd + 24..cd + 28].copy_from_slice(&100u32.to_le_bytes());
    let err = format!("{:#}", load_bytes(&bytes).unwrap_err());
    // Our check, or (zip >= 4) the zip crate's own, which stops at the
    // declared size too.
    assert!(
        err.contains("inflates to more than 100 bytes, but declares 100")
            || err.contains("larger than its declared uncompressed size"),
        "{err}"
    );
}

#[test]
fn checkpoint_pickle_object_budget() {
    let mut pkl = vec![0x80, 2];
    pkl.extend(std::iter::repeat_n(b'}', MAX_PICKLE_OBJECTS + 2));
    pkl.push(b'.');
    let err = format!("{:#}", pickle::parse(&pkl).unwrap_err());
    assert!(err.contains("more than 1048576 objects"), "{err}");
    let err = format!(
        "{:#}",
        load_bytes(&make_zip(&[("many/data.pkl".into(), pkl)])).unwrap_err()
    );
    assert!(err.contains("objects"), "{err}");
}

#[test]
fn checkpoint_only_kept_storages_are_decoded() {
    // `bare_module.pt` with its storage 0 entry replaced by one far larger than
    // the budget allows: loading everything fails, loading without the tensors
    // on that storage does not read it.
    let mut entries = zip_entries(&std::fs::read(fixture("bare_module.pt")).unwrap());
    let all = load_bytes(&make_zip(&entries)).unwrap();
    let i = entries
        .iter()
        .position(|(n, _)| n.ends_with("/data/0"))
        .unwrap();
    let mut pkl = Vec::new();
    entries[i].1 = vec![0u8; 40 << 20];
    for (name, data) in &entries {
        if name.ends_with("data.pkl") {
            pkl = data.clone();
        }
    }
    assert!(!pkl.is_empty());
    let names: Vec<(&str, &[u8])> = entries
        .iter()
        .map(|(n, d)| (n.as_str(), d.as_slice()))
        .collect();
    let bytes = make_deflated_zip(&names);
    let err = format!("{:#}", load_bytes(&bytes).unwrap_err());
    assert!(err.contains("decompression budget"), "{err}");
    // Which tensors live on storage 0: those that fail alone.
    let on_zero: Vec<&String> = all
        .keys()
        .filter(|k| load_bytes_filtered(&bytes, &|n| n == k.as_str()).is_err())
        .collect();
    assert!(!on_zero.is_empty());
    let rest = load_bytes_filtered(&bytes, &|n| !on_zero.iter().any(|k| k.as_str() == n)).unwrap();
    assert_eq!(rest.len(), all.len() - on_zero.len());
    assert!(rest.iter().all(|(k, t)| all[k] == *t));
}

#[test]
fn checkpoint_dict_with_optimizer() {
    let sd = load(&fixture("ckpt_dict.pth.tar")).unwrap();
    assert_same(&sd, &expected("ckpt_dict.expected.json"));
    // Integer tensors and everything outside `state_dict` are dropped.
    assert!(!sd.contains_key("bn.num_batches_tracked"));
    assert!(!sd.contains_key("extra.int32"));
    assert!(!sd.keys().any(|k| k.contains("exp_avg") || k == "epoch"));
    // base = arange(20).reshape(4, 5) * 0.5 - 3; transposed = base.t()
    let t = &sd["extra.transposed"];
    assert_eq!(t.shape, vec![5, 4]);
    assert_eq!(&t.data[..5], &[-3.0, -0.5, 2.0, 4.5, -2.5]);
    // base[1:, 2:].t(): storage offset 7, strides (1, 5)
    let t = &sd["extra.offset_view"];
    assert_eq!(t.shape, vec![3, 3]);
    assert_eq!(&t.data[..3], &[0.5, 3.0, 5.5]);
    assert_eq!(
        sd["extra.half"].data,
        vec![1.5, -2.25, 65504.0, half::f16::from_f32(6.0e-5).to_f32()]
    );
    assert_eq!(sd["extra.bf16"].data[..2], [3.140625, -0.5]);
    assert_eq!(sd["extra.double"].data[0], (1.0f64 / 3.0) as f32);
    assert_eq!(
        sd["extra.scalar"],
        Tensor {
            shape: vec![],
            data: vec![3.5]
        }
    );
    assert_eq!(sd["extra.empty"].shape, vec![0, 3]);
    assert!(sd["extra.empty"].data.is_empty());
    assert_eq!(sd["fc.weight"].shape, vec![2, 3]);
}

#[test]
fn checkpoint_bare_ordered_dict_with_module_prefix() {
    let sd = load(&fixture("bare_module.pt")).unwrap();
    assert_same(&sd, &expected("bare_module.expected.json"));
    assert!(sd.keys().all(|k| !k.starts_with("module.")));
    assert_eq!(sd["param"].data, vec![0.25, -1.0, 2.0, 4.5]);
    // Pickle protocol 5 (FRAME, MEMOIZE, STACK_GLOBAL, SHORT_BINUNICODE) reads the same.
    assert_eq!(load(&fixture("bare_module_proto5.pt")).unwrap(), sd);
}

#[test]
fn checkpoint_safetensors() {
    let sd = load(&fixture("tiny.safetensors")).unwrap();
    assert_same(&sd, &expected("tiny.expected.json"));
    assert!(!sd.contains_key("e.i64"));
    assert_eq!(sd["a.f32"].data, vec![1.0, -2.0, 3.5, 0.125, 5.0, -6.75]);
    assert_eq!(sd["b.f16"].data, vec![0.5, -1.5, 2048.0]);
    assert_eq!(sd["f.f32"].shape, Vec::<usize>::new());
}

#[test]
fn checkpoint_format_by_content_not_name() {
    let dir = tempfile::tempdir().unwrap();
    let st = dir.path().join("weights.pth");
    std::fs::copy(fixture("tiny.safetensors"), &st).unwrap();
    assert_eq!(
        load(&st).unwrap(),
        load(&fixture("tiny.safetensors")).unwrap()
    );
    let pt = dir.path().join("weights.safetensors");
    std::fs::copy(fixture("bare_module.pt"), &pt).unwrap();
    assert_eq!(
        load(&pt).unwrap(),
        load(&fixture("bare_module.pt")).unwrap()
    );
    let err = load(&dir.path().join("missing.pth")).unwrap_err();
    assert!(format!("{err:#}").contains("missing.pth"));
    assert!(load_bytes(b"hello world, not a checkpoint").is_err());
    assert!(load_bytes(b"\x80\x02\x8a\x0a").is_err());
    assert!(load_bytes(b"").is_err());
}

/// A `data.pkl` that, if executed, would run `os.system(...)` and `eval(...)`.
fn evil_pickle(marker: &Path, as_root: bool) -> Vec<u8> {
    let cmd = format!("touch {}", marker.display());
    let mut p = vec![0x80, 2];
    if !as_root {
        // {'w': os.system(cmd), 'e': os.system()}
        p.extend_from_slice(b"}q\x00(X\x01\x00\x00\x00w");
    }
    p.extend_from_slice(b"cos\nsystem\nq\x03X");
    p.extend_from_slice(&(cmd.len() as u32).to_le_bytes());
    p.extend_from_slice(cmd.as_bytes());
    p.extend_from_slice(b"\x85R");
    if !as_root {
        p.extend_from_slice(b"X\x01\x00\x00\x00eh\x03)Ru");
        // eval('1+1'), then POP it again.
        p.extend_from_slice(b"cbuiltins\neval\nX\x03\x00\x00\x001+1\x85R0");
    }
    p.push(b'.');
    p
}

#[test]
fn checkpoint_pickled_code_is_never_executed() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("pwned");
    for as_root in [false, true] {
        let pkl = evil_pickle(&marker, as_root);
        let bytes = make_zip(&[
            ("evil/data.pkl".into(), pkl.clone()),
            ("evil/byteorder".into(), b"little".to_vec()),
        ]);
        match load_bytes(&bytes) {
            Ok(sd) => assert!(sd.is_empty(), "{sd:?}"),
            Err(e) => assert!(as_root, "{e:#}"),
        }
        assert!(!marker.exists());
    }
    // A storage type that is not a torch storage is rejected.
    let bad = b"\x80\x02}(X\x01\x00\x00\x00wctorch._utils\n_rebuild_tensor_v2\n\
        ((X\x07\x00\x00\x00storagecos\nsystem\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x01tQ\
        K\x00(K\x01t(K\x01t\x89NtRu.";
    let bytes = make_zip(&[("x/data.pkl".into(), bad.to_vec())]);
    let err = load_bytes(&bytes).unwrap_err();
    assert!(format!("{err:#}").contains("os.system"), "{err:#}");
}

#[test]
fn checkpoint_big_endian_rejected() {
    let mut entries = zip_entries(&std::fs::read(fixture("bare_module.pt")).unwrap());
    for (name, data) in &mut entries {
        if name.ends_with("/byteorder") {
            *data = b"big".to_vec();
        }
    }
    let err = load_bytes(&make_zip(&entries)).unwrap_err();
    assert!(format!("{err:#}").contains("byte order"), "{err:#}");
}

#[test]
fn checkpoint_missing_storage_names_the_entry() {
    let entries: Vec<_> = zip_entries(&std::fs::read(fixture("bare_module.pt")).unwrap())
        .into_iter()
        .filter(|(n, _)| !n.ends_with("/data/0"))
        .collect();
    let err = format!("{:#}", load_bytes(&make_zip(&entries)).unwrap_err());
    assert!(err.contains("data/0") && err.contains("tensor `"), "{err}");
}

#[test]
fn checkpoint_gather_strides() {
    let s: Vec<f32> = (0..24).map(|x| x as f32).collect();
    let mut budget = 1000;
    // A 2x3 view at offset 1 with strides (1, 2) (a transposed layout).
    let v = gather(&s, 1, &[2, 3], &[1, 2], &mut budget).unwrap();
    assert_eq!(v, vec![1.0, 3.0, 5.0, 2.0, 4.0, 6.0]);
    // Size-1 dimensions may carry any stride.
    let v = gather(&s, 0, &[1, 2, 1], &[usize::MAX, 3, 1 << 60], &mut budget).unwrap();
    assert_eq!(v, vec![0.0, 3.0]);
    // 3-d, non-contiguous innermost.
    let v = gather(&s, 0, &[2, 2, 2], &[12, 1, 4], &mut budget).unwrap();
    assert_eq!(v, vec![0.0, 4.0, 1.0, 5.0, 12.0, 16.0, 13.0, 17.0]);
    // Broadcast (stride 0).
    let v = gather(&s, 5, &[3], &[0], &mut budget).unwrap();
    assert_eq!(v, vec![5.0; 3]);
    assert!(gather(&s, 0, &[5, 5], &[5, 1], &mut budget).is_err());
    assert!(gather(&s, 24, &[1], &[1], &mut budget).is_err());
    assert!(gather(&s, 0, &[2], &[usize::MAX], &mut budget).is_err());
    assert!(gather(&s, 0, &[2, 2], &[1], &mut budget).is_err());
    assert!(gather(&s, 0, &[usize::MAX, 3], &[0, 0], &mut budget).is_err());
    let mut small = 4;
    assert!(gather(&s, 0, &[1 << 20], &[0], &mut small).is_err());
}

#[test]
fn checkpoint_pickle_hostile_structures() {
    // 200k nested TUPLE1: no recursion, no stack overflow.
    let mut p = vec![0x80, 2, b'N'];
    p.extend(std::iter::repeat_n(0x85u8, 200_000));
    p.push(b'.');
    assert!(pickle::parse(&p).is_ok());
    // Memo "billion laughs": each list holds the previous one twice.
    let mut p = vec![0x80, 2, b']', b'r', 0, 0, 0, 0];
    for i in 0..10_000u32 {
        p.extend_from_slice(b"(j");
        p.extend_from_slice(&i.to_le_bytes());
        p.push(b'j');
        p.extend_from_slice(&i.to_le_bytes());
        p.extend_from_slice(b"lr");
        p.extend_from_slice(&(i + 1).to_le_bytes());
    }
    p.push(b'.');
    let parsed = pickle::parse(&p).unwrap();
    assert!(parsed.nodes.len() <= 10_001);
    // A list appended to itself.
    assert!(pickle::parse(b"\x80\x02]q\x00h\x00a.").is_ok());
    // Huge declared lengths are errors, not allocations.
    for bad in [
        &b"\x80\x02X\xff\xff\xff\xff"[..],
        b"\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\xff",
        b"\x80\x02\x8b\xff\xff\xff\x7f",
        b"\x80\x02\x8e\xff\xff\xff\xff\xff\xff\xff\x7f",
        b"\x80\x02j\xff\xff\xff\xff.",
        b"\x80\x02(t(0.",
        b"\x80\x02N\x86.",
        b"\x80\x02Ns.",
        b"\x80\x02(u.",
        b"\x80\x02cos\nsystem",
        b"\x80\x06N.",
        b"\x80\x02Ia\n.",
        b"",
    ] {
        assert!(pickle::parse(bad).is_err(), "{bad:?}");
    }
    // LONG1 sign handling.
    let p = pickle::parse(b"\x80\x02\x8a\x02\x00\xff.").unwrap();
    assert_eq!(p.root, pickle::V::Int(-256));
    let p = pickle::parse(b"\x80\x02\x8a\x00.").unwrap();
    assert_eq!(p.root, pickle::V::Int(0));
}

/// Loading must return (Ok or Err) on every damaged input, never panic.
fn survives(bytes: &[u8]) {
    let _ = load_bytes(bytes);
}

#[test]
fn checkpoint_fuzz_truncated_and_flipped_files() {
    for name in [
        "ckpt_dict.pth.tar",
        "bare_module.pt",
        "bare_module_proto5.pt",
        "tiny.safetensors",
    ] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        for cut in 0..bytes.len() {
            survives(&bytes[..cut]);
        }
        let mut b = bytes.clone();
        for i in 0..b.len() {
            for mask in [0x01u8, 0x80, 0xff] {
                b[i] ^= mask;
                survives(&b);
                b[i] ^= mask;
            }
        }
    }
}

#[test]
fn checkpoint_fuzz_pickle_inside_valid_zip() {
    // Mutations of data.pkl under a valid CRC, so they reach the pickle reader.
    use rand::{Rng, SeedableRng};
    let entries = zip_entries(&std::fs::read(fixture("ckpt_dict.pth.tar")).unwrap());
    let pkl_idx = entries
        .iter()
        .position(|(n, _)| n.ends_with("/data.pkl"))
        .unwrap();
    let pkl = entries[pkl_idx].1.clone();
    let with_pkl = |p: Vec<u8>| {
        let mut e = entries.clone();
        e[pkl_idx].1 = p;
        make_zip(&e)
    };
    assert_same(
        &load_bytes(&with_pkl(pkl.clone())).unwrap(),
        &expected("ckpt_dict.expected.json"),
    );
    for cut in 0..pkl.len() {
        let p = &pkl[..cut];
        let _ = pickle::parse(p);
        if cut % 7 == 0 {
            survives(&with_pkl(p.to_vec()));
        }
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for round in 0..3000 {
        let mut p = pkl.clone();
        for _ in 0..rng.gen_range(1..4) {
            let i = rng.gen_range(0..p.len());
            p[i] = if round % 2 == 0 {
                rng.gen()
            } else {
                p[i] ^ (1 << rng.gen_range(0..8))
            };
        }
        survives(&with_pkl(p));
    }
}
