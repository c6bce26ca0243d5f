//! The town in plan view: ground, roofs, trees, cars and poles, with helpers to draw the
//! drives, the held-out region and any dots a caller wants (e.g. correct and wrong matches).

use crate::scene::{Material, Shape};
use crate::traversal::Traversal;
use crate::World;
use image::{Rgb, RgbImage};

/// Pixels per metre of the top-down picture.
pub const PX_PER_M: f32 = 2.0;

/// Maps world metres to picture pixels: x to the right, north up.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldToPixel {
    /// World x of the picture's left edge.
    pub x0: f32,
    /// World y of the picture's top edge.
    pub y1: f32,
    /// Scale.
    pub px_per_m: f32,
}

impl WorldToPixel {
    /// Pixel coordinates (column, row; fractional) of a world point.
    pub fn apply(&self, x: f32, y: f32) -> (f32, f32) {
        ((x - self.x0) * self.px_per_m, (self.y1 - y) * self.px_per_m)
    }

    /// World point at the centre of a pixel.
    pub fn inverse(&self, col: u32, row: u32) -> (f32, f32) {
        (
            self.x0 + (col as f32 + 0.5) / self.px_per_m,
            self.y1 - (row as f32 + 0.5) / self.px_per_m,
        )
    }
}

/// A top-down picture and its transform.
#[derive(Clone, Debug)]
pub struct TopDown {
    /// The picture.
    pub image: RgbImage,
    /// World to pixel.
    pub transform: WorldToPixel,
}

impl TopDown {
    /// A filled disc of `radius_px` around a world point.
    pub fn dot(&mut self, x: f32, y: f32, radius_px: f32, colour: [u8; 3]) {
        let (cx, cy) = self.transform.apply(x, y);
        let r = radius_px.max(0.5);
        let (w, h) = (self.image.width() as i64, self.image.height() as i64);
        for row in (cy - r).floor() as i64..=(cy + r).ceil() as i64 {
            for col in (cx - r).floor() as i64..=(cx + r).ceil() as i64 {
                let (dx, dy) = (col as f32 + 0.5 - cx, row as f32 + 0.5 - cy);
                if col >= 0 && row >= 0 && col < w && row < h && dx * dx + dy * dy <= r * r {
                    self.image.put_pixel(col as u32, row as u32, Rgb(colour));
                }
            }
        }
    }

    /// A line between world points, `width_px` wide.
    pub fn line(&mut self, a: [f32; 2], b: [f32; 2], width_px: f32, colour: [u8; 3]) {
        let (pa, pb) = (
            self.transform.apply(a[0], a[1]),
            self.transform.apply(b[0], b[1]),
        );
        let len_px = ((pb.0 - pa.0).powi(2) + (pb.1 - pa.1).powi(2)).sqrt();
        let n = (len_px * 2.0).ceil().max(1.0) as usize;
        for k in 0..=n {
            let f = k as f32 / n as f32;
            self.dot(
                a[0] + (b[0] - a[0]) * f,
                a[1] + (b[1] - a[1]) * f,
                width_px * 0.5,
                colour,
            );
        }
    }

    /// A polyline through world points.
    pub fn polyline(&mut self, points: &[[f32; 2]], width_px: f32, colour: [u8; 3]) {
        for w in points.windows(2) {
            self.line(w[0], w[1], width_px, colour);
        }
    }

    /// The outline of a world rectangle.
    pub fn rect(&mut self, r: &crate::Rect, width_px: f32, colour: [u8; 3]) {
        let c = [
            [r.x0, r.y0],
            [r.x1, r.y0],
            [r.x1, r.y1],
            [r.x0, r.y1],
            [r.x0, r.y0],
        ];
        self.polyline(&c, width_px, colour);
    }
}

fn to_u8(c: [f32; 3]) -> [u8; 3] {
    c.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
}

/// The town in plan view with the mapping drive's parked cars, nothing drawn on top.
pub fn top_down(world: &World) -> TopDown {
    let bounds = world.town().ground.bounds();
    let transform = WorldToPixel {
        x0: bounds.x0,
        y1: bounds.y1,
        px_per_m: PX_PER_M,
    };
    let (w, h) = (
        (bounds.width() * PX_PER_M).round() as u32,
        (bounds.height() * PX_PER_M).round() as u32,
    );
    let ground = &world.town().ground;
    let mut image = RgbImage::from_fn(w, h, |col, row| {
        let (x, y) = transform.inverse(col, row);
        Rgb(to_u8(ground.kind_at(x, y).base_colour()))
    });
    // Lower things first so roofs and crowns cover what is under them.
    let prims = world.scene(Traversal::Map).primitives();
    let mut order: Vec<usize> = (0..prims.len()).collect();
    order.sort_by(|&a, &b| prims[a].top().total_cmp(&prims[b].top()).then(a.cmp(&b)));
    let pad = 0.5 / PX_PER_M;
    for i in order {
        let p = &prims[i];
        let colour = match p.material {
            Material::Facade(style) => {
                let lift = (p.top() / 30.0).min(1.0) * 0.35;
                style.roof.map(|v| v + lift)
            }
            Material::Plain { colour, .. }
            | Material::CarBody { colour }
            | Material::Fence { colour } => colour,
            Material::Foliage { colour } => colour.map(|v| v * 0.85),
            Material::CarGlass => continue,
        };
        let thin = match p.shape {
            Shape::Box { hx, hy, .. } => hx.min(hy) < pad,
            Shape::Cylinder { r, .. } => r < pad,
            Shape::Ellipsoid { .. } => false,
        };
        let b = p.bounds_2d();
        let (c0, r0) = transform.apply(b[0], b[3]);
        let (c1, r1) = transform.apply(b[2], b[1]);
        for row in r0.floor().max(0.0) as u32..(r1.ceil() as u32).min(h) {
            for col in c0.floor().max(0.0) as u32..(c1.ceil() as u32).min(w) {
                let (x, y) = transform.inverse(col, row);
                if p.covers_2d(x, y, if thin { pad } else { 0.0 }) {
                    image.put_pixel(col, row, Rgb(to_u8(colour)));
                }
            }
        }
    }
    TopDown { image, transform }
}

/// The picture written as `map.png`: [`top_down`] with the route (blue, start green, end red)
/// and the held-out region outlined in orange.
pub fn map_picture(world: &World) -> TopDown {
    let mut td = top_down(world);
    let points: Vec<[f32; 2]> = world.route().points().iter().step_by(4).copied().collect();
    td.polyline(&points, 2.0, [30, 80, 220]);
    td.rect(&world.test_region(), 2.0, [255, 140, 0]);
    if let (Some(a), Some(b)) = (points.first(), points.last()) {
        td.dot(a[0], a[1], 4.0, [20, 200, 40]);
        td.dot(b[0], b[1], 4.0, [220, 30, 30]);
    }
    td
}
