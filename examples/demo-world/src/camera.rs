//! The 360-degree equirectangular camera: ray casting with supersampling, a sky gradient with
//! a sun, Lambertian shading with ambient light and cast shadows, window grids on facades and
//! distance haze.
//!
//! Image convention (fixed): an image is `H` rows by `W` columns of RGB8.
//! - Row `r` covers elevations from `90 - 180 r / H` down to `90 - 180 (r + 1) / H` degrees:
//!   row 0 looks straight up, row `H - 1` straight down, the horizon lies between rows
//!   `H / 2 - 1` and `H / 2`.
//! - Column `c` covers azimuths (relative to the heading, counter-clockwise positive, i.e.
//!   positive = to the left) from `180 - 360 c / W` down to `180 - 360 (c + 1) / W` degrees:
//!   column 0 starts looking backwards, column `W / 4` starts at the left (+90), column `W / 2`
//!   starts straight ahead, column `3 W / 4` at the right (-90). Azimuth thus *decreases* as
//!   columns increase, as in an ordinary panorama seen from inside the car (not mirrored):
//!   things on the vehicle's left appear left of the image centre.
//! - Each pixel averages `supersample x supersample` rays on a regular sub-grid.

use crate::geom::{Ray, Vec3};
use crate::ground::GroundMap;
use crate::noise::{hash01, value_noise};
use crate::scene::{FacadeStyle, Hit, Material, Scene, Target, EPS};
use crate::traversal::Lighting;
use image::{Rgb, RgbImage};
use std::f32::consts::{PI, TAU};

/// Camera parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraConfig {
    /// Rows.
    pub height_px: u32,
    /// Columns.
    pub width_px: u32,
    /// Rays per pixel along each axis.
    pub supersample: u32,
    /// Height of the camera centre above the ground, metres.
    pub height_m: f32,
}

/// Beyond this distance nothing is drawn but haze and sky, metres.
const FAR_M: f32 = 600.0;

/// The world direction of image coordinates (`col`, `row` in pixels, fractional) for a camera
/// with heading `heading`, in an image of `w` x `h`.
pub fn pixel_direction(col: f32, row: f32, w: u32, h: u32, heading: f32) -> Vec3 {
    let elevation = PI * 0.5 - row / h as f32 * PI;
    let azimuth = heading + PI - col / w as f32 * TAU;
    Vec3::from_angles(azimuth, elevation)
}

/// Renders the panorama seen from (x, y) at camera height, looking along `heading`.
pub fn render(
    scene: &Scene,
    ground: &GroundMap,
    light: &Lighting,
    cam: &CameraConfig,
    x: f32,
    y: f32,
    heading: f32,
) -> RgbImage {
    let (w, h, ss) = (cam.width_px, cam.height_px, cam.supersample.max(1));
    let origin = Vec3::new(x, y, cam.height_m);
    let inv = 1.0 / (ss * ss) as f32;
    let mut img = RgbImage::new(w, h);
    for row in 0..h {
        for col in 0..w {
            let mut acc = [0.0f32; 3];
            for j in 0..ss {
                for i in 0..ss {
                    let (u, v) = ((i as f32 + 0.5) / ss as f32, (j as f32 + 0.5) / ss as f32);
                    let dir = pixel_direction(col as f32 + u, row as f32 + v, w, h, heading);
                    let c = trace(scene, ground, light, &Ray { origin, dir });
                    acc = [acc[0] + c[0], acc[1] + c[1], acc[2] + c[2]];
                }
            }
            let px = acc.map(|a| ((a * inv).clamp(0.0, 1.0) * 255.0 + 0.5) as u8);
            img.put_pixel(col, row, Rgb(px));
        }
    }
    img
}

/// The colour seen along one ray.
fn trace(scene: &Scene, ground: &GroundMap, light: &Lighting, ray: &Ray) -> [f32; 3] {
    let Some(hit) = scene.cast(ray, FAR_M) else {
        return sky(light, ray.dir);
    };
    let (albedo, glass) = albedo(scene, ground, &hit);
    let mut n = hit.normal;
    if n.dot(ray.dir) > 0.0 {
        n = -n;
    }
    let ndl = n.dot(light.sun_dir);
    let direct = if ndl > 0.0 {
        let shadow = Ray {
            origin: hit.point + n * (EPS * 20.0),
            dir: light.sun_dir,
        };
        if scene.occluded(&shadow, FAR_M) {
            0.0
        } else {
            ndl
        }
    } else {
        0.0
    };
    let sky_view = 0.7 + 0.3 * n.z.max(0.0);
    let mut c = [0.0f32; 3];
    for k in 0..3 {
        c[k] = albedo[k] * (light.ambient[k] * sky_view + light.sun[k] * direct);
    }
    if glass {
        let d = ray.dir;
        let r = d - n * (2.0 * d.dot(n));
        let s = sky(light, Vec3::new(r.x, r.y, r.z.abs()));
        c = [c[0] + 0.25 * s[0], c[1] + 0.25 * s[1], c[2] + 0.25 * s[2]];
    }
    let haze = (-hit.t / 320.0).exp();
    [0, 1, 2].map(|k| c[k] * haze + light.horizon[k] * (1.0 - haze))
}

/// The sky colour in a direction: a horizon-to-zenith gradient plus the sun's disc and glow.
pub fn sky(light: &Lighting, d: Vec3) -> [f32; 3] {
    let t = d.z.max(0.0).sqrt();
    let mut c = [0, 1, 2].map(|k| light.horizon[k] * (1.0 - t) + light.zenith[k] * t);
    if light.sun_glow > 0.0 {
        let a = d.dot(light.sun_dir).max(0.0);
        let g = light.sun_glow * (4.0 * a.powi(512) + 0.25 * a.powi(16));
        c = [0, 1, 2].map(|k| c[k] + light.sun[k] * g);
    }
    c
}

/// Surface colour at a hit and whether it is glass (gets a sky reflection).
fn albedo(scene: &Scene, ground: &GroundMap, hit: &Hit) -> ([f32; 3], bool) {
    let p = hit.point;
    let Target::Primitive {
        index,
        face_u,
        face_len,
    } = hit.target
    else {
        return (ground.colour_at(p.x, p.y), false);
    };
    let prim = &scene.primitives()[index as usize];
    match prim.material {
        Material::Facade(style) => {
            if hit.normal.z > 0.5 {
                let n = 0.9 + 0.2 * value_noise(p.x * 0.5, p.y * 0.5, 21);
                (style.roof.map(|v| v * n), false)
            } else {
                facade(&style, face_u, p.z, face_len, prim.top())
            }
        }
        Material::Plain { colour, .. } => (colour, false),
        Material::Foliage { colour } => {
            let n = 0.7 + 0.6 * value_noise(p.x * 1.7 + p.z, p.y * 1.7 - p.z, 22);
            (colour.map(|v| v * n), false)
        }
        Material::CarBody { colour } => (colour, false),
        Material::CarGlass => ([0.07, 0.08, 0.10], true),
        Material::Fence { colour } => {
            let slat = (face_u / 0.2).fract() < 0.55;
            (colour.map(|v| if slat { v } else { v * 0.55 }), false)
        }
    }
}

/// A building wall: shop fronts or windows on the ground floor, a window grid above, a
/// cornice line at each floor and a parapet at the top.
fn facade(s: &FacadeStyle, u: f32, z: f32, len: f32, top: f32) -> ([f32; 3], bool) {
    let grain = 0.94 + 0.1 * value_noise(u * 0.8, z * 0.8, s.salt);
    let wall = s.wall.map(|v| v * grain);
    if z > top - 0.6 {
        return (wall.map(|v| v * 0.8), false);
    }
    let columns = |pitch: f32| {
        let n = (len / pitch).round().max(1.0);
        let p = len / n;
        ((u / p).floor(), (u / p).fract())
    };
    if z < s.ground_floor {
        if s.shop_front {
            if z > s.ground_floor - 0.7 {
                return (s.sign, false);
            }
            let (_, f) = columns(4.5);
            if z > 0.3 && z < s.ground_floor - 0.9 && f > 0.07 && f < 0.93 {
                return (s.glass.map(|v| v * 1.4), true);
            }
            return (wall.map(|v| v * 0.75), false);
        }
        let zz = z / s.ground_floor;
        let (_, f) = columns(s.window_spacing);
        if (0.3..0.78).contains(&zz) && (f - 0.5).abs() < s.window_width * 0.5 {
            return (s.glass, true);
        }
        return (wall, false);
    }
    let fz = (z - s.ground_floor) / s.floor_height;
    let (floor, zz) = (fz.floor(), fz.fract());
    if zz < 0.06 {
        return (wall.map(|v| v * 0.78), false);
    }
    let (ci, f) = columns(s.window_spacing);
    let (lo, hi) = (0.55 - s.window_height * 0.5, 0.55 + s.window_height * 0.5);
    let half = s.window_width * 0.5;
    if zz > lo && zz < hi && (f - 0.5).abs() < half {
        let pitch = len / (len / s.window_spacing).round().max(1.0);
        let edge = ((f - 0.5).abs() - half).abs() * pitch < 0.07
            || (zz - lo).min(hi - zz) * s.floor_height < 0.07;
        if edge {
            return ([0.88, 0.87, 0.84], false);
        }
        let h = hash01(ci as i32, floor as i32, s.salt);
        return if h < 0.15 {
            ([0.78, 0.74, 0.64], false)
        } else if h < 0.22 {
            ([0.85, 0.72, 0.45], false)
        } else {
            (s.glass, true)
        };
    }
    (wall, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_directions_follow_the_documented_convention() {
        let (w, h) = (128, 64);
        let heading = 0.7f32;
        let fwd = pixel_direction(w as f32 / 2.0, h as f32 / 2.0, w, h, heading);
        assert!(
            (fwd.x - heading.cos()).abs() < 1e-5
                && (fwd.y - heading.sin()).abs() < 1e-5
                && fwd.z.abs() < 1e-5
        );
        let left = pixel_direction(w as f32 / 4.0, h as f32 / 2.0, w, h, heading);
        let l = heading + PI / 2.0;
        assert!((left.x - l.cos()).abs() < 1e-5 && (left.y - l.sin()).abs() < 1e-5);
        let back = pixel_direction(0.0, h as f32 / 2.0, w, h, heading);
        assert!((back.x + heading.cos()).abs() < 1e-5);
        assert!((pixel_direction(3.0, 0.0, w, h, heading).z - 1.0).abs() < 1e-6);
        assert!((pixel_direction(3.0, h as f32, w, h, heading).z + 1.0).abs() < 1e-6);
    }
}
