//! Int8 blobs against the f32 blobs of the same checkpoints.
//!
//! Calibration uses `extra_*.npy[0..24]`; agreement is measured on the twelve
//! golden inputs, self-retrieval on `extra_*.npy[24..80]` with near-duplicates
//! (`near_*.npy`) and re-captures of one of them.

use host_tests::{distance, golden, image_inputs, norm, point_inputs};
use panoloc::format::Precision;
use weights_tool::{convert, embed_all, AlignedBytes, ConvertOptions, EmbedOptions, ImportOptions};

const OPTS: ImportOptions = host_tests::GOLDEN_OPTS;
const IMAGES: [&str; 4] = [
    "image_resnet.pth.tar",
    "image_scnn.pth.tar",
    "image_ae_resnet.pth.tar",
    "image_ae_spherical.pth.tar",
];
const POINTS: [&str; 2] = ["point_plain.ckpt", "point_ae.ckpt"];
const CALIBRATION: usize = 24;
/// Distinct retrieval inputs: `extra_*.npy[24..80]`.
const DISTINCT: usize = 56;

fn is_image(checkpoint: &str) -> bool {
    checkpoint.starts_with("image")
}

/// The twelve golden inputs of the checkpoint's branch.
fn test_inputs(checkpoint: &str) -> Vec<Vec<f32>> {
    if is_image(checkpoint) {
        image_inputs(&golden("images.npy")).unwrap()
    } else {
        point_inputs(&golden("points.npy")).unwrap()
    }
}

/// The 80 extra inputs: 24 for calibration, 56 for retrieval.
fn extra_inputs(checkpoint: &str) -> Vec<Vec<f32>> {
    if is_image(checkpoint) {
        image_inputs(&golden("extra_images.npy")).unwrap()
    } else {
        point_inputs(&golden("extra_points.npy")).unwrap()
    }
}

/// Sixteen near-duplicates of `extra_*.npy[24]`: places that share 7/8 of
/// their surroundings with it and with each other (one 45-degree sector taken
/// from another place; `generate.py` writes them).
fn near_duplicates(checkpoint: &str) -> Vec<Vec<f32>> {
    if is_image(checkpoint) {
        image_inputs(&golden("near_images.npy")).unwrap()
    } else {
        point_inputs(&golden("near_points.npy")).unwrap()
    }
}

/// Sixteen re-captures of `extra_*.npy[24]`: the same place again, with
/// seeded pixel noise of up to +-3 grey levels or 2 cm of jitter per
/// coordinate.
fn recaptures(checkpoint: &str) -> Vec<Vec<f32>> {
    let mut seed = 0x9E37_79B9_7F4A_7C15u64;
    let mut noise = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
    };
    if is_image(checkpoint) {
        let (shape, rgb) = host_tests::read_u8(&golden("extra_images.npy")).unwrap();
        let (h, w) = (shape[1], shape[2]);
        let base = &rgb[CALIBRATION * h * w * 3..(CALIBRATION + 1) * h * w * 3];
        (0..16)
            .map(|_| {
                let px: Vec<u8> = base
                    .iter()
                    .map(|&v| (v as f32 + 3.0 * noise()).round().clamp(0.0, 255.0) as u8)
                    .collect();
                weights_tool::io::inputs::normalize_rgb(
                    &px,
                    h,
                    w,
                    &weights_tool::io::inputs::REFERENCE_NORMALISATION,
                )
            })
            .collect()
    } else {
        let base = extra_inputs(checkpoint).swap_remove(CALIBRATION);
        (0..16)
            .map(|_| base.iter().map(|&v| v + 0.02 * noise()).collect())
            .collect()
    }
}

/// The retrieval database: the 56 distinct retrieval inputs, then `more`.
fn database(checkpoint: &str, more: Vec<Vec<f32>>) -> Vec<Vec<f32>> {
    let mut inputs = extra_inputs(checkpoint).split_off(CALIBRATION);
    inputs.extend(more);
    inputs
}

/// Mean over `inputs` of the distance from each f32 descriptor to the
/// nearest other one, divided by its norm: how far apart the int8 error must
/// stay for retrieval to work.
fn separation(fblob: &AlignedBytes, inputs: &[Vec<f32>]) -> f32 {
    let f = embed_all(fblob, inputs, &EmbedOptions::default()).unwrap();
    let d = f.len() / inputs.len();
    let all: Vec<&[f32]> = f.chunks_exact(d).collect();
    let nearest = |i: usize| {
        all.iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, b)| distance(all[i], b))
            .fold(f32::INFINITY, f32::min)
    };
    (0..all.len())
        .map(|i| nearest(i) / norm(all[i]))
        .sum::<f32>()
        / all.len() as f32
}

/// The f32 and int8 blobs of `checkpoint`; with `u8_input`, the int8 blob
/// takes raw RGB.
fn blobs(checkpoint: &str, u8_input: bool) -> (AlignedBytes, AlignedBytes) {
    let calib = &extra_inputs(checkpoint)[..CALIBRATION];
    let (f, _, _) = convert(
        &golden(checkpoint),
        &ConvertOptions::float(OPTS, Precision::F32),
    )
    .unwrap();
    let (q, _, _) = convert(
        &golden(checkpoint),
        &ConvertOptions {
            u8_input,
            ..ConvertOptions::int8(OPTS, calib)
        },
    )
    .unwrap();
    (AlignedBytes::new(&f), AlignedBytes::new(&q))
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>() / (norm(a) * norm(b))
}

/// Cosine similarity (mean, min) and largest relative L2 error of the int8
/// descriptors (of a u8-input blob given the same pixels with `u8_input`)
/// against the f32 ones on the twelve golden inputs.
fn agreement(checkpoint: &str, u8_input: bool) -> (f32, f32, f32) {
    let inputs = test_inputs(checkpoint);
    let (fblob, qblob) = blobs(checkpoint, u8_input);
    let f = embed_all(&fblob, &inputs, &EmbedOptions::default()).unwrap();
    let q = embed_all(&qblob, &inputs, &EmbedOptions::default()).unwrap();
    let d = f.len() / inputs.len();
    let pairs = || f.chunks_exact(d).zip(q.chunks_exact(d));
    let cos: Vec<f32> = pairs().map(|(a, b)| cosine(a, b)).collect();
    let rel = pairs()
        .map(|(a, b)| distance(a, b) / norm(a))
        .fold(0.0, f32::max);
    let mean = cos.iter().sum::<f32>() / cos.len() as f32;
    let min = cos.iter().copied().fold(1.0, f32::min);
    let input = if u8_input { "u8" } else { "f32" };
    println!("{checkpoint} ({input} input): int8 {} B vs f32 {} B; cosine mean {mean:.4} min {min:.4}; max relative L2 {rel:.3}", qblob.bytes().len(), fblob.bytes().len());
    (mean, min, rel)
}

/// For each query descriptor (`queries`, `d` floats each), the index of the
/// nearest database entry (`db`, Euclidean, as the reference evaluates).
fn nearest_entries(db: &[f32], queries: &[f32], d: usize) -> Vec<usize> {
    queries
        .chunks_exact(d)
        .map(|q| {
            db.chunks_exact(d)
                .map(|e| distance(q, e))
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map_or(usize::MAX, |(j, _)| j)
        })
        .collect()
}

/// Fraction of `range` whose query finds its own entry first.
fn own_entry_rate(nearest: &[usize], range: std::ops::Range<usize>) -> f32 {
    let n = range.len();
    range.filter(|&i| nearest[i] == i).count() as f32 / n as f32
}

/// The same checkpoint and calibration give the same blob, and the same int8
/// blob gives bit-identical descriptors on every run.
#[test]
fn int8_is_deterministic() {
    for checkpoint in [IMAGES[3], POINTS[1]] {
        let inputs = test_inputs(checkpoint);
        let calib = &extra_inputs(checkpoint)[..CALIBRATION];
        let blob = convert(&golden(checkpoint), &ConvertOptions::int8(OPTS, calib))
            .unwrap()
            .0;
        assert_eq!(
            blob,
            convert(&golden(checkpoint), &ConvertOptions::int8(OPTS, calib))
                .unwrap()
                .0,
            "{checkpoint}: conversion differs"
        );
        let blob = AlignedBytes::new(&blob);
        let first = embed_all(&blob, &inputs, &EmbedOptions::default()).unwrap();
        let second = embed_all(&blob, &inputs, &EmbedOptions::default()).unwrap();
        assert!(
            first
                .iter()
                .zip(&second)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{checkpoint}: runs differ"
        );
        assert!(first.iter().all(|v| v.is_finite()));
    }
}

/// A u8-input image blob takes raw RGB (normalisation folded into the stem,
/// padding reading each channel's real zero) and refuses float input; its
/// accuracy is checked by `int8_images_agree_with_f32`.
#[test]
fn int8_u8_input_blob_takes_raw_rgb() {
    for checkpoint in [IMAGES[0], IMAGES[3]] {
        let calib = &extra_inputs(checkpoint)[..CALIBRATION];
        let (blob, _, _) = convert(
            &golden(checkpoint),
            &ConvertOptions {
                u8_input: true,
                ..ConvertOptions::int8(OPTS, calib)
            },
        )
        .unwrap();
        let blob = AlignedBytes::new(&blob);
        let model = panoloc::Model::from_blob(blob.bytes()).unwrap();
        assert!(model.header().u8_input);
        let input = &test_inputs(checkpoint)[0];
        let (mut arena, mut out) = (
            vec![0u8; model.arena_bytes()],
            vec![0.0; model.descriptor_len()],
        );
        assert_eq!(
            model.embed_image(input, &mut arena, &mut out),
            Err(panoloc::Error::WrongInputType)
        );
        let rgb = weights_tool::io::inputs::denormalize_rgb(
            input,
            &weights_tool::io::inputs::REFERENCE_NORMALISATION,
        );
        model.embed_image_u8(&rgb, &mut arena, &mut out).unwrap();
        assert!(out.iter().all(|v| v.is_finite()));
        assert_eq!(
            model.embed_image_u8(&rgb[1..], &mut arena, &mut out),
            Err(panoloc::Error::WrongInputSize)
        );
    }
}

/// Int8 descriptors point the same way as the f32 ones (cosine > 0.75 for
/// every input): a broken int8 op gives unrelated descriptors. A sanity floor
/// only; the accuracy target is `int8_*_agree_with_f32`.
#[test]
fn int8_descriptors_follow_f32() {
    for checkpoint in IMAGES.iter().chain(&POINTS) {
        let (_, min, _) = agreement(checkpoint, false);
        assert!(min > 0.75, "{checkpoint}: min cosine {min}");
    }
}

/// The int8 issue's agreement target for the point branch: cosine mean
/// >= 0.99 and min >= 0.98 against f32.
#[test]
fn int8_points_agree_with_f32() {
    for checkpoint in POINTS {
        let (mean, min, _) = agreement(checkpoint, false);
        assert!(
            mean >= 0.99 && min >= 0.98,
            "{checkpoint}: cosine mean {mean} min {min}"
        );
    }
}

/// The same target for the image branch, with float input and with raw RGB.
#[test]
fn int8_images_agree_with_f32() {
    let mut failed = Vec::new();
    for checkpoint in IMAGES {
        for u8_input in [false, true] {
            let (mean, min, _) = agreement(checkpoint, u8_input);
            if mean < 0.99 || min < 0.98 {
                failed.push(format!(
                    "{checkpoint} (u8 input {u8_input}): cosine mean {mean} min {min}"
                ));
            }
        }
    }
    assert!(failed.is_empty(), "{failed:?}");
}

/// Each int8 query finds its own entry first in >= 99 % of cases, for every
/// variant, in a database of f32 descriptors of 72 inputs: 56 distinct places
/// and 16 near-duplicates of one of them (places sharing 7/8 of their
/// surroundings: the hard case).
#[test]
fn int8_queries_retrieve_themselves() {
    let mut failed = Vec::new();
    for checkpoint in IMAGES.iter().chain(&POINTS) {
        let (fblob, qblob) = blobs(checkpoint, false);
        let near = near_duplicates(checkpoint);
        let gap = separation(&fblob, &near);
        let inputs = database(checkpoint, near);
        let db = embed_all(&fblob, &inputs, &EmbedOptions::default()).unwrap();
        let d = db.len() / inputs.len();
        let nearest = nearest_entries(
            &db,
            &embed_all(&qblob, &inputs, &EmbedOptions::default()).unwrap(),
            d,
        );
        let distinct = own_entry_rate(&nearest, 0..DISTINCT);
        let near = own_entry_rate(&nearest, DISTINCT..inputs.len());
        println!(
            "{checkpoint}: int8 self-retrieval {:.1} % of 56 distinct inputs, {:.1} % of 16 \
             near-duplicates (f32 nearest-other distance / norm among them {gap:.4})",
            100.0 * distinct,
            100.0 * near
        );
        if distinct < 0.99 || near < 0.99 {
            failed.push(format!(
                "{checkpoint}: distinct {distinct}, near-duplicates {near}"
            ));
        }
    }
    assert!(failed.is_empty(), "{failed:?}");
}

/// A re-capture of a place (the same frame with sensor noise) retrieves that
/// place: the int8 query's nearest f32 entry is the place or one of its
/// re-captures in >= 99 % of cases. Which re-capture comes first is printed,
/// for int8 and f16, not asserted: the f32 descriptors of re-captures are
/// closer together than a reduced precision can resolve (see the note).
#[test]
fn int8_recaptures_find_their_place() {
    let mut failed = Vec::new();
    for checkpoint in IMAGES.iter().chain(&POINTS) {
        let (fblob, qblob) = blobs(checkpoint, false);
        let (hblob, _, _) = convert(
            &golden(checkpoint),
            &ConvertOptions::float(OPTS, Precision::F16),
        )
        .unwrap();
        let again = recaptures(checkpoint);
        let gap = separation(&fblob, &again);
        let inputs = database(checkpoint, again);
        let db = embed_all(&fblob, &inputs, &EmbedOptions::default()).unwrap();
        let d = db.len() / inputs.len();
        let nearest = nearest_entries(
            &db,
            &embed_all(&qblob, &inputs, &EmbedOptions::default()).unwrap(),
            d,
        );
        // the place itself is the first of the distinct inputs
        let recaptured = DISTINCT..inputs.len();
        let same_place = recaptured
            .clone()
            .filter(|&i| nearest[i] == 0 || nearest[i] >= DISTINCT)
            .count() as f32
            / recaptured.len() as f32;
        let f16 = embed_all(
            &AlignedBytes::new(&hblob),
            &inputs,
            &EmbedOptions::default(),
        )
        .unwrap();
        let f16 = nearest_entries(&db, &f16, d);
        println!(
            "{checkpoint}: re-captures retrieve their place {:.1} %; own re-capture first: int8 \
             {:.1} %, f16 {:.1} % (f32 nearest-other distance / norm among them {gap:.4})",
            100.0 * same_place,
            100.0 * own_entry_rate(&nearest, recaptured.clone()),
            100.0 * own_entry_rate(&f16, recaptured)
        );
        if same_place < 0.99 {
            failed.push(format!("{checkpoint}: {same_place}"));
        }
    }
    assert!(failed.is_empty(), "{failed:?}");
}
