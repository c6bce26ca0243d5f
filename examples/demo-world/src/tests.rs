//! World-level tests: determinism, sub-map contract, image sanity, data-set files.

use super::*;
use crate::dataset::poses_csv;

fn world() -> World {
    World::generate(&WorldConfig::default())
}

/// A cheap configuration for tests that write many places.
fn small() -> WorldConfig {
    let mut c = WorldConfig {
        image_height: 16,
        image_width: 32,
        supersample: 1,
        points: 64,
        ..WorldConfig::default()
    };
    c.lidar.azimuth_steps = 128;
    c.lidar.beams = 8;
    c
}

fn mean_abs_diff(a: &RgbImage, b: &RgbImage) -> f64 {
    let s: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y) as u64)
        .sum();
    s as f64 / a.as_raw().len() as f64
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let (a, b) = (world(), world());
    let c = World::generate(&WorldConfig {
        seed: 2,
        ..WorldConfig::default()
    });
    for id in [0usize, 333, 700, 1200] {
        let (pa, pb, pc) = (a.poses()[id], b.poses()[id], c.poses()[id]);
        assert_eq!(pa, pb);
        assert_eq!(
            a.render_image(&pa).as_raw(),
            b.render_image(&pb).as_raw(),
            "image {id}"
        );
        assert_ne!(
            a.render_image(&pa).as_raw(),
            c.render_image(&pc).as_raw(),
            "image {id}"
        );
    }
    for id in [10usize, 800] {
        let (pa, pb, pc) = (a.poses()[id], b.poses()[id], c.poses()[id]);
        let sa = submap::to_bin(&a.submap(&pa));
        assert_eq!(sa, submap::to_bin(&b.submap(&pb)), "sub-map {id}");
        assert_ne!(sa, submap::to_bin(&c.submap(&pc)), "sub-map {id}");
    }
}

#[test]
fn poses_cover_the_route_and_the_held_out_region() {
    let w = world();
    let counts: Vec<usize> = w
        .config()
        .traversals()
        .into_iter()
        .map(|t| w.poses_of(t).len())
        .collect();
    assert!(
        counts.iter().all(|&n| (350..=500).contains(&n)),
        "{counts:?}"
    );
    assert!((1200..=1500).contains(&w.poses().len()));
    for (i, p) in w.poses().iter().enumerate() {
        assert_eq!(p.id as usize, i);
        assert!(p.heading > -PI && p.heading <= PI);
    }
    let map = w.poses_of(Traversal::Map);
    let test = map.iter().filter(|p| p.split == Split::Test).count() as f32 / map.len() as f32;
    assert!((0.25..=0.30).contains(&test), "held-out fraction {test}");
    // One connected stretch: train poses, then test poses to the end.
    let first = map.iter().position(|p| p.split == Split::Test).unwrap();
    assert!(map[first..].iter().all(|p| p.split == Split::Test));
    // Query drives: off the map drive laterally by at most a few metres, never on a map pose.
    for t in [Traversal::Query(1), Traversal::Query(2)] {
        let mut max_off: f32 = 0.0;
        for q in w.poses_of(t) {
            let d = map
                .iter()
                .map(|m| ((m.x - q.x).powi(2) + (m.y - q.y).powi(2)).sqrt())
                .fold(f32::MAX, f32::min);
            assert!(
                d > 0.3 && d < 3.5,
                "{t:?} pose {} is {d} m from the map drive",
                q.id
            );
            max_off = max_off.max(d);
        }
        assert!(
            max_off > 1.5,
            "{t:?} hardly moves off the map drive: {max_off}"
        );
    }
}

#[test]
fn submaps_have_n_points_within_bounds_and_no_ground() {
    let w = world();
    for id in [5usize, 250, 470, 1000] {
        let pose = w.poses()[id];
        let pts = w.submap(&pose);
        assert_eq!(pts.len(), w.config().points);
        assert!(
            pts.iter().all(|p| p[..3].iter().all(|v| v.abs() <= 1.5)),
            "pose {id} out of bounds"
        );
        assert!(pts.iter().all(|p| (0.0..=1.0).contains(&p[3])));
        let mean: Vec<f32> = (0..3)
            .map(|k| pts.iter().map(|p| p[k]).sum::<f32>() / pts.len() as f32)
            .collect();
        assert!(mean.iter().all(|m| m.abs() < 1e-4), "not centred: {mean:?}");
        // With the ground in, about half the points would lie in the lowest 10 cm.
        let low = pts.iter().map(|p| p[2]).fold(f32::MAX, f32::min);
        let near_low = pts.iter().filter(|p| p[2] < low + 0.1 / 20.0).count();
        assert!(
            near_low * 10 < pts.len(),
            "pose {id}: {near_low} points in the lowest 10 cm"
        );
        // Enough distinct points: the area is not degenerate.
        let mut distinct: Vec<[u32; 3]> = pts
            .iter()
            .map(|p| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])
            .collect();
        distinct.sort_unstable();
        distinct.dedup();
        assert!(
            distinct.len() > 300,
            "pose {id}: {} distinct points",
            distinct.len()
        );
    }
    let raw = w.scan(&w.poses()[5]);
    assert!(
        raw.iter().filter(|p| p[2] < 0.25).count() > raw.len() / 4,
        "scans do see the ground"
    );
}

#[test]
fn images_show_sky_above_and_ground_below() {
    let w = world();
    for id in [0usize, 600, 1100] {
        let img = w.render_image(&w.poses()[id]);
        assert_eq!((img.height(), img.width()), (64, 128));
        let top = img.get_pixel(10, 0).0;
        assert!(top[2] > top[0], "sky is bluish or grey-blue: {top:?}");
        let bottom = img.get_pixel(10, 63).0;
        assert!(bottom.iter().all(|&v| v < 140), "road below: {bottom:?}");
        let n = img.as_raw().len() as f64;
        let mean = img.as_raw().iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = img
            .as_raw()
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!(var > 400.0, "image {id} nearly constant (variance {var})");
    }
}

#[test]
fn query_images_look_more_like_the_same_place_than_far_places() {
    let w = world();
    let map = w.poses_of(Traversal::Map);
    let query = w.poses_of(Traversal::Query(2));
    let (mut wins, mut near_sum, mut far_sum) = (0, 0.0, 0.0);
    let picks = [20usize, 70, 120, 170, 220, 270, 320, 370, 420];
    for &i in &picks {
        let q = query[i];
        let near = map
            .iter()
            .min_by(|a, b| (a.s - q.s).abs().total_cmp(&(b.s - q.s).abs()))
            .unwrap();
        let far = map[(i + map.len() / 2) % map.len()];
        assert!(((far.x - q.x).powi(2) + (far.y - q.y).powi(2)).sqrt() > 40.0);
        let qi = w.render_image(&q);
        let (dn, df) = (
            mean_abs_diff(&qi, &w.render_image(near)),
            mean_abs_diff(&qi, &w.render_image(&far)),
        );
        wins += (dn < df) as usize;
        near_sum += dn;
        far_sum += df;
    }
    assert!(
        wins >= picks.len() - 2 && near_sum < far_sum,
        "{wins} of {}: {near_sum} vs {far_sum}",
        picks.len()
    );
}

#[test]
fn poses_csv_has_the_contract_format() {
    let w = world();
    let all: Vec<&Pose> = w.poses().iter().collect();
    let csv = poses_csv(&all);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("id,x,y,heading,traversal,split,odometry_m")
    );
    let mut n = 0;
    for (i, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!(f.len(), 7, "{line}");
        assert_eq!(f[0], i.to_string());
        for v in &f[1..4] {
            v.parse::<f64>().unwrap_or_else(|_| panic!("{line}"));
        }
        assert!(Traversal::from_name(f[4]).is_some(), "{line}");
        assert!(f[5] == "train" || f[5] == "test", "{line}");
        assert!(f[6].parse::<f64>().is_ok_and(|d| d >= 0.0), "{line}");
        n += 1;
    }
    assert_eq!(n, w.poses().len());
}

#[test]
fn dataset_files_match_poses_and_do_not_depend_on_threads() {
    let w = World::generate(&small());
    let filter = PoseFilter {
        split: Some(Split::Test),
        traversals: vec![Traversal::Query(1)],
    };
    let write = |threads: usize| {
        let dir = tempfile::tempdir().unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let summary = pool
            .install(|| write_dataset(&w, dir.path(), &filter))
            .unwrap();
        (dir, summary)
    };
    let (one, summary) = write(1);
    let (two, _) = write(2);
    assert_eq!(summary.total(), summary.of(Traversal::Query(1)));
    let csv = std::fs::read_to_string(one.path().join("poses.csv")).unwrap();
    let ids: Vec<u32> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(ids.len(), summary.total());
    assert!(ids
        .iter()
        .all(|&id| w.poses()[id as usize].split == Split::Test));
    for id in &ids {
        for file in [format!("images/{id}.png"), format!("submaps/{id}.bin")] {
            let a = std::fs::read(one.path().join(&file)).unwrap();
            assert_eq!(a, std::fs::read(two.path().join(&file)).unwrap(), "{file}");
        }
        let bin = std::fs::read(one.path().join(format!("submaps/{id}.bin"))).unwrap();
        assert_eq!(bin.len(), 64 * 16);
        let img = image::open(one.path().join(format!("images/{id}.png"))).unwrap();
        assert_eq!((img.height(), img.width()), (16, 32));
        assert!(matches!(img, image::DynamicImage::ImageRgb8(_)));
    }
    // The lazily computed sub-maps equal the ones written from shared scans (the held-out
    // stretch has a turn, where a query drive's sources reach past the cut).
    for &id in &ids {
        let bin = std::fs::read(one.path().join(format!("submaps/{id}.bin"))).unwrap();
        let lazy = submap::to_bin(&w.submap(&w.poses()[id as usize]));
        assert!(bin == lazy, "sub-map {id} differs from the written one");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(one.path().join("world.json")).unwrap())
            .unwrap();
    assert_eq!(json["image_size"], serde_json::json!([16, 32]));
    assert_eq!(json["points"], 64);
    assert_eq!(json["positive_radius_m"], 10.0);
    assert_eq!(
        json["traversals"],
        serde_json::json!(["map", "query", "query2"])
    );
    assert_eq!(json["counts"]["query"]["test"], summary.total());
    assert!(one.path().join("map.png").exists());
}

#[test]
fn further_query_drives_leave_the_canonical_drives_alone() {
    let w = world();
    let more = World::generate(&WorldConfig {
        query_drives: 5,
        ..WorldConfig::default()
    });
    let n = w.poses().len();
    assert_eq!(&more.poses()[..n], w.poses());
    for t in w.config().traversals() {
        assert_eq!(more.lighting(t), w.lighting(t), "{t:?}");
    }
    let p = w.poses_of(Traversal::Query(2))[150];
    assert_eq!(more.render_image(&p), w.render_image(&p));
    assert!(w.poses_of(Traversal::Query(3)).is_empty());
    // Further drives: as many poses, at other places and under another sun.
    let (q1, q3) = (
        more.poses_of(Traversal::Query(1)),
        more.poses_of(Traversal::Query(3)),
    );
    assert!(q3.len().abs_diff(q1.len()) <= 1);
    assert!(q3
        .iter()
        .all(|p| p.traversal == Traversal::Query(3) && p.id as usize >= n));
    assert_ne!((q3[0].x, q3[0].y), (q1[0].x, q1[0].y));
    assert_ne!(
        more.lighting(Traversal::Query(3)),
        more.lighting(Traversal::Query(1))
    );
    assert_eq!(
        more.lighting(Traversal::Query(4)).sun_glow,
        0.0,
        "even drives are overcast"
    );
    for t in more.config().traversals() {
        assert_eq!(Traversal::from_name(&t.name()), Some(t));
    }
    assert_eq!(Traversal::Query(12).name(), "query12");
    for bad in ["query1", "query0", "query03", "queryx", "Map"] {
        assert_eq!(Traversal::from_name(bad), None, "{bad}");
    }
}

#[test]
fn top_down_transform_round_trips() {
    let w = world();
    let td = top_down(&w);
    let p = w.poses()[100];
    let (c, r) = td.transform.apply(p.x, p.y);
    assert!(
        c >= 0.0 && r >= 0.0 && (c as u32) < td.image.width() && (r as u32) < td.image.height()
    );
    let (x, y) = td.transform.inverse(c as u32, r as u32);
    assert!((x - p.x).abs() <= 0.5 && (y - p.y).abs() <= 0.5);
}

#[test]
fn odometry_reads_the_distance_driven_with_a_small_error() {
    let w = world();
    for t in w.config().traversals() {
        let drive = w.poses_of(t);
        assert_eq!(drive[0].odometry_m, 0.0);
        let driven: f32 = drive
            .windows(2)
            .map(|p| ((p[1].x - p[0].x).powi(2) + (p[1].y - p[0].y).powi(2)).sqrt())
            .sum();
        let read: f32 = drive.iter().map(|p| p.odometry_m).sum();
        // A 2 % scale error (one standard deviation) over the whole drive.
        assert!(
            (read / driven - 1.0).abs() < 0.08,
            "{t:?}: {read} m read, {driven} m driven"
        );
        assert!(drive.iter().all(|p| p.odometry_m >= 0.0));
    }
}

#[test]
fn kidnapped_drives_jump_once_and_the_odometry_does_not_see_it() {
    let config = WorldConfig {
        kidnap: true,
        ..WorldConfig::default()
    };
    let w = World::generate(&config);
    assert_eq!(w.kidnap_index(Traversal::Map), None);
    for t in config.traversals().into_iter().skip(1) {
        let k = w.kidnap_index(t).expect("a query drive is kidnapped");
        let drive = w.poses_of(t);
        let (a, b) = (drive[k - 1], drive[k]);
        assert!(a.s - b.s >= 200.0, "{t:?}: jump from s {} to {}", a.s, b.s);
        assert!((b.odometry_m - config.pose_spacing_m).abs() < 0.5, "{t:?}");
        // Elsewhere the drive moves on by the pose spacing.
        for (i, p) in drive.windows(2).enumerate() {
            if i + 1 != k {
                assert!(
                    (p[1].s - p[0].s - config.pose_spacing_m).abs() < 1e-3,
                    "{t:?} {i}"
                );
            }
        }
    }
}
