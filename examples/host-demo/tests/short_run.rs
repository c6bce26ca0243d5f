//! A short version of the main job (the first frames of town 1's query
//! drive against its whole map), as CI runs it: the int8 blobs must still
//! localize far above chance, and the filter must be right on most frames
//! and report only right ones.

use panoloc_demo::{run, Options};

/// Frames of the short run (the cost is the database of the whole map, not
/// the frames).
const QUERIES: usize = 120;
/// Smallest single-shot recall@1 accepted, in % (26.7 % measured; chance
/// 2.2 %).
const MIN_SINGLE_RECALL: f64 = 15.0;
/// Smallest filter recall@1 over all frames accepted, in %: the first
/// frames, before the filter has found itself, included (80.0 % measured:
/// right from frame 24 on).
const MIN_FILTER_RECALL: f64 = 70.0;

#[test]
fn short_main_job_localizes() {
    let report = run(&Options {
        max_queries: Some(QUERIES),
        ..Options::default()
    })
    .unwrap();
    let s = &report.summary;
    assert_eq!(s.frames, QUERIES);
    let single = report.recall.at(1).unwrap() * 100.0;
    let filter = s.recall() * 100.0;
    println!(
        "short run: single shot @1 {single:.1} %, filter @1 {filter:.1} %, reported {:.1} % \
         ({:.1} % right), chance {:.1} %",
        s.reported_fraction() * 100.0,
        s.reported_precision() * 100.0,
        report.recall.chance * 100.0
    );
    assert!(
        single >= MIN_SINGLE_RECALL,
        "single-shot recall@1 {single:.1} % < {MIN_SINGLE_RECALL} %"
    );
    assert!(
        filter >= MIN_FILTER_RECALL,
        "filter recall@1 {filter:.1} % < {MIN_FILTER_RECALL} %"
    );
    assert_eq!(
        s.reported_right, s.reported,
        "a wrong position was reported"
    );
    assert!(
        report.recall.chance < 0.05,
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
