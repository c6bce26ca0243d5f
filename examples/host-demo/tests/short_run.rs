//! A short version of the main job (the first queries of the held-out drive),
//! as CI runs it: the int8 blobs must still localize, far above chance.

use panoloc_demo::{run, Options};

/// Queries of the short run.
const QUERIES: usize = 40;
/// Smallest single-shot recall@1 accepted, in % (the full run measures the
/// int8 path within a point of PyTorch; chance is 7.5 %).
const MIN_RECALL_AT_1: f64 = 30.0;

#[test]
fn short_main_job_localizes() {
    let report = run(&Options {
        max_queries: Some(QUERIES),
        ..Options::default()
    })
    .unwrap();
    assert_eq!(report.queries.len(), QUERIES);
    let at1 = report.recall.at(1).unwrap() * 100.0;
    println!(
        "short run: recall@1 {at1:.1} %, sequence {:.1} %, chance {:.1} %",
        report.sequence_recall_at_1 * 100.0,
        report.recall.chance * 100.0
    );
    assert!(
        at1 >= MIN_RECALL_AT_1,
        "single-shot recall@1 {at1:.1} % < {MIN_RECALL_AT_1} %"
    );
    assert!(
        report.recall.chance < 0.15,
        "chance level {:.3} makes the recall meaningless",
        report.recall.chance
    );
    let flash: usize = report.flash_bytes.iter().sum();
    assert!(
        flash <= 2 << 20,
        "blobs and database take {flash} B of flash"
    );
    assert!(
        report.image_arena_bytes <= 512 << 10,
        "image arena {} B",
        report.image_arena_bytes
    );
}
