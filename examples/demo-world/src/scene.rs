//! Scene primitives (oriented boxes, vertical cylinders, vertical ellipsoids), their materials,
//! and a uniform 2D grid over the town that makes ray casting fast. The ground is the plane
//! z = 0 and is not a primitive: its look comes from the [`crate::ground::GroundMap`].

use crate::geom::{Ray, Vec3};

/// The look of a building: wall colour, a grid of windows per floor, a flat roof.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FacadeStyle {
    /// Wall colour (RGB in [0, 1]).
    pub wall: [f32; 3],
    /// Roof colour.
    pub roof: [f32; 3],
    /// Window glass colour.
    pub glass: [f32; 3],
    /// Height of the upper floors, metres.
    pub floor_height: f32,
    /// Height of the ground floor, metres.
    pub ground_floor: f32,
    /// Horizontal window pitch, metres.
    pub window_spacing: f32,
    /// Window width as a fraction of the pitch.
    pub window_width: f32,
    /// Window height as a fraction of the floor height.
    pub window_height: f32,
    /// Whether the ground floor is a shop front (large windows, a sign band).
    pub shop_front: bool,
    /// Shop sign colour (used when `shop_front`).
    pub sign: [f32; 3],
    /// Salt for per-window variation (curtains, lit rooms).
    pub salt: u32,
}

/// What a surface looks like to the camera and how it reflects the LiDAR.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Material {
    /// A building: walls with windows, a flat roof.
    Facade(FacadeStyle),
    /// A plain matte surface (walls, poles, trunks, benches, billboards).
    Plain {
        /// Colour.
        colour: [f32; 3],
        /// LiDAR reflectivity in [0, 1].
        reflectivity: f32,
    },
    /// Tree foliage.
    Foliage {
        /// Colour.
        colour: [f32; 3],
    },
    /// A car body.
    CarBody {
        /// Paint colour.
        colour: [f32; 3],
    },
    /// Car windows.
    CarGlass,
    /// A fence: vertical slats.
    Fence {
        /// Colour.
        colour: [f32; 3],
    },
}

impl Material {
    /// LiDAR reflectivity in [0, 1] (the intensity before the incidence-angle factor).
    pub fn reflectivity(&self) -> f32 {
        match self {
            Material::Facade(_) => 0.35,
            Material::Plain { reflectivity, .. } => *reflectivity,
            Material::Foliage { .. } => 0.22,
            Material::CarBody { .. } => 0.55,
            Material::CarGlass => 0.08,
            Material::Fence { .. } => 0.45,
        }
    }
}

/// The geometry of a primitive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// A box with a vertical axis, rotated by a yaw about its centre.
    Box {
        /// Centre x.
        cx: f32,
        /// Centre y.
        cy: f32,
        /// Half extent along the box's local x.
        hx: f32,
        /// Half extent along the box's local y.
        hy: f32,
        /// cos(yaw).
        cos: f32,
        /// sin(yaw).
        sin: f32,
        /// Bottom.
        z0: f32,
        /// Top.
        z1: f32,
    },
    /// A vertical cylinder with a top cap.
    Cylinder {
        /// Axis x.
        cx: f32,
        /// Axis y.
        cy: f32,
        /// Radius.
        r: f32,
        /// Bottom.
        z0: f32,
        /// Top.
        z1: f32,
    },
    /// An ellipsoid of revolution about a vertical axis: horizontal radius `r`, vertical `r * sz`.
    Ellipsoid {
        /// Centre.
        c: Vec3,
        /// Horizontal radius.
        r: f32,
        /// Vertical over horizontal radius.
        sz: f32,
    },
}

/// A shape with its material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Primitive {
    /// Geometry.
    pub shape: Shape,
    /// Look and reflectivity.
    pub material: Material,
}

impl Primitive {
    /// A box of half extents `hx`, `hy` rotated by `yaw` (radians) about (cx, cy), from z0 to z1.
    #[allow(clippy::too_many_arguments)]
    pub fn boxed(
        cx: f32,
        cy: f32,
        hx: f32,
        hy: f32,
        yaw: f32,
        z0: f32,
        z1: f32,
        material: Material,
    ) -> Self {
        let (sin, cos) = yaw.sin_cos();
        let shape = Shape::Box {
            cx,
            cy,
            hx,
            hy,
            cos,
            sin,
            z0,
            z1,
        };
        Self { shape, material }
    }

    /// An axis-aligned box from its plan-view corners.
    pub fn aabb(x0: f32, y0: f32, x1: f32, y1: f32, z0: f32, z1: f32, material: Material) -> Self {
        let (cx, cy) = ((x0 + x1) * 0.5, (y0 + y1) * 0.5);
        Self::boxed(
            cx,
            cy,
            (x1 - x0).abs() * 0.5,
            (y1 - y0).abs() * 0.5,
            0.0,
            z0,
            z1,
            material,
        )
    }

    /// A vertical cylinder.
    pub fn cylinder(cx: f32, cy: f32, r: f32, z0: f32, z1: f32, material: Material) -> Self {
        Self {
            shape: Shape::Cylinder { cx, cy, r, z0, z1 },
            material,
        }
    }

    /// A vertical ellipsoid.
    pub fn ellipsoid(c: Vec3, r: f32, sz: f32, material: Material) -> Self {
        Self {
            shape: Shape::Ellipsoid { c, r, sz },
            material,
        }
    }

    /// Plan-view bounding box (x0, y0, x1, y1).
    pub fn bounds_2d(&self) -> [f32; 4] {
        match self.shape {
            Shape::Box {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
                ..
            } => {
                let ex = hx * cos.abs() + hy * sin.abs();
                let ey = hx * sin.abs() + hy * cos.abs();
                [cx - ex, cy - ey, cx + ex, cy + ey]
            }
            Shape::Cylinder { cx, cy, r, .. } => [cx - r, cy - r, cx + r, cy + r],
            Shape::Ellipsoid { c, r, .. } => [c.x - r, c.y - r, c.x + r, c.y + r],
        }
    }

    /// Highest z of the primitive.
    pub fn top(&self) -> f32 {
        match self.shape {
            Shape::Box { z1, .. } | Shape::Cylinder { z1, .. } => z1,
            Shape::Ellipsoid { c, r, sz } => c.z + r * sz,
        }
    }

    /// Whether the plan-view point lies inside the primitive's footprint grown by `pad` metres.
    pub fn covers_2d(&self, x: f32, y: f32, pad: f32) -> bool {
        match self.shape {
            Shape::Box {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
                ..
            } => {
                let (dx, dy) = (x - cx, y - cy);
                (dx * cos + dy * sin).abs() <= hx + pad && (-dx * sin + dy * cos).abs() <= hy + pad
            }
            Shape::Cylinder { cx, cy, r, .. } => {
                (x - cx).powi(2) + (y - cy).powi(2) <= (r + pad).powi(2)
            }
            Shape::Ellipsoid { c, r, .. } => {
                (x - c.x).powi(2) + (y - c.y).powi(2) <= (r + pad).powi(2)
            }
        }
    }

    /// The nearest intersection with parameter in (t_min, t_max).
    fn intersect(&self, ray: &Ray, t_min: f32, t_max: f32) -> Option<SurfaceHit> {
        match self.shape {
            Shape::Box {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
                z0,
                z1,
            } => {
                let (ox, oy) = (ray.origin.x - cx, ray.origin.y - cy);
                let o = [
                    ox * cos + oy * sin,
                    -ox * sin + oy * cos,
                    ray.origin.z - (z0 + z1) * 0.5,
                ];
                let d = [
                    ray.dir.x * cos + ray.dir.y * sin,
                    -ray.dir.x * sin + ray.dir.y * cos,
                    ray.dir.z,
                ];
                let h = [hx, hy, (z1 - z0) * 0.5];
                let (mut t_near, mut t_far, mut axis, mut sign) =
                    (f32::NEG_INFINITY, f32::INFINITY, 0, 1.0);
                for a in 0..3 {
                    if d[a].abs() < 1e-12 {
                        if o[a].abs() > h[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / d[a];
                    let (mut ta, mut tb) = ((-h[a] - o[a]) * inv, (h[a] - o[a]) * inv);
                    let mut s = -1.0;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                        s = 1.0;
                    }
                    if ta > t_near {
                        t_near = ta;
                        axis = a;
                        sign = s;
                    }
                    t_far = t_far.min(tb);
                }
                if t_near > t_far || t_near <= t_min || t_near >= t_max {
                    return None;
                }
                let local = [o[0] + d[0] * t_near, o[1] + d[1] * t_near];
                let (normal, face_u, face_len) = match axis {
                    0 => (
                        Vec3::new(sign * cos, sign * sin, 0.0),
                        local[1] * sign + hy,
                        2.0 * hy,
                    ),
                    1 => (
                        Vec3::new(-sign * sin, sign * cos, 0.0),
                        hx - local[0] * sign,
                        2.0 * hx,
                    ),
                    _ => (Vec3::new(0.0, 0.0, sign), 0.0, 0.0),
                };
                Some(SurfaceHit {
                    t: t_near,
                    normal,
                    face_u,
                    face_len,
                })
            }
            Shape::Cylinder { cx, cy, r, z0, z1 } => {
                let (ox, oy) = (ray.origin.x - cx, ray.origin.y - cy);
                let (dx, dy) = (ray.dir.x, ray.dir.y);
                let a = dx * dx + dy * dy;
                let mut best: Option<SurfaceHit> = None;
                if a > 1e-12 {
                    let b = ox * dx + oy * dy;
                    let c = ox * ox + oy * oy - r * r;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let z = ray.origin.z + ray.dir.z * t;
                        if t > t_min && t < t_max && z >= z0 && z <= z1 {
                            let n = Vec3::new((ox + dx * t) / r, (oy + dy * t) / r, 0.0);
                            let u = (n.y.atan2(n.x) + std::f32::consts::PI) * r;
                            best = Some(SurfaceHit {
                                t,
                                normal: n,
                                face_u: u,
                                face_len: std::f32::consts::TAU * r,
                            });
                        }
                    }
                }
                if ray.dir.z < 0.0 && ray.origin.z > z1 {
                    let t = (z1 - ray.origin.z) / ray.dir.z;
                    let (px, py) = (ox + dx * t, oy + dy * t);
                    if t > t_min
                        && t < t_max
                        && px * px + py * py <= r * r
                        && best.is_none_or(|b| t < b.t)
                    {
                        best = Some(SurfaceHit {
                            t,
                            normal: Vec3::new(0.0, 0.0, 1.0),
                            face_u: 0.0,
                            face_len: 0.0,
                        });
                    }
                }
                best
            }
            Shape::Ellipsoid { c, r, sz } => {
                let o = ray.origin - c;
                let o = Vec3::new(o.x, o.y, o.z / sz);
                let d = Vec3::new(ray.dir.x, ray.dir.y, ray.dir.z / sz);
                let a = d.dot(d);
                let b = o.dot(d);
                let cc = o.dot(o) - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= t_min || t >= t_max {
                    return None;
                }
                let p = o + d * t;
                let normal = Vec3::new(p.x, p.y, p.z / sz).normalized();
                Some(SurfaceHit {
                    t,
                    normal,
                    face_u: 0.0,
                    face_len: 0.0,
                })
            }
        }
    }
}

/// Where a ray hit a primitive's surface.
#[derive(Clone, Copy, Debug)]
struct SurfaceHit {
    t: f32,
    normal: Vec3,
    face_u: f32,
    face_len: f32,
}

/// What a ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    /// The ground plane z = 0.
    Ground,
    /// A primitive, with the horizontal position along the hit face (`face_u` in metres from
    /// one edge, `face_len` the face's width; both 0 on horizontal faces).
    Primitive {
        /// Index into [`Scene::primitives`].
        index: u32,
        /// Metres along the face.
        face_u: f32,
        /// Width of the face.
        face_len: f32,
    },
}

/// A ray hit.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Distance along the ray.
    pub t: f32,
    /// World point.
    pub point: Vec3,
    /// Unit outward surface normal.
    pub normal: Vec3,
    /// What was hit.
    pub target: Target,
}

/// Primitives in a uniform plan-view grid; each cell lists the primitives whose plan-view
/// bounding box overlaps it (compressed rows: `offsets[c]..offsets[c + 1]` into `items`).
#[derive(Clone, Debug)]
pub struct Scene {
    primitives: Vec<Primitive>,
    x0: f32,
    y0: f32,
    cell: f32,
    nx: usize,
    ny: usize,
    offsets: Vec<u32>,
    items: Vec<u32>,
    cell_top: Vec<f32>,
    max_z: f32,
}

/// Per-thread stamps of the primitives one ray has already tested ("mailboxing"): a primitive
/// spanning several cells is intersected once per ray.
struct Mailbox {
    stamp: u32,
    seen: Vec<u32>,
}

thread_local! {
    static MAILBOX: std::cell::RefCell<Mailbox> = const { std::cell::RefCell::new(Mailbox { stamp: 0, seen: Vec::new() }) };
}

/// Offset that keeps secondary rays from re-hitting the surface they start on.
pub const EPS: f32 = 1e-3;

impl Scene {
    /// Builds the grid (cell size `cell` metres) over all primitives.
    pub fn new(primitives: Vec<Primitive>, cell: f32) -> Self {
        let mut b = [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ];
        let mut max_z: f32 = 0.0;
        for p in &primitives {
            let q = p.bounds_2d();
            b = [
                b[0].min(q[0]),
                b[1].min(q[1]),
                b[2].max(q[2]),
                b[3].max(q[3]),
            ];
            max_z = max_z.max(p.top());
        }
        if primitives.is_empty() {
            b = [0.0, 0.0, cell, cell];
        }
        let nx = (((b[2] - b[0]) / cell).ceil() as usize).max(1);
        let ny = (((b[3] - b[1]) / cell).ceil() as usize).max(1);
        let cell_range = |lo: f32, hi: f32, origin: f32, n: usize| {
            let a = (((lo - origin) / cell).floor().max(0.0) as usize).min(n - 1);
            let z = (((hi - origin) / cell).floor().max(0.0) as usize).min(n - 1);
            a..=z
        };
        let mut counts = vec![0u32; nx * ny + 1];
        let mut spans = Vec::with_capacity(primitives.len());
        for p in &primitives {
            let q = p.bounds_2d();
            let (rx, ry) = (
                cell_range(q[0], q[2], b[0], nx),
                cell_range(q[1], q[3], b[1], ny),
            );
            for iy in ry.clone() {
                for ix in rx.clone() {
                    counts[iy * nx + ix + 1] += 1;
                }
            }
            spans.push((rx, ry));
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; counts[nx * ny] as usize];
        let mut cell_top = vec![0.0f32; nx * ny];
        for (i, (rx, ry)) in spans.into_iter().enumerate() {
            for iy in ry {
                for ix in rx.clone() {
                    let c = iy * nx + ix;
                    items[fill[c] as usize] = i as u32;
                    fill[c] += 1;
                    cell_top[c] = cell_top[c].max(primitives[i].top());
                }
            }
        }
        Self {
            primitives,
            x0: b[0],
            y0: b[1],
            cell,
            nx,
            ny,
            offsets: counts,
            items,
            cell_top,
            max_z,
        }
    }

    /// All primitives, in insertion order.
    pub fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    /// The nearest hit with distance in (0, t_max), the ground plane included.
    pub fn cast(&self, ray: &Ray, t_max: f32) -> Option<Hit> {
        let t_ground = if ray.dir.z < -1e-9 {
            -ray.origin.z / ray.dir.z
        } else {
            f32::INFINITY
        };
        let limit = t_max.min(t_ground);
        if let Some((index, h)) = self.nearest_primitive(ray, limit) {
            let point = ray.at(h.t);
            let target = Target::Primitive {
                index,
                face_u: h.face_u,
                face_len: h.face_len,
            };
            return Some(Hit {
                t: h.t,
                point,
                normal: h.normal,
                target,
            });
        }
        (t_ground < t_max && t_ground > 0.0).then(|| Hit {
            t: t_ground,
            point: ray.at(t_ground),
            normal: Vec3::new(0.0, 0.0, 1.0),
            target: Target::Ground,
        })
    }

    /// Whether any primitive blocks the ray before `t_max` (the ground is ignored).
    pub fn occluded(&self, ray: &Ray, t_max: f32) -> bool {
        self.nearest_primitive(ray, t_max).is_some()
    }

    /// Walks the grid cells the ray crosses (2D DDA) and returns the nearest primitive hit.
    fn nearest_primitive(&self, ray: &Ray, t_max: f32) -> Option<(u32, SurfaceHit)> {
        let (o, d) = (ray.origin, ray.dir);
        let mut limit = t_max;
        if d.z > 1e-9 {
            if o.z >= self.max_z {
                return None;
            }
            limit = limit.min((self.max_z - o.z) / d.z);
        } else if o.z > self.max_z && d.z > -1e-9 {
            return None;
        }
        // Clip to the grid's rectangle.
        let (gx1, gy1) = (
            self.x0 + self.nx as f32 * self.cell,
            self.y0 + self.ny as f32 * self.cell,
        );
        let (mut t0, mut t1) = (0.0f32, limit);
        for (oa, da, lo, hi) in [(o.x, d.x, self.x0, gx1), (o.y, d.y, self.y0, gy1)] {
            if da.abs() < 1e-12 {
                if oa < lo || oa > hi {
                    return None;
                }
            } else {
                let (mut ta, mut tb) = ((lo - oa) / da, (hi - oa) / da);
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                t0 = t0.max(ta);
                t1 = t1.min(tb);
            }
        }
        if t0 > t1 {
            return None;
        }
        let p = ray.at(t0);
        let clampi = |v: f32, n: usize| (v.floor().max(0.0) as usize).min(n - 1) as isize;
        let mut ix = clampi((p.x - self.x0) / self.cell, self.nx);
        let mut iy = clampi((p.y - self.y0) / self.cell, self.ny);
        let axis = |da: f32, oa: f32, i: isize, origin: f32| -> (isize, f32, f32) {
            if da > 1e-12 {
                (
                    1,
                    (origin + (i + 1) as f32 * self.cell - oa) / da,
                    self.cell / da,
                )
            } else if da < -1e-12 {
                (
                    -1,
                    (origin + i as f32 * self.cell - oa) / da,
                    -self.cell / da,
                )
            } else {
                (0, f32::INFINITY, f32::INFINITY)
            }
        };
        let (sx, mut next_x, delta_x) = axis(d.x, o.x, ix, self.x0);
        let (sy, mut next_y, delta_y) = axis(d.y, o.y, iy, self.y0);
        MAILBOX.with_borrow_mut(|mb| {
            mb.stamp = mb.stamp.wrapping_add(1);
            if mb.stamp == 0 || mb.seen.len() < self.primitives.len() {
                mb.seen.clear();
                mb.seen
                    .resize(self.primitives.len().max(mb.seen.capacity()), 0);
                mb.stamp = 1;
            }
            let stamp = mb.stamp;
            let seen = &mut mb.seen;
            let mut best: Option<(u32, SurfaceHit)> = None;
            let mut t_enter = t0;
            loop {
                let c = iy as usize * self.nx + ix as usize;
                let cell_exit = next_x.min(next_y);
                // The lowest point of the ray within this cell; skip the cell if it is above
                // everything in it.
                let z_low = o.z
                    + d.z
                        * if d.z < 0.0 {
                            cell_exit.min(t1)
                        } else {
                            t_enter
                        };
                if z_low <= self.cell_top[c] {
                    for &i in &self.items[self.offsets[c] as usize..self.offsets[c + 1] as usize] {
                        if seen[i as usize] == stamp {
                            continue;
                        }
                        seen[i as usize] = stamp;
                        let t_cap = best.map_or(limit, |b| b.1.t);
                        if let Some(h) = self.primitives[i as usize].intersect(ray, EPS, t_cap) {
                            best = Some((i, h));
                        }
                    }
                }
                t_enter = cell_exit;
                if best.is_some_and(|b| b.1.t <= cell_exit) || cell_exit >= t1 {
                    return best;
                }
                if next_x < next_y {
                    ix += sx;
                    next_x += delta_x;
                    if ix < 0 || ix >= self.nx as isize {
                        return best;
                    }
                } else {
                    iy += sy;
                    next_y += delta_y;
                    if iy < 0 || iy >= self.ny as isize {
                        return best;
                    }
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plain() -> Material {
        Material::Plain {
            colour: [0.5; 3],
            reflectivity: 0.5,
        }
    }

    /// Brute force over all primitives, for comparison with the grid walk.
    fn brute(scene: &Scene, ray: &Ray, t_max: f32) -> Option<f32> {
        scene
            .primitives
            .iter()
            .filter_map(|p| p.intersect(ray, EPS, t_max))
            .map(|h| h.t)
            .reduce(f32::min)
    }

    #[test]
    fn grid_walk_matches_brute_force() {
        let mut prims = Vec::new();
        for i in 0..40 {
            let (x, y) = ((i % 8) as f32 * 9.0, (i / 8) as f32 * 11.0);
            prims.push(Primitive::boxed(
                x,
                y,
                2.0 + (i % 3) as f32,
                1.5,
                i as f32 * 0.3,
                0.0,
                3.0 + i as f32 * 0.2,
                plain(),
            ));
            prims.push(Primitive::cylinder(
                x + 4.0,
                y + 4.0,
                0.3,
                0.0,
                5.0,
                plain(),
            ));
            prims.push(Primitive::ellipsoid(
                Vec3::new(x - 3.0, y + 5.0, 4.0),
                2.0,
                0.8,
                plain(),
            ));
        }
        let scene = Scene::new(prims, 4.0);
        let mut hits = 0;
        for k in 0..2000 {
            let az = k as f32 * 0.7131;
            let el = ((k * 37) % 100) as f32 / 100.0 * 1.2 - 0.6;
            let origin = Vec3::new(30.0 + (k % 13) as f32, 20.0 + (k % 7) as f32, 1.8);
            let ray = Ray {
                origin,
                dir: Vec3::from_angles(az, el),
            };
            let grid = scene.nearest_primitive(&ray, 80.0).map(|h| h.1.t);
            assert_eq!(grid, brute(&scene, &ray, 80.0), "ray {k}");
            hits += grid.is_some() as usize;
        }
        assert!(hits > 500, "too few hits to mean anything: {hits}");
    }

    #[test]
    fn box_normal_points_at_the_ray() {
        let scene = Scene::new(
            vec![Primitive::aabb(5.0, -1.0, 6.0, 1.0, 0.0, 3.0, plain())],
            4.0,
        );
        let ray = Ray {
            origin: Vec3::new(0.0, 0.0, 1.0),
            dir: Vec3::new(1.0, 0.0, 0.0),
        };
        let hit = scene.cast(&ray, 100.0).expect("hits the box");
        assert!((hit.t - 5.0).abs() < 1e-4);
        assert!((hit.normal.x + 1.0).abs() < 1e-6);
        let down = Ray {
            origin: Vec3::new(0.0, 0.0, 1.0),
            dir: Vec3::new(0.0, 0.6, -0.8),
        };
        assert_eq!(
            scene.cast(&down, 100.0).map(|h| h.target),
            Some(Target::Ground)
        );
    }
}
