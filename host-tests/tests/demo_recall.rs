//! int8 against f32 on the demo models, in the task that matters: recall@1 in
//! demo town 1 (never trained on) against its whole map, over 8 query drives
//! (about 3,700 queries). The int8 blobs are the main job's (calibrated in a
//! training town); every task's int8 recall@1 must stay within 1 point of
//! f32's.

use std::path::{Path, PathBuf};

use demo_world::{write_dataset, PoseFilter, World, WorldConfig};
use panoloc::format::database::Storage;
use panoloc::format::Precision;
use panoloc_demo::{
    calibration_world, convert_image, convert_points, import_options, model_path,
    CALIBRATION_STRIDE,
};
use weights_tool::db::{evaluate, EvalOptions, EvalReport};

/// The trained runs.
const RUNS: [&str; 2] = ["ae_spherical", "resnet"];

/// Query drives of the evaluation set.
const QUERY_DRIVES: u8 = 8;

/// The README's rule: int8 recall@1 within this many points of f32's.
const MAX_RECALL_CHANGE_POINTS: f64 = 1.0;

/// The int8 blobs of a run against its f32 blobs on the data set in `dir`.
fn int8_against_f32(run: &str, calib: &World, dir: &Path) -> EvalReport {
    let image = model_path(&format!("image_{run}.pth.tar"));
    let points = model_path(&format!("point_{run}.ckpt"));
    let opts = import_options(calib);
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.join(format!("{run}_{name}.blob"));
        std::fs::write(&path, bytes).unwrap();
        Some(path)
    };
    let f32_blob = |checkpoint| {
        weights_tool::convert(
            checkpoint,
            &weights_tool::ConvertOptions::float(opts, Precision::F32),
        )
        .unwrap()
        .0
    };
    evaluate(&EvalOptions {
        image_model: write(
            "image_int8",
            convert_image(calib, &image, CALIBRATION_STRIDE)
                .unwrap()
                .bytes(),
        ),
        point_model: write(
            "point_int8",
            convert_points(calib, &points, CALIBRATION_STRIDE)
                .unwrap()
                .bytes(),
        ),
        baseline_image_model: write("image_f32", &f32_blob(&image)),
        baseline_point_model: write("point_f32", &f32_blob(&points)),
        data: dir.to_path_buf(),
        query_traversal: "query*".into(),
        db_traversal: "map".into(),
        split: "all".into(),
        db_split: "all".into(),
        radius: None,
        storage: Storage::F32,
    })
    .unwrap()
}

#[test]
fn int8_recall_stays_within_one_point_of_f32() {
    let calib = calibration_world();
    let eval_world = World::generate(&WorldConfig {
        query_drives: QUERY_DRIVES,
        ..WorldConfig::default()
    });
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("demo-recall");
    write_dataset(&eval_world, &dir, &PoseFilter::all()).unwrap();
    // One run per core: each evaluation is single-threaded.
    let reports: Vec<EvalReport> = std::thread::scope(|s| {
        let jobs = RUNS.map(|run| s.spawn(|| int8_against_f32(run, &calib, &dir)));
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
