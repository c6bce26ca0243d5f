extern crate std;
use super::*;
use crate::format::database::testing::{build, AlignedBlob};
use crate::format::database::{Entries, Storage};
use crate::kernels::test_rng::Rng;
use std::vec::Vec;

const DIM: usize = 16;
const CONFIG: LocalizerConfig = LocalizerConfig {
    temperature: 0.1,
    likelihood_floor: 0.05,
    uniform_mix: 0.0,
    turn_probability: 0.0,
    report_threshold: 0.9,
};

/// `n` random entries 5 m apart along the x axis, positive radius 10 m.
fn route(n: usize, seed: u32) -> (Vec<f32>, AlignedBlob) {
    let mut rng = Rng(seed);
    let mut desc = std::vec![0.0; n * DIM];
    rng.fill(&mut desc);
    let ids: Vec<u32> = (0..n as u32).collect();
    let pos: Vec<f32> = (0..n).flat_map(|i| [5.0 * i as f32, 0.0]).collect();
    let e = Entries {
        dim: DIM,
        descriptors: &desc,
        place_ids: &ids,
        positions: &pos,
        headings: None,
        radius: 10.0,
    };
    let blob = build(&e, Storage::F32);
    (desc, blob)
}

/// Entry `i`'s descriptor with noise of amplitude `noise`.
fn query(desc: &[f32], i: usize, noise: f32, rng: &mut Rng) -> Vec<f32> {
    desc[i * DIM..(i + 1) * DIM]
        .iter()
        .map(|v| v + noise * rng.f32())
        .collect()
}

fn odometry(distance: f32) -> Option<Motion> {
    Some(Motion::Odometry {
        distance,
        sigma: 0.5,
    })
}

#[test]
fn errors_leave_the_belief_unchanged() {
    let (desc, blob) = route(10, 3);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; 49];
    assert_eq!(
        Localizer::new(db, &mut buf, CONFIG).err(),
        Some(Error::BufferTooSmall)
    );
    let mut buf = std::vec![0.0; Localizer::buffer_len(10)];
    for bad in [
        LocalizerConfig {
            temperature: 0.0,
            ..CONFIG
        },
        LocalizerConfig {
            temperature: f32::NAN,
            ..CONFIG
        },
        LocalizerConfig {
            likelihood_floor: 0.0,
            ..CONFIG
        },
        LocalizerConfig {
            uniform_mix: 1.0,
            ..CONFIG
        },
        LocalizerConfig {
            turn_probability: -0.1,
            ..CONFIG
        },
        LocalizerConfig {
            report_threshold: f32::NAN,
            ..CONFIG
        },
    ] {
        assert_eq!(
            Localizer::new(db, &mut buf, bad).err(),
            Some(Error::InvalidArgument),
            "{bad:?}"
        );
    }
    let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
    let q = query(&desc, 4, 0.0, &mut Rng(1));
    f.step(&q, &mut [], None).unwrap();
    let before: Vec<f32> = f.belief().to_vec();
    for m in [
        Motion::MaxTravel(-1.0),
        Motion::MaxTravel(f32::INFINITY),
        Motion::Odometry {
            distance: 1.0,
            sigma: -1.0,
        },
        Motion::Odometry {
            distance: -1.0,
            sigma: 1.0,
        },
        Motion::Odometry {
            distance: f32::NAN,
            sigma: 1.0,
        },
    ] {
        assert_eq!(f.predict(m), Err(Error::InvalidArgument), "{m:?}");
        assert_eq!(f.step(&q, &mut [], Some(m)), Err(Error::InvalidArgument));
    }
    assert_eq!(
        f.step(&[0.0; DIM - 1], &mut [], odometry(5.0)),
        Err(Error::WrongInputSize)
    );
    assert_eq!(
        f.step(&[f32::NAN; DIM], &mut [], odometry(5.0)),
        Err(Error::NonFiniteInput)
    );
    assert_eq!(
        f.update(&[f32::INFINITY; DIM], &mut []),
        Err(Error::NonFiniteInput)
    );
    assert_eq!(f.belief(), &before[..]);
}

#[test]
fn a_one_entry_database_is_refused() {
    let (_, blob) = route(1, 3);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; Localizer::buffer_len(1)];
    assert_eq!(
        Localizer::new(db, &mut buf, CONFIG).err(),
        Some(Error::InvalidArgument)
    );
}

#[test]
fn predict_moves_each_direction_its_own_way() {
    let (_, blob) = route(50, 4);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; Localizer::buffer_len(50)];
    let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
    // Entry 20 forward and entry 30 backward, half the mass each.
    f.belief.fill(0.0);
    f.belief[20] = 0.5;
    f.belief[50 + 30] = 0.5;
    // 10 m +- 3 m (a box of +- 5.2 m at 5 m spacing: 3 entries).
    f.predict(Motion::Odometry {
        distance: 10.0,
        sigma: 3.0,
    })
    .unwrap();
    let b = f.belief();
    assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    for (i, &v) in b.iter().enumerate() {
        let want = if (21..=23).contains(&i) || (50 + 27..=50 + 29).contains(&i) {
            0.5 / 3.0
        } else {
            0.0
        };
        assert!((v - want).abs() < 1e-6, "{i}: {v}");
    }
    // A box narrower than the spacing lands on the nearest entry; at the
    // end of the route the mass stays on the last entry.
    f.belief.fill(0.0);
    f.belief[20] = 0.25;
    f.belief[48] = 0.75;
    f.predict(Motion::Odometry {
        distance: 11.0,
        sigma: 0.1,
    })
    .unwrap();
    assert!((f.belief()[22] - 0.25).abs() < 1e-7);
    assert!((f.belief()[49] - 0.75).abs() < 1e-7);
    // Unknown travel up to 10 m: entries 20, 21 and 22 forward.
    f.belief.fill(0.0);
    f.belief[20] = 1.0;
    f.predict(Motion::MaxTravel(10.0)).unwrap();
    for i in 20..=22 {
        assert!((f.belief()[i] - 1.0 / 3.0).abs() < 1e-6);
    }
}

#[test]
fn predict_turns_and_mixes() {
    let (_, blob) = route(50, 4);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; Localizer::buffer_len(50)];
    let config = LocalizerConfig {
        turn_probability: 0.1,
        uniform_mix: 0.01,
        ..CONFIG
    };
    let mut f = Localizer::new(db, &mut buf, config).unwrap();
    f.belief.fill(0.0);
    f.belief[7] = 1.0;
    f.predict(Motion::MaxTravel(0.0)).unwrap();
    let mix = 0.01 / 100.0;
    assert!((f.belief()[7] - (0.99 * 0.9 + mix)).abs() < 1e-6);
    assert!((f.belief()[57] - (0.99 * 0.1 + mix)).abs() < 1e-6);
    assert!((f.belief()[8] - mix).abs() < 1e-9);
    assert!((f.belief().iter().sum::<f32>() - 1.0).abs() < 1e-5);
}

#[test]
fn predict_costs_the_same_for_any_reach() {
    // A reach far beyond the map spreads over all of it, in two passes
    // (no window loop that could make it quadratic).
    let (_, blob) = route(200, 4);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; Localizer::buffer_len(200)];
    let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
    f.predict(Motion::Odometry {
        distance: 0.0,
        sigma: 1e30,
    })
    .unwrap();
    let b = f.belief();
    assert!(b.iter().all(|v| v.is_finite() && *v >= 0.0));
    assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    f.predict(Motion::MaxTravel(f32::MAX)).unwrap();
    assert!(f.belief().iter().all(|v| v.is_finite()));
}

#[test]
fn one_frame_moves_the_odds_by_a_bounded_factor() {
    let (desc, blob) = route(40, 5);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; Localizer::buffer_len(40)];
    let mut f = Localizer::new(db, &mut buf, CONFIG).unwrap();
    let q = query(&desc, 10, 0.0, &mut Rng(2));
    f.update(&q, &mut []).unwrap();
    let b = f.belief();
    let (max, min) = b
        .iter()
        .fold((0.0f32, 1.0f32), |(a, z), &v| (a.max(v), z.min(v)));
    assert!(
        max / min <= 1.0 / CONFIG.likelihood_floor + 1e-3,
        "{max} / {min}"
    );
    assert!(b[10] == max && b[50] == max);
}

/// Drives forward one entry (5 m) a step through noisy queries; after
/// `kidnap_at` the robot is carried 100 m ahead without odometry saying so.
/// Returns the filter's hits, the single shots' hits and the frames it took
/// to be right and reported again after the kidnapping.
fn drive(steps: usize, kidnap_at: Option<usize>) -> (usize, usize, Option<usize>) {
    let n = 200;
    let (desc, blob) = route(n, 9);
    let db = Database::from_blob(blob.bytes()).unwrap();
    let mut buf = std::vec![0.0; Localizer::buffer_len(n)];
    let config = LocalizerConfig {
        uniform_mix: 1e-3,
        turn_probability: 1e-3,
        ..CONFIG
    };
    let mut f = Localizer::new(db, &mut buf, config).unwrap();
    let mut rng = Rng(77);
    let (mut single_ok, mut filter_ok, mut recovered) = (0, 0, None);
    for step in 0..steps {
        let jump = kidnap_at.filter(|&k| step >= k).map_or(0, |_| 20);
        let truth = 40 + step + jump;
        let q = query(&desc, truth, 1.2, &mut rng);
        let single = db.top_k::<1>(&q, &mut []).unwrap()[0].index;
        let est = f
            .step(&q, &mut [], (step > 0).then(|| odometry(5.0)).flatten())
            .unwrap();
        assert!((f.belief().iter().sum::<f32>() - 1.0).abs() < 1e-4);
        assert!((0.0..=1.0).contains(&est.confidence));
        assert_eq!(est.entry.place_id, est.index as u32);
        let right = est.index.abs_diff(truth) <= 2;
        single_ok += usize::from(single.abs_diff(truth) <= 2);
        filter_ok += usize::from(right);
        if let Some(k) = kidnap_at {
            if step >= k && recovered.is_none() && right && est.reported {
                recovered = Some(step - k);
            }
        }
        if step >= 8 {
            assert!(est.forward, "step {step}: the robot drives forward");
        }
    }
    (filter_ok, single_ok, recovered)
}

#[test]
fn a_sequence_beats_single_frames() {
    let (filter_ok, single_ok, _) = drive(60, None);
    std::println!("single frame {single_ok}/60, filter {filter_ok}/60");
    assert!(single_ok < 50, "queries too easy for the test: {single_ok}");
    assert!(
        filter_ok >= 55,
        "filter {filter_ok}/60, single {single_ok}/60"
    );
}

#[test]
fn a_kidnapped_robot_is_found_again() {
    let (_, _, recovered) = drive(80, Some(40));
    std::println!("right and reported again {recovered:?} frames after the kidnapping");
    assert!(recovered.is_some_and(|k| k <= 20), "{recovered:?}");
}
