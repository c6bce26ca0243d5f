//! Every variant of `panoloc::Error`, each produced once through the public
//! API from a small converted blob (the exhaustive corruption tests are in
//! `blob_validation.rs`). `Unsupported` (a big-endian CPU) is produced only
//! when the tests run on such a target, e.g. under
//! `cargo miri test --target s390x-unknown-linux-gnu`.

use host_tests::blob_edit::{find_op, get, op_word, put, sections, with_crc};
use panoloc::format::{self, field, HEADER_BYTES};
use panoloc::{Error, Model};
use weights_tool::{convert, AlignedBytes, ConvertOptions, ImportOptions};

const OPTS: ImportOptions = host_tests::GOLDEN_OPTS;

fn golden(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(name)
}

fn blob(name: &str) -> Vec<u8> {
    convert(
        &golden(name),
        &ConvertOptions::float(OPTS, format::Precision::F32),
    )
    .unwrap()
    .0
}

/// Sets a little-endian word and fixes the checksum.
fn patch(mut b: Vec<u8>, at: usize, v: u32) -> Vec<u8> {
    put(&mut b, at, v);
    with_crc(b)
}

fn load(b: &[u8]) -> Result<(), Error> {
    Model::from_blob(AlignedBytes::new(b).bytes()).map(|_| ())
}

#[test]
fn blob_validation_errors() {
    let b = blob("image_scnn.pth.tar");
    assert_eq!(load(&b), Ok(()));
    assert_eq!(load(&b[..40]), Err(Error::Truncated));
    let mut m = b.clone();
    m[0] ^= 1;
    assert_eq!(load(&m), Err(Error::BadMagic));
    assert_eq!(
        load(&patch(b.clone(), field::VERSION, 99)),
        Err(Error::UnsupportedVersion)
    );
    let mut long = b.clone();
    long.extend([0; 16]);
    assert_eq!(load(&long), Err(Error::LengthMismatch));
    let mut flipped = b.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 0x40;
    assert_eq!(load(&flipped), Err(Error::BadChecksum));
    assert_eq!(
        load(&patch(b.clone(), field::BRANCH, 7)),
        Err(Error::BadHeader)
    );
    // Section 1 starting inside the header.
    assert_eq!(
        load(&patch(b.clone(), HEADER_BYTES + 16 + 4, 16)),
        Err(Error::BadSection)
    );
    assert_eq!(
        load(&patch(b.clone(), op_word(&b, 0, 0), 0xFFFF)),
        Err(Error::BadGraph)
    );
    // The stem's nearest-neighbour rows table: a row index far outside the image.
    let rows = get(&b, op_word(&b, 0, 13)) as usize;
    let rows_at = get(&b, HEADER_BYTES + 16 * rows + 4) as usize;
    assert_eq!(
        load(&patch(b.clone(), rows_at, 0x7FFF_FFFF)),
        Err(Error::BadTable)
    );
    let aligned = AlignedBytes::new(&[&[0u8][..], &b].concat());
    assert_eq!(
        Model::from_blob(&aligned.bytes()[1..]).map(|_| ()),
        Err(Error::Misaligned)
    );
}

#[test]
#[cfg(target_endian = "big")]
fn big_endian_targets_are_unsupported() {
    let b = blob("image_scnn.pth.tar");
    assert_eq!(load(&b), Err(Error::Unsupported));
}

#[test]
fn inference_errors() {
    let image = AlignedBytes::new(&blob("image_resnet.pth.tar"));
    let m = Model::from_blob(image.bytes()).unwrap();
    let input = vec![0.1f32; 3 * 64 * 128];
    let mut arena = vec![0u8; m.arena_bytes()];
    let mut out = vec![0.0; m.descriptor_len()];
    m.embed_image(&input, &mut arena, &mut out).unwrap();
    assert_eq!(
        m.embed_image(&input[1..], &mut arena, &mut out),
        Err(Error::WrongInputSize)
    );
    assert_eq!(
        m.embed_image(&input, &mut arena, &mut out[1..]),
        Err(Error::WrongOutputSize)
    );
    let mut nan = input.clone();
    nan[5] = f32::NAN;
    assert_eq!(
        m.embed_image(&nan, &mut arena, &mut out),
        Err(Error::NonFiniteInput)
    );
    // Finite constants too large for f32 arithmetic (every NetVLAD centroid
    // f32::MAX): the residual sums overflow and the descriptor is NaN.
    let mut huge = blob("image_resnet.pth.tar");
    let netvlad = find_op(&huge, |r| r[0] == panoloc::graph::opcode::NETVLAD);
    let centroids = sections(&huge)[get(&huge, op_word(&huge, netvlad, 13)) as usize];
    for i in 0..centroids.elems {
        put(&mut huge, centroids.offset + 4 * i, f32::MAX.to_bits());
    }
    let huge = AlignedBytes::new(&with_crc(huge));
    let overflowing = Model::from_blob(huge.bytes()).unwrap();
    assert_eq!(
        overflowing.embed_image(&input, &mut arena, &mut out),
        Err(Error::NonFiniteOutput)
    );
    let mut small = vec![0u8; m.arena_bytes() / 2];
    assert_eq!(
        m.embed_image(&input, &mut small, &mut out),
        Err(Error::ArenaTooSmall)
    );
    assert_eq!(
        m.embed_points(&vec![0.0; 512 * 3], &mut arena, &mut out),
        Err(Error::WrongBranch)
    );
    // A float blob normalises u8 pixels with the mean and std it stores,
    // exactly as the host does.
    let rgb: Vec<u8> = (0..3 * 64 * 128).map(|i| (i * 37 % 256) as u8).collect();
    let norm = m.normalisation().unwrap();
    assert_eq!(norm, weights_tool::io::inputs::REFERENCE_NORMALISATION);
    let mut from_u8 = vec![0.0; m.descriptor_len()];
    m.embed_image_u8(&rgb, &mut arena, &mut from_u8).unwrap();
    let chw = weights_tool::io::inputs::normalize_rgb(&rgb, 64, 128, &norm);
    m.embed_image(&chw, &mut arena, &mut out).unwrap();
    assert_eq!(from_u8, out);
    // A version-2 float blob records no normalisation: it takes f32 only.
    let v2 = patch(
        patch(blob("image_resnet.pth.tar"), field::NORM_SECTION, 0),
        field::VERSION,
        2,
    );
    let v2 = AlignedBytes::new(&v2);
    let old = Model::from_blob(v2.bytes()).unwrap();
    assert_eq!(old.normalisation(), None);
    assert_eq!(
        old.embed_image_u8(&rgb, &mut arena, &mut out),
        Err(Error::WrongInputType)
    );
}

/// The image normalisation section (format version 3): a std of 0, a NaN
/// or infinite value is `BadValue`; a missing or misplaced section, or one
/// in a point blob or an older version, is `BadHeader`.
#[test]
fn normalisation_section_errors() {
    let b = blob("image_resnet.pth.tar");
    assert_eq!(get(&b, field::VERSION), format::VERSION);
    let index = get(&b, field::NORM_SECTION) as usize;
    assert!(index > 0);
    let entry = HEADER_BYTES + index * format::SECTION_ENTRY_BYTES;
    assert_eq!(get(&b, entry), format::DType::F32.code());
    assert_eq!(get(&b, entry + 12), 6);
    let data = get(&b, entry + 4) as usize;
    for (what, at, v) in [
        ("std 0", 3, 0.0f32),
        ("std negative", 5, -0.3),
        ("mean NaN", 1, f32::NAN),
        ("std infinite", 4, f32::INFINITY),
    ] {
        let m = patch(b.clone(), data + 4 * at, v.to_bits());
        assert_eq!(load(&m), Err(Error::BadValue), "{what}");
    }
    assert_eq!(
        load(&patch(b.clone(), field::NORM_SECTION, 0)),
        Err(Error::BadHeader),
        "a version-3 image blob without normalisation"
    );
    let count = get(&b, field::SECTION_COUNT);
    for bad in [count, u32::MAX] {
        assert_eq!(
            load(&patch(b.clone(), field::NORM_SECTION, bad)),
            Err(Error::BadHeader),
            "section {bad}"
        );
    }
    // Section 1 holds a layer's weights, not 6 floats.
    assert_eq!(
        load(&patch(b.clone(), field::NORM_SECTION, 1)),
        Err(Error::BadHeader)
    );
    assert_eq!(
        load(&patch(b.clone(), field::VERSION, 2)),
        Err(Error::BadHeader),
        "a normalisation in a version-2 blob"
    );
    let points = blob("point_plain.ckpt");
    assert_eq!(get(&points, field::NORM_SECTION), 0);
    assert_eq!(
        load(&patch(points, field::NORM_SECTION, 1)),
        Err(Error::BadHeader)
    );
}

/// The database loader's variants for an int8-refine blob (format v2):
/// each new field's error through the public API.
#[test]
fn int8_refine_database_errors() {
    use panoloc::format::database::{self as db, field as dbf, section, Storage};
    use weights_tool::db::blob::{build_blob, DatabaseEntries};
    let (n, dim) = (4, 8);
    let entries = DatabaseEntries {
        dim,
        descriptors: (0..n * dim).map(|i| (i % 5) as f32 - 2.25).collect(),
        place_ids: (0..n as u32).collect(),
        positions: (0..n).map(|i| [i as f32, 0.0]).collect(),
        headings: None,
    };
    let b = build_blob(&entries, Storage::I8Refine, 20.0)
        .unwrap()
        .bytes()
        .to_vec();
    let open = |b: &[u8]| {
        panoloc::Database::from_blob(AlignedBytes::new(b).bytes())
            .map(|d| (d.storage(), d.header().version))
    };
    let patch = |b: Vec<u8>, at: usize, v: u32| {
        let mut b = b;
        b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        let crc = format::crc32_skipping(&b, dbf::CRC);
        b[dbf::CRC..dbf::CRC + 4].copy_from_slice(&crc.to_le_bytes());
        b
    };
    assert_eq!(open(&b), Ok((Storage::I8Refine, 2)));
    // Version 1 has no int8-refine; versions past 2 are unknown.
    assert_eq!(
        open(&patch(b.clone(), dbf::VERSION, 1)),
        Err(Error::BadHeader)
    );
    assert_eq!(
        open(&patch(b.clone(), dbf::VERSION, db::VERSION + 1)),
        Err(Error::UnsupportedVersion)
    );
    // Six sections for int8-refine, five otherwise.
    assert_eq!(
        open(&patch(b.clone(), dbf::SECTION_COUNT, 5)),
        Err(Error::BadHeader)
    );
    assert_eq!(
        open(&patch(b.clone(), dbf::STORAGE, Storage::I8.code())),
        Err(Error::BadHeader)
    );
    // The residual section: element count and dtype.
    let entry = db::HEADER_BYTES + section::RESIDUALS * 16;
    assert_eq!(
        open(&patch(b.clone(), entry + 12, (n * dim - 1) as u32)),
        Err(Error::BadSection)
    );
    assert_eq!(
        open(&patch(b.clone(), entry, format::DType::U16.code())),
        Err(Error::BadSection)
    );
    // Truncated and corrupt blobs.
    assert_eq!(open(&b[..b.len() - 1]), Err(Error::Truncated));
    let mut flipped = b.clone();
    *flipped.last_mut().unwrap() ^= 1;
    assert_eq!(open(&flipped), Err(Error::BadChecksum));
    // A query of the wrong length, and a re-rank past the end.
    let blob = AlignedBytes::new(&b);
    let d = panoloc::Database::from_blob(blob.bytes()).unwrap();
    let mut scratch = vec![0i8; d.scratch_bytes()];
    assert_eq!(
        d.top_k::<2>(&[0.0; 7], &mut scratch).err(),
        Some(Error::WrongInputSize)
    );
    assert_eq!(
        d.rerank(&[0.0; 8], &mut [(n, 0.0)]),
        Err(Error::InvalidArgument)
    );
}
