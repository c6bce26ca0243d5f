//! The data set on disk (a fixed contract with the trainer and the main job):
//!
//! - `world.json`: `seed`, `image_size` `[H, W]`, `points`, `positive_radius_m`,
//!   `submap_radius_m`, `pose_spacing_m`, `camera_height_m`, `traversals`
//!   (`["map", "query", "query2"]`, then `query3`, ... with more query drives), `test_region`
//!   `{x0, y0, x1, y1}`, `odometry` (`scale_sd`, `noise_m`), `kidnap_index` (per kidnapped
//!   drive, the index of its first pose after the kidnapping), `counts` (of the poses written: per traversal `{train, test, total}`,
//!   and `total`), plus descriptive extras.
//! - `poses.csv`: header `id,x,y,heading,traversal,split,odometry_m`, one row per pose
//!   written, in id order; ids are unique over all traversals (map first, then query, query2,
//!   ...) and do not change when only a subset is written. `odometry_m` is the distance the
//!   wheels report since the drive's previous pose (see [`crate::Pose::odometry_m`]).
//! - `images/<id>.png`: RGB8, H x W (layout in [`crate::camera`]).
//! - `submaps/<id>.bin`: exactly `points` little-endian float32 records (x, y, z, intensity)
//!   (frame and normalisation in [`crate::submap::build`]).
//! - `map.png`: the town from above with the route and the held-out region.

use crate::submap::to_bin;
use crate::topdown::map_picture;
use crate::traversal::Traversal;
use crate::{Pose, Split, World};
use anyhow::{Context, Result};
use rayon::prelude::*;
use serde_json::json;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// Which poses to write.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PoseFilter {
    /// Only this split (`None` = both).
    pub split: Option<Split>,
    /// Only these traversals (empty = all).
    pub traversals: Vec<Traversal>,
}

impl PoseFilter {
    /// Every pose.
    pub fn all() -> Self {
        Self {
            split: None,
            traversals: Vec::new(),
        }
    }

    /// Whether a pose is written.
    pub fn keeps(&self, pose: &Pose) -> bool {
        self.split.is_none_or(|s| s == pose.split)
            && (self.traversals.is_empty() || self.traversals.contains(&pose.traversal))
    }
}

/// What was written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Summary {
    /// Poses written per (traversal, split).
    pub counts: BTreeMap<(Traversal, Split), usize>,
}

impl Summary {
    /// Poses written in total.
    pub fn total(&self) -> usize {
        self.counts.values().sum()
    }

    /// Poses written of one traversal.
    pub fn of(&self, t: Traversal) -> usize {
        self.counts
            .iter()
            .filter(|(k, _)| k.0 == t)
            .map(|(_, v)| v)
            .sum()
    }
}

/// The `poses.csv` text of some poses.
pub fn poses_csv(poses: &[&Pose]) -> String {
    let mut s = String::from("id,x,y,heading,traversal,split,odometry_m\n");
    for p in poses {
        let _ = writeln!(
            s,
            "{},{:.4},{:.4},{:.6},{},{},{:.4}",
            p.id,
            p.x,
            p.y,
            p.heading,
            p.traversal.name(),
            p.split.name(),
            p.odometry_m
        );
    }
    s
}

/// Writes the data set of the poses `filter` keeps into `dir` (created if missing), using all
/// threads of the current rayon pool. Output bytes do not depend on the thread count.
pub fn write_dataset(world: &World, dir: &Path, filter: &PoseFilter) -> Result<Summary> {
    let (images, submaps) = (dir.join("images"), dir.join("submaps"));
    for d in [dir, &images, &submaps] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let selected: Vec<&Pose> = world.poses().iter().filter(|p| filter.keeps(p)).collect();
    selected.par_iter().try_for_each(|p| -> Result<()> {
        let path = images.join(format!("{}.png", p.id));
        world
            .render_image(p)
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))
    })?;
    // One drive at a time, so that the sub-maps in memory are one drive's.
    for t in world.config().traversals() {
        let wanted: Vec<Pose> = selected
            .iter()
            .filter(|p| p.traversal == t)
            .map(|&&p| p)
            .collect();
        let points = world.submaps(&wanted);
        wanted
            .par_iter()
            .zip(&points)
            .try_for_each(|(p, points)| -> Result<()> {
                let path = submaps.join(format!("{}.bin", p.id));
                std::fs::write(&path, to_bin(points))
                    .with_context(|| format!("writing {}", path.display()))
            })?;
    }
    let mut counts = BTreeMap::new();
    for p in &selected {
        *counts.entry((p.traversal, p.split)).or_insert(0) += 1;
    }
    let summary = Summary { counts };
    std::fs::write(dir.join("poses.csv"), poses_csv(&selected)).context("writing poses.csv")?;
    let json = serde_json::to_string_pretty(&world_json(world, filter, &summary))?;
    std::fs::write(dir.join("world.json"), json + "\n").context("writing world.json")?;
    map_picture(world)
        .image
        .save(dir.join("map.png"))
        .context("writing map.png")?;
    Ok(summary)
}

/// An `f32` as the `f64` with the same shortest decimal form (1.8, not 1.7999999523).
fn num(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(v as f64)
}

fn world_json(world: &World, filter: &PoseFilter, summary: &Summary) -> serde_json::Value {
    let c = world.config();
    let (l, r) = (c.lidar, world.test_region());
    let mut counts = serde_json::Map::new();
    for t in c.traversals() {
        let n = |s| summary.counts.get(&(t, s)).copied().unwrap_or(0);
        counts.insert(
            t.name(),
            json!({"train": n(Split::Train), "test": n(Split::Test), "total": summary.of(t)}),
        );
    }
    counts.insert("total".into(), json!(summary.total()));
    json!({
        "seed": c.seed,
        "image_size": [c.image_height, c.image_width],
        "points": c.points,
        "positive_radius_m": num(c.positive_radius_m),
        "submap_radius_m": num(c.submap_radius_m),
        "pose_spacing_m": num(c.pose_spacing_m),
        "camera_height_m": num(c.camera_height_m),
        "traversals": c.traversals().iter().map(|t| t.name()).collect::<Vec<_>>(),
        "test_region": {"x0": num(r.x0), "y0": num(r.y0), "x1": num(r.x1), "y1": num(r.y1)},
        "counts": counts,
        "filter": {
            "split": filter.split.map(|s| s.name()),
            "traversals": filter.traversals.iter().map(|t| t.name()).collect::<Vec<_>>(),
        },
        "route_length_m": num(world.route().length()),
        "supersample": c.supersample,
        "voxel_m": num(c.voxel_m),
        "ground_z_m": num(c.ground_z_m),
        "lateral_offset_m": num(c.lateral_offset_m),
        "heading_noise_deg": num(c.heading_noise_deg),
        "odometry": {"scale_sd": num(c.odometry_scale_sd), "noise_m": num(c.odometry_noise_m)},
        "kidnap_index": c.traversals().iter()
            .filter_map(|&t| world.kidnap_index(t).map(|k| (t.name(), json!(k))))
            .collect::<serde_json::Map<_, _>>(),
        "lidar": {
            "beams": l.beams,
            "elevation_max_deg": num(l.elevation_max_deg),
            "elevation_min_deg": num(l.elevation_min_deg),
            "azimuth_steps": l.azimuth_steps,
            "max_range_m": num(l.max_range_m),
            "height_m": num(l.height_m),
            "range_noise_m": num(l.range_noise_m),
            "dropout": num(l.dropout),
        },
        "image_convention": "row 0 looks straight up, row H-1 straight down; column c spans azimuths \
            180 - 360 c / W down to 180 - 360 (c + 1) / W degrees relative to the heading \
            (counter-clockwise positive): column 0 looks back, W/4 left, W/2 ahead, 3W/4 right",
        "submap_frame": "x forward along the heading, y left, z up, origin on the ground at the pose; \
            centroid subtracted, divided by submap_radius_m",
    })
}
