//! `demo-world`: a small, deterministic synthetic town in which a 360-degree camera and a
//! spinning LiDAR see the same geometry, and a writer for the place-recognition data set that
//! panoloc's trainer and main job read (see `dataset` for the layout).
//!
//! Everything derives from [`WorldConfig::seed`] through ChaCha generators keyed by purpose and
//! item (never by thread or map iteration order), so images and sub-maps are bit-identical
//! whatever the thread count. Generating a [`World`] is cheap (layout, ground raster, grids);
//! images and sub-maps are rendered lazily per pose.
//!
//! Conventions:
//! - World frame: x east, y north, z up, metres; the ground is z = 0. Headings are radians,
//!   counter-clockwise from +x, in (-pi, pi].
//! - Images: see [`camera`] (row 0 straight up; column `W / 2` starts straight ahead; azimuth
//!   decreases with the column, an unmirrored panorama).
//! - Sub-maps: see [`submap::build`] (vehicle frame x forward, y left, z up, origin on the
//!   ground under the pose; centroid subtracted; divided by `submap_radius_m`).

pub mod camera;
pub mod dataset;
pub mod geom;
pub mod ground;
pub mod lidar;
pub mod noise;
pub mod route;
pub mod scene;
pub mod submap;
pub mod topdown;
pub mod town;
pub mod traversal;

pub use dataset::{write_dataset, PoseFilter, Summary};
pub use geom::Rect;
pub use topdown::{top_down, TopDown, WorldToPixel};
pub use traversal::Traversal;

use camera::CameraConfig;
use image::RgbImage;
use lidar::LidarConfig;
use noise::{gaussian, rng_for};
use rand::Rng;
use rayon::prelude::*;
use route::{LateralOffset, Route};
use scene::Scene;
pub(crate) use std::f32::consts::PI;
use std::fmt;
use std::ops::Range;
use std::str::FromStr;
use submap::SubmapConfig;
use town::Town;
use traversal::Lighting;

/// Everything that shapes the world and its data set. `Default` is the canonical data set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldConfig {
    /// Seed of every random choice.
    pub seed: u64,
    /// Image rows.
    pub image_height: u32,
    /// Image columns.
    pub image_width: u32,
    /// Rays per pixel along each axis (anti-aliasing).
    pub supersample: u32,
    /// Records per sub-map.
    pub points: usize,
    /// Sub-map disc radius (and normalisation scale), metres.
    pub submap_radius_m: f32,
    /// Places closer than this count as the same place in evaluation, metres.
    pub positive_radius_m: f32,
    /// Distance between consecutive poses of a drive, metres.
    pub pose_spacing_m: f32,
    /// Camera height above the ground, metres.
    pub camera_height_m: f32,
    /// Sub-map downsampling voxel edge, metres.
    pub voxel_m: f32,
    /// Sub-map points below this height are ground, metres.
    pub ground_z_m: f32,
    /// Largest lateral offset of a query drive from the mapping drive, metres.
    pub lateral_offset_m: f32,
    /// Standard deviation of a query drive's heading noise, degrees.
    pub heading_noise_deg: f32,
    /// Query drives (the canonical set has 2; more make a finer evaluation).
    pub query_drives: u8,
    /// Carry every query drive once to another part of the route, the
    /// odometry unaware (see [`World::kidnap_index`]).
    pub kidnap: bool,
    /// Standard deviation of a drive's odometry scale error (wheel radius),
    /// as a fraction of the distance.
    pub odometry_scale_sd: f32,
    /// Standard deviation of each odometry reading's own error, metres.
    pub odometry_noise_m: f32,
    /// The LiDAR.
    pub lidar: LidarConfig,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            image_height: 64,
            image_width: 128,
            supersample: 3,
            points: 1024,
            submap_radius_m: 20.0,
            positive_radius_m: 10.0,
            pose_spacing_m: 2.0,
            camera_height_m: 1.8,
            voxel_m: 0.3,
            ground_z_m: 0.25,
            lateral_offset_m: 2.5,
            heading_noise_deg: 1.5,
            query_drives: 2,
            kidnap: false,
            odometry_scale_sd: 0.02,
            odometry_noise_m: 0.03,
            lidar: LidarConfig::default(),
        }
    }
}

impl WorldConfig {
    /// The drives in id order: the mapping drive, then the query drives.
    pub fn traversals(&self) -> Vec<Traversal> {
        let queries = (1..=self.query_drives).map(Traversal::Query);
        std::iter::once(Traversal::Map).chain(queries).collect()
    }

    fn camera(&self) -> CameraConfig {
        CameraConfig {
            height_px: self.image_height,
            width_px: self.image_width,
            supersample: self.supersample,
            height_m: self.camera_height_m,
        }
    }

    fn submap(&self) -> SubmapConfig {
        SubmapConfig {
            radius_m: self.submap_radius_m,
            ground_z_m: self.ground_z_m,
            voxel_m: self.voxel_m,
            points: self.points,
        }
    }
}

/// Whether a pose is used for training or held out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Split {
    /// Outside the held-out rectangle.
    Train,
    /// Inside the held-out rectangle.
    Test,
}

impl Split {
    /// The name used in `poses.csv`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            _ => Err(format!("unknown split `{s}` (train or test)")),
        }
    }
}

/// One place of one drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Unique over all traversals: map poses first, then query drive 1, 2, ...
    pub id: u32,
    /// The drive.
    pub traversal: Traversal,
    /// Position within the drive.
    pub index: usize,
    /// Arc length along the route, metres.
    pub s: f32,
    /// East, metres.
    pub x: f32,
    /// North, metres.
    pub y: f32,
    /// Direction of travel, radians counter-clockwise from +x, in (-pi, pi].
    pub heading: f32,
    /// Train or held out.
    pub split: Split,
    /// The distance the wheels report since the previous pose of the drive,
    /// metres (0 for the first): the distance driven, scaled by the drive's
    /// odometry scale error, plus a reading error
    /// ([`WorldConfig::odometry_scale_sd`], [`WorldConfig::odometry_noise_m`]).
    pub odometry_m: f32,
}

/// The town, its drives and their poses.
pub struct World {
    config: WorldConfig,
    town: Town,
    route: Route,
    scenes: Vec<Scene>,
    lighting: Vec<Lighting>,
    poses: Vec<Pose>,
    ranges: Vec<Range<usize>>,
    kidnaps: Vec<Option<usize>>,
}

const TAG_HEADING: u64 = 0x4845_4144;
const TAG_SCAN: u64 = 0x5343_414E;
const TAG_SUBMAP: u64 = 0x5355_424D;
const TAG_LATERAL: u64 = 0x4F46_4653;
const TAG_ODOMETRY: u64 = 0x4F44_4F4D;
const TAG_KIDNAP: u64 = 0x4B49_444E;

/// A kidnapping carries the drive back at least this far along the route, metres.
const KIDNAP_MIN_JUMP_M: f32 = 200.0;

/// Grid cell edge of the ray-casting acceleration structure, metres.
const GRID_CELL_M: f32 = 4.0;

fn wrap_angle(a: f32) -> f32 {
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI {
        w + 2.0 * PI
    } else {
        w
    }
}

/// Where drive `t` is kidnapped: at its middle pose, to an arc length drawn
/// uniformly between the route's start and `KIDNAP_MIN_JUMP_M` before that
/// pose (none if the route is too short).
fn kidnapping(seed: u64, t: Traversal, spacing: f32, length: f32) -> Option<(usize, f32)> {
    let start = t.start_offset_m(seed);
    let poses = ((length - start) / spacing) as usize + 1;
    let at = poses / 2;
    let reach = start + at as f32 * spacing - KIDNAP_MIN_JUMP_M;
    if at == 0 || reach <= 0.0 {
        return None;
    }
    let mut rng = rng_for(seed, TAG_KIDNAP, t.key());
    Some((at, rng.gen::<f32>() * reach))
}

/// Fills in the odometry of one drive's poses: the distance between
/// consecutive poses (the pose spacing across a kidnapping, which the
/// wheels do not see), scaled by the drive's scale error, plus a reading
/// error, never negative.
fn add_odometry(
    drive: &mut [Pose],
    config: &WorldConfig,
    seed: u64,
    t: Traversal,
    kidnap: Option<usize>,
) {
    let mut rng = rng_for(seed, TAG_ODOMETRY, t.key());
    let scale = 1.0 + config.odometry_scale_sd * gaussian(&mut rng);
    for i in 1..drive.len() {
        let (a, b) = (drive[i - 1], drive[i]);
        let driven = if kidnap == Some(i) {
            config.pose_spacing_m
        } else {
            ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt()
        };
        let reading = scale * driven + config.odometry_noise_m * gaussian(&mut rng);
        drive[i].odometry_m = reading.max(0.0);
    }
}

impl World {
    /// Lays out the town, the route and every drive's poses (no rendering).
    pub fn generate(config: &WorldConfig) -> Self {
        let seed = config.seed;
        let town = town::generate(seed);
        let route = Route::new(&town.route_waypoints, 9.0, 1.0);
        let mut scenes = Vec::new();
        let mut lighting = Vec::new();
        let mut poses = Vec::new();
        let mut ranges = Vec::new();
        let mut kidnaps = Vec::new();
        for t in config.traversals() {
            let mut prims = town.statics.clone();
            prims.extend(traversal::parked_cars(&town.slots, seed, t));
            scenes.push(Scene::new(prims, GRID_CELL_M));
            lighting.push(Lighting::of(t, seed));
            let (offset, noise_deg) = match t {
                Traversal::Map => (LateralOffset::ZERO, 0.0),
                _ => (
                    LateralOffset::random(seed, TAG_LATERAL + t.key(), config.lateral_offset_m),
                    config.heading_noise_deg,
                ),
            };
            let mut rng = rng_for(seed, TAG_HEADING, t.key());
            let start = poses.len();
            let kidnap = (config.kidnap && t != Traversal::Map)
                .then(|| kidnapping(seed, t, config.pose_spacing_m, route.length()))
                .flatten();
            let mut index = 0;
            loop {
                let s = match kidnap {
                    Some((at, to)) if index >= at => {
                        to + (index - at) as f32 * config.pose_spacing_m
                    }
                    _ => t.start_offset_m(seed) + index as f32 * config.pose_spacing_m,
                };
                if s > route.length() {
                    break;
                }
                let (rx, ry, h) = route.at(s);
                let off = offset.at(s);
                let (x, y) = (rx - h.sin() * off, ry + h.cos() * off);
                let heading = wrap_angle(
                    h + offset.slope(s).atan() + (gaussian(&mut rng) * noise_deg).to_radians(),
                );
                let split = if town.test_region.contains(x, y) {
                    Split::Test
                } else {
                    Split::Train
                };
                poses.push(Pose {
                    id: poses.len() as u32,
                    traversal: t,
                    index,
                    s,
                    x,
                    y,
                    heading,
                    split,
                    odometry_m: 0.0,
                });
                index += 1;
            }
            add_odometry(&mut poses[start..], config, seed, t, kidnap.map(|k| k.0));
            kidnaps.push(kidnap.map(|k| k.0));
            ranges.push(start..poses.len());
        }
        Self {
            config: *config,
            town,
            route,
            scenes,
            lighting,
            poses,
            ranges,
            kidnaps,
        }
    }

    /// The index of the pose at which drive `t` was carried elsewhere (with
    /// [`WorldConfig::kidnap`]): it and the poses after it continue from an
    /// earlier part of the route, at least 200 m back, while the odometry
    /// reports the usual spacing.
    pub fn kidnap_index(&self, t: Traversal) -> Option<usize> {
        self.kidnaps.get(t.index()).copied().flatten()
    }

    /// The configuration the world was generated from.
    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    /// The town layout.
    pub fn town(&self) -> &Town {
        &self.town
    }

    /// The route all drives follow.
    pub fn route(&self) -> &Route {
        &self.route
    }

    /// All poses, in id order.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// The poses of one drive, in driving order (none for a drive the world lacks).
    pub fn poses_of(&self, t: Traversal) -> &[Pose] {
        self.ranges
            .get(t.index())
            .map_or(&[], |r| &self.poses[r.clone()])
    }

    /// The held-out rectangle.
    pub fn test_region(&self) -> Rect {
        self.town.test_region
    }

    /// The scene of one drive (the town plus that drive's parked cars).
    pub fn scene(&self, t: Traversal) -> &Scene {
        &self.scenes[t.index()]
    }

    /// Sun and sky of one drive.
    pub fn lighting(&self, t: Traversal) -> &Lighting {
        &self.lighting[t.index()]
    }

    /// The 360-degree RGB image at a pose (see [`camera`] for the layout).
    pub fn render_image(&self, pose: &Pose) -> RgbImage {
        let t = pose.traversal;
        camera::render(
            self.scene(t),
            &self.town.ground,
            self.lighting(t),
            &self.config.camera(),
            pose.x,
            pose.y,
            pose.heading,
        )
    }

    /// The LiDAR scan at a pose, world frame, records (x, y, z, intensity).
    pub fn scan(&self, pose: &Pose) -> Vec<[f32; 4]> {
        let mut rng = rng_for(self.config.seed, TAG_SCAN, pose.id as u64);
        let scene = self.scene(pose.traversal);
        lidar::scan(
            scene,
            &self.town.ground,
            &self.config.lidar,
            pose.x,
            pose.y,
            pose.heading,
            &mut rng,
        )
    }

    /// The poses of the same drive whose scans make up the sub-map at `pose`: those within
    /// `submap_radius_m` along the route.
    /// A kidnapped drive's sources come from the pose's side of the kidnapping.
    pub fn submap_sources(&self, pose: &Pose) -> &[Pose] {
        let drive = self.poses_of(pose.traversal);
        let all = match self.kidnap_index(pose.traversal) {
            Some(k) if pose.index >= k => drive.get(k..).unwrap_or(&[]),
            Some(k) => drive.get(..k).unwrap_or(drive),
            None => drive,
        };
        let r = self.config.submap_radius_m;
        let lo = all.partition_point(|p| p.s < pose.s - r);
        let hi = all.partition_point(|p| p.s <= pose.s + r);
        &all[lo..hi]
    }

    /// The normalised sub-map at a pose: exactly `points` records (x, y, z, intensity), from
    /// the [`World::prefiltered_scan`] of every source pose. Scans every source pose;
    /// [`write_dataset`] shares scans between neighbours instead.
    pub fn submap(&self, pose: &Pose) -> Vec<[f32; 4]> {
        let scans: Vec<Vec<[f32; 4]>> = self
            .submap_sources(pose)
            .iter()
            .map(|p| self.prefiltered_scan(p))
            .collect();
        self.submap_from_scans(pose, scans.iter().map(|s| s.as_slice()))
    }

    /// The sub-maps of `poses` (of any drives), as [`World::submap`] makes
    /// them, scanning each source pose once: neighbouring sub-maps share
    /// scans. Uses all threads of the current rayon pool.
    pub fn submaps(&self, poses: &[Pose]) -> Vec<Vec<[f32; 4]>> {
        let global = |p: &Pose| {
            self.ranges
                .get(p.traversal.index())
                .map(|r| r.start + p.index)
        };
        let mut needed = vec![false; self.poses.len()];
        for q in poses.iter().flat_map(|p| self.submap_sources(p)) {
            if let Some(n) = global(q).and_then(|i| needed.get_mut(i)) {
                *n = true;
            }
        }
        let scans: Vec<Option<Vec<[f32; 4]>>> = self
            .poses
            .par_iter()
            .zip(&needed)
            .map(|(q, &n)| n.then(|| self.prefiltered_scan(q)))
            .collect();
        poses
            .par_iter()
            .map(|p| {
                let sources = self.submap_sources(p).iter().filter_map(|q| {
                    global(q)
                        .and_then(|i| scans.get(i))
                        .and_then(|s| s.as_deref())
                });
                self.submap_from_scans(p, sources)
            })
            .collect()
    }

    /// The sub-map at a pose from the prefiltered scans of its [`World::submap_sources`].
    pub fn submap_from_scans<'a>(
        &self,
        pose: &Pose,
        scans: impl IntoIterator<Item = &'a [[f32; 4]]>,
    ) -> Vec<[f32; 4]> {
        let mut rng = rng_for(self.config.seed, TAG_SUBMAP, pose.id as u64);
        submap::build(
            scans,
            pose.x,
            pose.y,
            pose.heading,
            &self.config.submap(),
            &mut rng,
        )
    }

    /// A scan reduced to what it contributes to sub-maps (see [`submap::prefilter`]).
    pub fn prefiltered_scan(&self, pose: &Pose) -> Vec<[f32; 4]> {
        submap::prefilter(self.scan(pose), pose.x, pose.y, &self.config.submap())
    }
}

#[cfg(test)]
mod tests;
