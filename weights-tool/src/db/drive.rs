//! Sequence localization over drives: `panoloc::Localizer` run frame by
//! frame, as a robot runs it, beside the single-shot match of each frame,
//! and the figures a user judges it by (`db localize` and the main job).

use std::time::Instant;

use anyhow::{anyhow, ensure, Result};
use panoloc::{Database, Localizer, LocalizerConfig, Motion};
use serde::Serialize;

use crate::db::dataset::Pose;

/// The odometry's error: a standard deviation of `sigma_m + fraction *
/// distance` metres for a reading of `distance`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct OdometryError {
    /// The part that does not grow with the distance, metres.
    pub sigma_m: f32,
    /// The part that does, as a fraction of the distance.
    pub fraction: f32,
}

impl OdometryError {
    /// What `db localize` assumes by default: 0.5 m plus 5 %, wide enough
    /// for the demo world's 2 % scale error and the offset between a query
    /// drive's poses and the map's places (up to half their 2 m spacing).
    pub const DEFAULT: OdometryError = OdometryError {
        sigma_m: 0.5,
        fraction: 0.05,
    };

    /// The motion of a reading of `distance` metres.
    pub fn motion(&self, distance: f32) -> Motion {
        Motion::Odometry {
            distance,
            sigma: self.sigma_m + self.fraction * distance,
        }
    }
}

/// One frame of a drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Place id of the query.
    pub id: u32,
    /// True position, metres.
    pub position: [f32; 2],
    /// Distance reported since the previous frame, metres (0 for the first).
    pub odometry_m: f32,
}

/// The frames of a drive's rows in file order: odometry from the
/// `odometry_m` column, or without one from consecutive positions.
pub fn frames_of(rows: &[&Pose]) -> Vec<Frame> {
    let mut prev: Option<[f32; 2]> = None;
    rows.iter()
        .map(|p| {
            let position = [p.x, p.y];
            let odometry_m = match (p.odometry_m, prev) {
                (_, None) => 0.0,
                (Some(d), Some(_)) => d,
                (None, Some(q)) => distance_m(q, position),
            };
            prev = Some(position);
            Frame {
                id: p.id,
                position,
                odometry_m,
            }
        })
        .collect()
}

/// What happened at one frame.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameResult {
    /// Place id of the query.
    pub id: u32,
    /// True position, metres.
    pub position: [f32; 2],
    /// Place id of the nearest database entry (single shot).
    pub single_place: u32,
    /// Distance from the true position to it, metres.
    pub single_error_m: f32,
    /// The filter's estimate: place id.
    pub place: u32,
    /// Its position, metres.
    pub estimate: [f32; 2],
    /// Distance from the true position to it, metres.
    pub error_m: f32,
    /// The filter's confidence.
    pub confidence: f32,
    /// Whether the estimate is reported.
    pub reported: bool,
}

/// The figures of one drive.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DriveSummary {
    /// Drive name.
    pub drive: String,
    /// Frames.
    pub frames: usize,
    /// Frames whose single-shot match is within the radius.
    pub single_right: usize,
    /// Frames whose filter estimate is within the radius.
    pub right: usize,
    /// Frames reported.
    pub reported: usize,
    /// Reported frames whose estimate is within the radius.
    pub reported_right: usize,
    /// Index of the first frame whose estimate is within the radius.
    pub first_right: Option<usize>,
    /// The longest run of wrong estimates after the first right one (the
    /// frames from a kidnapping until the filter is right again left out).
    pub longest_wrong_run: usize,
    /// Index of the first frame after a kidnapping, if the drive has one.
    pub kidnap_index: Option<usize>,
    /// Frames from the kidnapping until an estimate is right and reported.
    pub relocalized_after: Option<usize>,
    /// Mean time of one filter step, microseconds.
    pub step_us: f64,
}

impl DriveSummary {
    /// Filter recall@1 over every frame.
    pub fn recall(&self) -> f64 {
        ratio(self.right, self.frames)
    }

    /// Single-shot recall@1 over every frame.
    pub fn single_recall(&self) -> f64 {
        ratio(self.single_right, self.frames)
    }

    /// Fraction of frames reported.
    pub fn reported_fraction(&self) -> f64 {
        ratio(self.reported, self.frames)
    }

    /// Fraction of reported frames that are right (1 when none is).
    pub fn reported_precision(&self) -> f64 {
        precision(self.reported_right, self.reported)
    }
}

/// Runs the filter over one drive: `descriptors` holds one query descriptor
/// per frame; `kidnap_index` is the drive's first frame after a kidnapping.
pub fn run_drive(
    db: &Database<'_>,
    drive: &str,
    descriptors: &[f32],
    frames: &[Frame],
    config: LocalizerConfig,
    odometry: OdometryError,
    kidnap_index: Option<usize>,
) -> Result<(DriveSummary, Vec<FrameResult>)> {
    let dim = db.dim();
    ensure!(
        descriptors.len() == frames.len() * dim,
        "{drive}: {} descriptor values for {} frames of {dim}",
        descriptors.len(),
        frames.len()
    );
    let radius = db.radius();
    let mut buffer = vec![0.0f32; Localizer::buffer_len(db.len())];
    let mut filter =
        Localizer::new(*db, &mut buffer, config).map_err(|e| anyhow!("the filter: {e}"))?;
    let mut scratch = vec![0i8; db.scratch_bytes()];
    let mut results = Vec::with_capacity(frames.len());
    let mut step_time = 0.0f64;
    for (i, (frame, query)) in frames.iter().zip(descriptors.chunks_exact(dim)).enumerate() {
        let single = db
            .top_k::<1>(query, &mut scratch)
            .map_err(|e| anyhow!("{drive} frame {i}: search: {e}"))?;
        let single = single.first().ok_or_else(|| anyhow!("empty database"))?;
        let motion = (i > 0).then(|| odometry.motion(frame.odometry_m));
        let start = Instant::now();
        let est = filter
            .step(query, &mut scratch, motion)
            .map_err(|e| anyhow!("{drive} frame {i}: filter: {e}"))?;
        step_time += start.elapsed().as_secs_f64();
        results.push(FrameResult {
            id: frame.id,
            position: frame.position,
            single_place: single.entry.place_id,
            single_error_m: distance_m(frame.position, single.entry.position),
            place: est.entry.place_id,
            estimate: est.entry.position,
            error_m: distance_m(frame.position, est.entry.position),
            confidence: est.confidence,
            reported: est.reported,
        });
    }
    let summary = summarize(drive, &results, radius, kidnap_index, step_time);
    Ok((summary, results))
}

fn summarize(
    drive: &str,
    results: &[FrameResult],
    radius: f32,
    kidnap_index: Option<usize>,
    step_time: f64,
) -> DriveSummary {
    let right = |r: &FrameResult| r.error_m <= radius;
    let first_right = results.iter().position(right);
    let relocalized_after =
        kidnap_index.and_then(|k| results.iter().skip(k).position(|r| right(r) && r.reported));
    // Frames from the kidnapping until the first right estimate after it.
    let lost = kidnap_index.map(|k| {
        let back = results.iter().skip(k).position(right);
        k..back.map_or(results.len(), |b| k + b)
    });
    let (mut longest, mut run) = (0, 0);
    for (i, r) in results
        .iter()
        .enumerate()
        .skip(first_right.unwrap_or(results.len()))
    {
        if lost.as_ref().is_some_and(|l| l.contains(&i)) || right(r) {
            run = 0;
        } else {
            run += 1;
            longest = longest.max(run);
        }
    }
    DriveSummary {
        drive: drive.to_string(),
        frames: results.len(),
        single_right: results
            .iter()
            .filter(|r| r.single_error_m <= radius)
            .count(),
        right: results.iter().filter(|r| right(r)).count(),
        reported: results.iter().filter(|r| r.reported).count(),
        reported_right: results.iter().filter(|r| r.reported && right(r)).count(),
        first_right,
        longest_wrong_run: longest,
        kidnap_index,
        relocalized_after,
        step_us: step_time * 1e6 / results.len().max(1) as f64,
    }
}

/// The smallest confidence threshold at which at least `precision` of the
/// frames reported are right, among the `(confidence, right)` pairs, with
/// the fraction of frames it reports; `None` if no threshold reaches it.
pub fn threshold_for_precision(frames: &[(f32, bool)], precision: f64) -> Option<(f32, f64)> {
    let mut sorted: Vec<(f32, bool)> = frames.to_vec();
    sorted.sort_by(|a, b| b.0.total_cmp(&a.0));
    // Walk from the most confident down; the last threshold (a change of
    // confidence) where the precision so far still holds.
    let (mut right, mut best) = (0usize, None);
    for (n, &(c, ok)) in sorted.iter().enumerate() {
        right += usize::from(ok);
        let boundary = sorted.get(n + 1).is_none_or(|next| next.0 < c);
        if boundary && ratio(right, n + 1) >= precision {
            best = Some((c, ratio(n + 1, sorted.len())));
        }
    }
    best
}

/// The fraction `right / reported` of reported frames that are right (1
/// when none is).
pub fn precision(right: usize, reported: usize) -> f64 {
    if reported == 0 {
        1.0
    } else {
        ratio(right, reported)
    }
}

/// `a / b` (0 when `b` is 0).
pub fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

fn distance_m(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threshold_for_precision_takes_the_lowest_that_holds() {
        let frames = [
            (0.99, true),
            (0.95, true),
            (0.9, false),
            (0.8, true),
            (0.8, true),
            (0.5, false),
        ];
        assert_eq!(
            threshold_for_precision(&frames, 1.0),
            Some((0.95, 2.0 / 6.0))
        );
        // 4 right of 5 at 0.8 (the tie counted whole).
        assert_eq!(
            threshold_for_precision(&frames, 0.8),
            Some((0.8, 5.0 / 6.0))
        );
        assert_eq!(threshold_for_precision(&[(0.5, false)], 0.99), None);
    }

    #[test]
    fn summary_counts_runs_and_recovery() {
        let frame = |error_m: f32, reported: bool| FrameResult {
            id: 0,
            position: [0.0; 2],
            single_place: 0,
            single_error_m: 100.0,
            place: 0,
            estimate: [0.0; 2],
            error_m,
            confidence: 0.0,
            reported,
        };
        // wrong, right, 2 wrong, right (reported), kidnapping: 3 wrong,
        // right, right and reported, wrong.
        let errors = [50.0, 1.0, 50.0, 50.0, 1.0, 50.0, 50.0, 50.0, 2.0, 3.0, 40.0];
        let results: Vec<FrameResult> = errors
            .iter()
            .enumerate()
            .map(|(i, &e)| frame(e, i == 4 || i == 9))
            .collect();
        let s = summarize("query", &results, 10.0, Some(5), 0.0);
        assert_eq!(s.first_right, Some(1));
        assert_eq!(s.right, 4);
        assert_eq!(s.longest_wrong_run, 2);
        assert_eq!(s.relocalized_after, Some(4));
        assert_eq!((s.reported, s.reported_right), (2, 2));
        assert_eq!(s.single_right, 0);
    }
}
