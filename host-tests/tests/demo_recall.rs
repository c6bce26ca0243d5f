//! int8 against f32 on the demo models, in the task that matters: recall@1 on
//! the held-out region over 24 query drives (3,151 queries; the README's
//! recall tables). The int8 blobs are the main job's (calibrated on every
//! third training place of the canonical set); every task's int8 recall@1
//! must stay within 1 point of f32's.

use std::path::{Path, PathBuf};

use demo_world::{write_dataset, PoseFilter, Split, World, WorldConfig};
use panoloc::format::database::Storage;
use panoloc::format::Precision;
use panoloc_demo::{convert_image, convert_points, import_options, model_path, CALIBRATION_STRIDE};
use weights_tool::db::{evaluate, EvalOptions, EvalReport};

/// The trained runs.
const RUNS: [&str; 2] = ["ae_spherical", "resnet"];

/// Query drives of the evaluation set.
const QUERY_DRIVES: u8 = 24;

/// The README's rule: int8 recall@1 within this many points of f32's.
const MAX_RECALL_CHANGE_POINTS: f64 = 1.0;

/// The int8 blobs of a run against its f32 blobs on the data set in `dir`.
fn int8_against_f32(run: &str, canonical: &World, dir: &Path) -> EvalReport {
    let image = model_path(&format!("image_{run}.pth.tar"));
    let points = model_path(&format!("point_{run}.ckpt"));
    let opts = import_options(canonical);
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.join(format!("{run}_{name}.blob"));
        std::fs::write(&path, bytes).unwrap();
        Some(path)
    };
    let f32_blob = |checkpoint| {
        weights_tool::convert(checkpoint, &opts, Precision::F32)
            .unwrap()
            .0
    };
    evaluate(&EvalOptions {
        image_model: write(
            "image_int8",
            convert_image(canonical, &image, CALIBRATION_STRIDE)
                .unwrap()
                .bytes(),
        ),
        point_model: write(
            "point_int8",
            convert_points(canonical, &points, CALIBRATION_STRIDE)
                .unwrap()
                .bytes(),
        ),
        baseline_image_model: write("image_f32", &f32_blob(&image)),
        baseline_point_model: write("point_f32", &f32_blob(&points)),
        data: dir.to_path_buf(),
        query_traversal: "query*".into(),
        db_traversal: "map".into(),
        split: "test".into(),
        radius: None,
        storage: Storage::F32,
    })
    .unwrap()
}

#[test]
fn int8_recall_stays_within_one_point_of_f32() {
    let canonical = World::generate(&WorldConfig::default());
    let eval_world = World::generate(&WorldConfig {
        query_drives: QUERY_DRIVES,
        ..WorldConfig::default()
    });
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("demo-recall");
    let held_out = PoseFilter {
        split: Some(Split::Test),
        traversals: Vec::new(),
    };
    write_dataset(&eval_world, &dir, &held_out).unwrap();
    // One run per core: each evaluation is single-threaded.
    let reports: Vec<EvalReport> = std::thread::scope(|s| {
        let jobs = RUNS.map(|run| s.spawn(|| int8_against_f32(run, &canonical, &dir)));
        jobs.into_iter().map(|j| j.join().unwrap()).collect()
    });
    for (run, report) in RUNS.iter().zip(&reports) {
        assert_eq!(report.tasks.len(), 4);
        for task in &report.tasks {
            let paired = task.against_baseline.as_ref().unwrap();
            let change = 100.0 * paired.recall_at_1_change();
            println!(
                "{run} {}: int8 recall@1 {:.2} %, {change:+.2} points against f32 \
                 ({} queries, {} nearest entries differ, McNemar p {:.3})",
                task.task,
                100.0 * task.recall.recall_at[0].1,
                paired.queries,
                paired.nearest_differs,
                paired.p_value
            );
            assert!(
                paired.queries > 3000,
                "{run} {}: {} queries",
                task.task,
                paired.queries
            );
            assert!(
                change.abs() <= MAX_RECALL_CHANGE_POINTS,
                "{run} {}: int8 recall@1 {change:+.2} points from f32's",
                task.task
            );
        }
    }
}
