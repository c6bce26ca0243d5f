//! A spinning multi-beam LiDAR: beams evenly spaced in elevation, a full turn of azimuth
//! steps, Gaussian range noise, random dropouts and an intensity from the surface's
//! reflectivity and incidence angle.

use crate::geom::{Ray, Vec3};
use crate::ground::GroundMap;
use crate::noise::gaussian;
use crate::scene::{Scene, Target};
use rand::Rng;
use std::f32::consts::TAU;

/// LiDAR parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LidarConfig {
    /// Number of beams.
    pub beams: u32,
    /// Elevation of the highest beam, degrees.
    pub elevation_max_deg: f32,
    /// Elevation of the lowest beam, degrees.
    pub elevation_min_deg: f32,
    /// Azimuth steps per turn.
    pub azimuth_steps: u32,
    /// Maximum range, metres.
    pub max_range_m: f32,
    /// Mounting height above the ground, metres.
    pub height_m: f32,
    /// Standard deviation of the range noise, metres.
    pub range_noise_m: f32,
    /// Probability that a return is dropped.
    pub dropout: f32,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            beams: 32,
            elevation_max_deg: 10.0,
            elevation_min_deg: -30.0,
            azimuth_steps: 1024,
            max_range_m: 70.0,
            height_m: 1.8,
            range_noise_m: 0.02,
            dropout: 0.03,
        }
    }
}

/// One scan from the sensor above (x, y), in world coordinates: records (x, y, z, intensity),
/// beam-major, azimuth counter-clockwise starting at the heading. Beams that hit nothing
/// within range, and dropped returns, are absent.
pub fn scan<R: Rng>(
    scene: &Scene,
    ground: &GroundMap,
    cfg: &LidarConfig,
    x: f32,
    y: f32,
    heading: f32,
    rng: &mut R,
) -> Vec<[f32; 4]> {
    let origin = Vec3::new(x, y, cfg.height_m);
    let mut out = Vec::with_capacity((cfg.beams * cfg.azimuth_steps / 2) as usize);
    for b in 0..cfg.beams {
        let f = if cfg.beams > 1 {
            b as f32 / (cfg.beams - 1) as f32
        } else {
            0.0
        };
        let elevation = (cfg.elevation_max_deg
            + (cfg.elevation_min_deg - cfg.elevation_max_deg) * f)
            .to_radians();
        for a in 0..cfg.azimuth_steps {
            let azimuth = heading + a as f32 / cfg.azimuth_steps as f32 * TAU;
            let dir = Vec3::from_angles(azimuth, elevation);
            // Draw the random numbers for every beam so a return does not shift the stream.
            let noise = gaussian(rng) * cfg.range_noise_m;
            let keep = rng.gen::<f32>() >= cfg.dropout;
            let jitter = gaussian(rng) * 0.02;
            let Some(hit) = scene.cast(&Ray { origin, dir }, cfg.max_range_m) else {
                continue;
            };
            if !keep {
                continue;
            }
            let reflectivity = match hit.target {
                Target::Ground => ground.kind_at(hit.point.x, hit.point.y).reflectivity(),
                Target::Primitive { index, .. } => {
                    scene.primitives()[index as usize].material.reflectivity()
                }
            };
            let incidence = hit.normal.dot(dir).abs();
            let intensity = (reflectivity * (0.35 + 0.65 * incidence) + jitter).clamp(0.0, 1.0);
            let p = origin + dir * (hit.t + noise);
            out.push([p.x, p.y, p.z, intensity]);
        }
    }
    out
}
