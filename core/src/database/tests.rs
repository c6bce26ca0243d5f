extern crate std;
use super::*;
use crate::format::database::testing::{build, AlignedBlob};
use crate::format::database::Entries;
use crate::kernels::test_rng::Rng;
use std::vec::Vec;

/// `n` random entries of `dim` values, each scaled by a random norm, on
/// a line 10 m apart.
fn random(n: usize, dim: usize, seed: u32) -> (Vec<f32>, Vec<u32>, Vec<f32>) {
    let mut rng = Rng(seed);
    let mut desc = std::vec![0.0; n * dim];
    rng.fill(&mut desc);
    for x in desc.chunks_mut(dim) {
        let s = 0.5 + rng.f32().abs() * 4.0;
        x.iter_mut().for_each(|v| *v *= s);
    }
    let ids = (0..n as u32).map(|i| 1000 + i).collect();
    let pos = (0..n).flat_map(|i| [10.0 * i as f32, 0.0]).collect();
    (desc, ids, pos)
}

fn blob(d: &(Vec<f32>, Vec<u32>, Vec<f32>), dim: usize, storage: Storage) -> AlignedBlob {
    let e = Entries {
        dim,
        descriptors: &d.0,
        place_ids: &d.1,
        positions: &d.2,
        headings: None,
        radius: 15.0,
    };
    build(&e, storage)
}

/// Squared distances by a plain f64 loop, nearest first (stable).
fn brute(desc: &[f32], dim: usize, q: &[f32]) -> Vec<(usize, f64)> {
    let mut d: Vec<(usize, f64)> = desc
        .chunks(dim)
        .map(|x| x.iter().zip(q).map(|(a, b)| ((a - b) as f64).powi(2)).sum())
        .enumerate()
        .collect();
    d.sort_by(|a, b| a.1.total_cmp(&b.1));
    d
}

#[test]
fn confidence_of_indices_past_the_database_is_zero_and_never_panics() {
    let dim = 8;
    let data = random(4, dim, 5);
    let b = blob(&data, dim, Storage::F32);
    let db = Database::from_blob(b.bytes()).unwrap();
    // Entry 0 with entry 3 (30 m away, beyond the 15 m radius) elsewhere.
    let good = [(0, 1.0), (3, 4.0)];
    assert_eq!(db.confidence(&good, 0, 15.0, false), 0.5);
    for bad in [4, usize::MAX / 2 + 1, usize::MAX] {
        assert_eq!(db.confidence(&[(bad, 1.0), (3, 4.0)], 0, 15.0, false), 0.0);
        // Ignored as a candidate elsewhere: the last distance stands in.
        let with_bad = [(0, 1.0), (bad, 2.0), (3, 4.0)];
        assert_eq!(db.confidence(&with_bad, 0, 15.0, false), 0.5);
    }
    assert_eq!(db.confidence(&good, 2, 15.0, false), 0.0);
}

#[test]
fn f32_top_k_is_the_brute_force_order() {
    let dim = 32;
    let data = random(200, dim, 3);
    let b = blob(&data, dim, Storage::F32);
    let db = Database::from_blob(b.bytes()).unwrap();
    assert_eq!(db.scratch_bytes(), 0);
    let mut rng = Rng(99);
    for _ in 0..20 {
        let mut q = std::vec![0.0; dim];
        rng.fill(&mut q);
        let got = db.top_k::<5>(&q, &mut []).unwrap();
        let want = brute(&data.0, dim, &q);
        assert_eq!(got.len(), 5);
        for (m, w) in got.iter().zip(&want) {
            assert_eq!(m.index, w.0);
            assert!((m.distance as f64 - w.1).abs() <= 1e-5 * w.1);
            assert_eq!(m.entry.place_id, 1000 + w.0 as u32);
            assert_eq!(m.entry.position, [10.0 * w.0 as f32, 0.0]);
        }
    }
}

#[test]
fn ties_keep_the_lower_index_first() {
    // Entries 1, 3 and 4 are identical; 0 and 2 are farther.
    let dim = 4;
    let x = [1.0, 2.0, 3.0, 4.0];
    let far = [9.0; 4];
    let desc: Vec<f32> = [far, x, far, x, x].concat();
    let data = (
        desc,
        std::vec![0, 1, 2, 3, 4],
        (0..10).map(|i| i as f32 * 10.0).collect(),
    );
    for storage in [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine] {
        let b = blob(&data, dim, storage);
        let db = Database::from_blob(b.bytes()).unwrap();
        let mut scratch = [0i8; 4];
        let got = db.top_k::<4>(&x, &mut scratch).unwrap();
        let idx: Vec<usize> = got.iter().map(|m| m.index).collect();
        assert_eq!(idx, [1, 3, 4, 0], "{storage:?}");
        // Only two of the three: the later index is dropped.
        let got = db.top_k::<2>(&x, &mut scratch).unwrap();
        assert_eq!(got.iter().map(|m| m.index).collect::<Vec<_>>(), [1, 3]);
        assert!(db.top_k::<0>(&x, &mut scratch).unwrap().is_empty());
    }
}

#[test]
fn fewer_entries_than_k() {
    let dim = 8;
    let data = random(3, dim, 5);
    let b = blob(&data, dim, Storage::F32);
    let db = Database::from_blob(b.bytes()).unwrap();
    let got = db.top_k::<10>(&data.0[..dim], &mut []).unwrap();
    assert_eq!(got.len(), 3);
    assert_eq!(got[0].index, 0);
    assert_eq!(got[0].distance, 0.0);
}

#[test]
fn query_errors() {
    let dim = 8;
    let data = random(10, dim, 5);
    let b = blob(&data, dim, Storage::I8);
    let db = Database::from_blob(b.bytes()).unwrap();
    let q = &data.0[..dim];
    let mut scratch = [0i8; 8];
    assert_eq!(db.scratch_bytes(), 8);
    assert_eq!(
        db.top_k::<3>(&q[..7], &mut scratch).err(),
        Some(Error::WrongInputSize)
    );
    let mut nan = q.to_vec();
    nan[2] = f32::NAN;
    assert_eq!(
        db.top_k::<3>(&nan, &mut scratch).err(),
        Some(Error::NonFiniteInput)
    );
    nan[2] = f32::INFINITY;
    assert_eq!(
        db.top_k::<3>(&nan, &mut scratch).err(),
        Some(Error::NonFiniteInput)
    );
    assert_eq!(
        db.top_k::<3>(q, &mut scratch[..7]).err(),
        Some(Error::BufferTooSmall)
    );
    for r in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        assert_eq!(
            db.top_k_within::<3>(q, &mut scratch, r).err(),
            Some(Error::InvalidArgument)
        );
    }
    assert_eq!(db.entry(10).err(), Some(Error::InvalidArgument));
    let mut out = [0.0; 8];
    assert_eq!(
        db.descriptor(10, &mut out).err(),
        Some(Error::InvalidArgument)
    );
    assert_eq!(
        db.descriptor(0, &mut out[..7]).err(),
        Some(Error::WrongOutputSize)
    );
    db.descriptor(9, &mut out).unwrap();
    assert!(db.top_k::<3>(q, &mut scratch).is_ok());
}

#[test]
fn int8_agrees_with_f32_search() {
    let dim = 64;
    let n = 500;
    let data = random(n, dim, 21);
    let bf = blob(&data, dim, Storage::F32);
    let bi = blob(&data, dim, Storage::I8);
    let bh = blob(&data, dim, Storage::F16);
    let br = blob(&data, dim, Storage::I8Refine);
    let f = Database::from_blob(bf.bytes()).unwrap();
    let i = Database::from_blob(bi.bytes()).unwrap();
    let h = Database::from_blob(bh.bytes()).unwrap();
    let r = Database::from_blob(br.bytes()).unwrap();
    let mut rng = Rng(5);
    let mut scratch = std::vec![0i8; dim];
    let (mut same_i8, mut same_f16, mut same_refine, queries) = (0, 0, 0, 200);
    let (mut worst_rel, mut sum_rel) = (0.0f32, 0.0f32);
    for _ in 0..queries {
        // Queries near an entry (as a revisit), with noise.
        let e = rng.below(n);
        let q: Vec<f32> = data.0[e * dim..(e + 1) * dim]
            .iter()
            .map(|v| v + 0.8 * rng.f32())
            .collect();
        let a = f.top_k::<1>(&q, &mut []).unwrap()[0];
        let b = i.top_k::<1>(&q, &mut scratch).unwrap()[0];
        let c = h.top_k::<1>(&q, &mut []).unwrap()[0];
        let top_refine = r.top_k::<5>(&q, &mut scratch).unwrap();
        let top_f32 = f.top_k::<5>(&q, &mut []).unwrap();
        same_i8 += usize::from(a.index == b.index);
        same_f16 += usize::from(a.index == c.index);
        same_refine += usize::from(
            top_refine
                .iter()
                .map(|m| m.index)
                .eq(top_f32.iter().map(|m| m.index)),
        );
        // The refined distances are within the 16-bit code's rounding
        // of the f32 ones.
        for (m, w) in top_refine.iter().zip(&top_f32) {
            assert!((m.distance - w.distance).abs() <= 1e-3 * w.distance);
        }
        // The int8 distance of the f32 winner is exactly the distance of
        // the dequantized vectors plus the query's own rounding energy.
        let mut d_i8 = 0.0;
        i.for_each_distance(&q, &mut scratch, |k, d| {
            if k == a.index {
                d_i8 = d;
            }
        })
        .unwrap();
        let s_q = crate::format::database::entry_scale(&q);
        let q_hat: Vec<f64> = q
            .iter()
            .map(|&v| f64::from(crate::format::database::quantize_value(v, s_q)) * f64::from(s_q))
            .collect();
        let mut x_hat = std::vec![0.0f32; dim];
        i.descriptor(a.index, &mut x_hat).unwrap();
        let norm = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x * x).sum::<f64>();
        let q_norm = norm(&mut q.iter().map(|&v| f64::from(v)));
        let want = q_norm - norm(&mut q_hat.iter().copied())
            + norm(&mut q_hat.iter().zip(&x_hat).map(|(a, &b)| a - f64::from(b)));
        let scale = q_norm + norm(&mut x_hat.iter().map(|&v| f64::from(v)));
        assert!(
            (f64::from(d_i8) - want).abs() <= 1e-5 * scale,
            "{d_i8} vs {want}"
        );
        let rel = (d_i8 - a.distance).abs() / a.distance;
        worst_rel = worst_rel.max(rel);
        sum_rel += rel;
    }
    std::println!(
        "int8 vs f32: top-1 {same_i8}/{queries}, distance error mean {:.4}, worst {worst_rel:.4}",
        sum_rel / queries as f32
    );
    assert_eq!(same_f16, queries);
    assert_eq!(same_refine, queries, "int8-refine top-5 = f32 top-5");
    assert!(
        same_i8 >= queries * 98 / 100,
        "int8 top-1 agreement {same_i8}/{queries}"
    );
    // Quantization noise: each term of the sum errs by about
    // |x| * scale / sqrt(12); the mean stays within 2 % here.
    assert!(
        sum_rel / (queries as f32) < 0.02,
        "int8 distance error {sum_rel}"
    );
}

#[test]
fn confidence_is_the_second_place_elsewhere_ratio() {
    // Positions: entries 0, 1 at x = 0 and 5 (one place for radius 15),
    // entry 2 at x = 100. Distances from the query: 1, 4, 16.
    let dim = 1;
    let data = (
        std::vec![1.0, 2.0, 4.0],
        std::vec![10, 10, 20],
        std::vec![0.0, 0.0, 5.0, 0.0, 100.0, 0.0],
    );
    let b = blob(&data, dim, Storage::F32);
    let db = Database::from_blob(b.bytes()).unwrap();
    let m = db.top_k::<3>(&[0.0], &mut []).unwrap();
    assert_eq!(
        m.iter().map(|m| m.distance).collect::<Vec<_>>(),
        [1.0, 4.0, 16.0]
    );
    // Best: 1 - sqrt(1 / 16); entry 1 is within the radius, not "elsewhere".
    assert_eq!(m[0].confidence, 0.75);
    assert_eq!(m[1].confidence, 0.5);
    // Entry 2: the better entries lie elsewhere.
    assert_eq!(m[2].confidence, 0.0);
    // With a radius covering everything, nothing is elsewhere: sure.
    let all = db.top_k_within::<3>(&[0.0], &mut [], 1000.0).unwrap();
    assert_eq!(all[0].confidence, 1.0);
    // Truncated to two candidates (none elsewhere): the 2nd distance
    // bounds d_else from below, 1 - sqrt(1 / 4).
    let two = db.top_k::<2>(&[0.0], &mut []).unwrap();
    assert_eq!(two[0].confidence, 0.5);
    assert!(two[0].confidence <= m[0].confidence);
    // One candidate: no bound beyond itself.
    assert_eq!(db.top_k::<1>(&[0.0], &mut []).unwrap()[0].confidence, 0.0);
    // A query that matches a place elsewhere equally well: 0.
    let data = (
        std::vec![1.0, -1.0],
        std::vec![1, 2],
        std::vec![0.0, 0.0, 100.0, 0.0],
    );
    let b = blob(&data, dim, Storage::F32);
    let db = Database::from_blob(b.bytes()).unwrap();
    assert_eq!(db.top_k::<2>(&[0.0], &mut []).unwrap()[0].confidence, 0.0);
    assert_eq!(ratio_confidence(0.0, 0.0), 0.0);
    assert_eq!(ratio_confidence(0.0, 2.0), 1.0);
    assert_eq!(ratio_confidence(1.0, f32::INFINITY), 1.0);
    assert_eq!(ratio_confidence(f32::INFINITY, f32::INFINITY), 0.0);
}

#[test]
fn huge_values_never_give_nan_distances() {
    let dim = 4;
    let max = crate::format::database::MAX_VALUE;
    let data = (
        std::vec![max, -max, max, -max, 0.0, 0.0, 0.0, 1.0],
        std::vec![1, 2],
        std::vec![0.0; 4],
    );
    let mut beyond = data.clone();
    beyond.0[0] = 3e38;
    for storage in [Storage::F32, Storage::I8, Storage::I8Refine] {
        let b = blob(&beyond, dim, storage);
        let err = Database::from_blob(b.bytes()).map(|_| ());
        assert_eq!(err, Err(Error::BadValue), "{storage:?}: a stored 3e38");
        let b = blob(&data, dim, storage);
        let db = Database::from_blob(b.bytes()).unwrap();
        let mut scratch = [0i8; 4];
        db.for_each_distance(&[-3e38, 3e38, -3e38, 3e38], &mut scratch, |_, d| {
            assert!(d >= 0.0, "{d}")
        })
        .unwrap();
        let m = db.top_k::<2>(&[0.0, 0.0, 0.0, 1.0], &mut scratch).unwrap();
        assert_eq!(m[0].index, 1);
    }
}

/// `n` entries of `dim` values that int8-refine storage holds exactly:
/// `2^-5 * (c + r / 256)` with `|c| <= 126`, and one value of each
/// entry `127 * 2^-5` (so the entry's scale is exactly `2^-5`).
fn refine_exact(n: usize, dim: usize, seed: u32) -> (Vec<f32>, Vec<u32>, Vec<f32>) {
    let mut rng = Rng(seed);
    let s = 1.0 / 32.0;
    let mut desc = Vec::with_capacity(n * dim);
    for e in 0..n {
        for j in 0..dim {
            let v = if j == e % dim {
                127.0 * s
            } else {
                let c = (rng.below(253) as i32 - 126) as i8;
                let r = (rng.below(255) as i32 - 127) as i8;
                crate::format::database::refined_value(s, c, r)
            };
            desc.push(v);
        }
    }
    let ids = (0..n as u32).collect();
    let pos = (0..n).flat_map(|i| [100.0 * i as f32, 0.0]).collect();
    (desc, ids, pos)
}

#[test]
fn refine_gives_the_f32_order_on_near_ties_where_int8_flips() {
    let (dim, n) = (32, 300);
    let data = refine_exact(n, dim, 41);
    let bf = blob(&data, dim, Storage::F32);
    let bi = blob(&data, dim, Storage::I8);
    let br = blob(&data, dim, Storage::I8Refine);
    let f = Database::from_blob(bf.bytes()).unwrap();
    let i = Database::from_blob(bi.bytes()).unwrap();
    let r = Database::from_blob(br.bytes()).unwrap();
    // The refined values are the f32 ones, bit for bit.
    let mut out = std::vec![0.0; dim];
    for e in 0..n {
        r.descriptor(e, &mut out).unwrap();
        assert_eq!(&out[..], &data.0[e * dim..(e + 1) * dim]);
    }
    let mut rng = Rng(77);
    let mut scratch = std::vec![0i8; dim];
    let (mut flips, queries) = (0, 300);
    for t in 0..queries {
        // Between entries a and b, nearer to a by a hair: the f32
        // top-1 is a near tie.
        let a = rng.below(n);
        let b = (a + 1 + rng.below(n - 1)) % n;
        let (xa, xb) = (
            &data.0[a * dim..(a + 1) * dim],
            &data.0[b * dim..(b + 1) * dim],
        );
        let w = 0.5 - 1e-4 * (1 + t % 4) as f32;
        let q: Vec<f32> = xa.iter().zip(xb).map(|(p, q)| p + w * (q - p)).collect();
        let want = f.top_k::<5>(&q, &mut []).unwrap();
        let got = r.top_k::<5>(&q, &mut scratch).unwrap();
        // Same entries, same order, same distances (bit for bit: the
        // refined values are the f32 ones, summed in the same order).
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(
                (g.index, g.distance.to_bits()),
                (w.index, w.distance.to_bits())
            );
            assert_eq!(g.entry, w.entry);
        }
        let plain = i.top_k::<1>(&q, &mut scratch).unwrap()[0].index;
        flips += usize::from(plain != want[0].index);
    }
    // Plain int8 does flip such near ties (else the test shows nothing).
    assert!(
        flips >= queries / 20,
        "plain int8 flipped {flips}/{queries}"
    );
    std::println!("near ties: plain int8 flipped {flips}/{queries}, int8-refine 0");
}

#[test]
fn refine_shortlist_lengths() {
    let (dim, n) = (16, 100);
    let data = refine_exact(n, dim, 43);
    let bf = blob(&data, dim, Storage::F32);
    let br = blob(&data, dim, Storage::I8Refine);
    let f = Database::from_blob(bf.bytes()).unwrap();
    let r = Database::from_blob(br.bytes()).unwrap();
    let mut scratch = std::vec![0i8; dim];
    let q = &data.0[5 * dim..6 * dim];
    let want = f.top_k::<8>(q, &mut []).unwrap();
    // R below, equal to and above K, and R = 0 (shortlist of K).
    let a = r
        .top_k_refined_within::<8, 0>(q, &mut scratch, 15.0)
        .unwrap();
    let b = r
        .top_k_refined_within::<8, 8>(q, &mut scratch, 15.0)
        .unwrap();
    let c = r
        .top_k_refined_within::<8, 64>(q, &mut scratch, 15.0)
        .unwrap();
    let d = r
        .top_k_refined_within::<8, 200>(q, &mut scratch, 15.0)
        .unwrap();
    for got in [&a, &b, &c, &d] {
        assert_eq!(got.len(), 8);
        assert_eq!(got[0].index, 5);
        assert_eq!(got[0].distance, 0.0);
    }
    assert!(d.iter().map(|m| m.index).eq(want.iter().map(|m| m.index)));
    // Every entry in the shortlist: nothing else within 15 m, so sure.
    assert_eq!(d[0].confidence, 1.0);
    assert_eq!(c, r.top_k_within::<8>(q, &mut scratch, 15.0).unwrap());
    // Fewer entries than K.
    let all = r.top_k::<128>(q, &mut scratch).unwrap();
    assert_eq!(all.len(), n);
    assert!(all
        .windows(2)
        .all(|w| (w[0].distance, w[0].index) <= (w[1].distance, w[1].index)));
    // R is ignored by the other storages.
    assert_eq!(
        f.top_k_refined_within::<8, 64>(q, &mut [], 15.0).unwrap(),
        f.top_k_within::<8>(q, &mut [], 15.0).unwrap()
    );
}

#[test]
fn exact_distance_and_rerank_errors() {
    let dim = 8;
    let data = random(10, dim, 5);
    let br = blob(&data, dim, Storage::I8Refine);
    let r = Database::from_blob(br.bytes()).unwrap();
    let q = &data.0[..dim];
    assert_eq!(r.scratch_bytes(), dim);
    assert_eq!(r.exact_distance(&q[..7], 0), Err(Error::WrongInputSize));
    assert_eq!(r.exact_distance(q, 10), Err(Error::InvalidArgument));
    assert_eq!(r.exact_distance(q, usize::MAX), Err(Error::InvalidArgument));
    let mut c = [(3, 0.0), (10, 0.0)];
    assert_eq!(r.rerank(q, &mut c), Err(Error::InvalidArgument));
    let mut c = [(3, 0.0), (0, 0.0)];
    let mut nan = q.to_vec();
    nan[1] = f32::NAN;
    assert_eq!(r.rerank(&nan, &mut c), Err(Error::NonFiniteInput));
    assert_eq!(r.rerank(&q[..7], &mut c), Err(Error::WrongInputSize));
    let mut scratch = [0i8; 8];
    assert_eq!(
        r.top_k::<3>(q, &mut scratch[..7]).err(),
        Some(Error::BufferTooSmall)
    );
    assert_eq!(
        r.top_k::<3>(&nan, &mut scratch).err(),
        Some(Error::NonFiniteInput)
    );
    r.rerank(q, &mut c).unwrap();
    assert_eq!(c[0].0, 0);
    assert!(c[0].1 < 1e-6 && c[0].1 < c[1].1);
    // Every storage's exact distance is the f32 distance to its
    // descriptor() values.
    for storage in [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine] {
        let b = blob(&data, dim, storage);
        let db = Database::from_blob(b.bytes()).unwrap();
        let mut x = std::vec![0.0; dim];
        for e in 0..10 {
            db.descriptor(e, &mut x).unwrap();
            let want = crate::kernels::distance::squared_l2(q, &x);
            let got = db.exact_distance(q, e).unwrap();
            assert!(
                (got - want).abs() <= 1e-6 * want.max(1.0),
                "{storage:?} {e}"
            );
        }
    }
}
