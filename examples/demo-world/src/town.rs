//! The town layout: a grid-ish street network (irregular spacing and widths), blocks of
//! different kinds with their buildings, trees, fences and walls, street furniture, parking
//! slots (filled per traversal by [`crate::traversal`]), the painted ground, and the drive
//! through it.
//!
//! The grid has 7 north-south streets (`xs`, west to east) and 6 east-west streets (`ys`, south
//! to north); the outer ones are narrow ring roads that are seen but not driven. Blocks are
//! indexed `(bx, by)` from the south-west, 6 x 5 of them; [`KINDS`] fixes which kind each is.
//!
//! The drive snakes along the four inner east-west streets (east, north, west, north, east,
//! north, west) and leaves the grid west along the northern street. With the default seed
//! (map pose ids; query ids are similar, offset by the map's count):
//! - easy, varied: ids 2-22 (downtown both sides), 75-135, 163-250 (downtown, houses);
//! - open, little structure: ids 27-46 (field on the right), 53-70 (park left, field right),
//!   140-157 (park), 255-274 (parking lot left);
//! - repetitive, aliased: ids 280-298 (identical row houses both sides) in training, and in
//!   the held-out northern street ids 344-381 (the same row houses both sides), then 387-407
//!   (parking lot, semi-open) and 412-457 (varied, easy).

use crate::geom::{Rect, Vec3};
use crate::ground::{GroundKind, GroundMap};
use crate::noise::rng_for;
use crate::scene::{FacadeStyle, Material, Primitive};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f32::consts::FRAC_PI_2;

/// Width of the sidewalks on both sides of every street, metres.
pub const SIDEWALK_M: f32 = 3.5;
/// Distance of a parked car's centre line from the road edge, metres.
const PARK_INSET_M: f32 = 1.1;

/// What fills a block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlockKind {
    /// Varied buildings of 2-9 floors around the perimeter, shop fronts, paved courtyard.
    Downtown,
    /// Detached houses with front yards, hedges and trees.
    Residential,
    /// Identical row houses, all from one template: perceptually aliased streets.
    Repetitive,
    /// Grass, paths, a fountain, scattered trees: little structure.
    Park,
    /// Open asphalt with parking stalls (cars change between drives) and light poles.
    ParkingLot,
    /// An open fenced field with a billboard and a shed: little structure.
    Field,
}

use BlockKind::{
    Downtown as D, Field as F, Park as P, ParkingLot as L, Repetitive as X, Residential as R,
};

/// Block kinds, `KINDS[by][bx]`, south row first. The drive covers the inner streets; its last
/// (held-out) street runs between rows 3 and 4: repetitive in the east, a parking lot in the
/// middle, varied in the west.
pub const KINDS: [[BlockKind; 6]; 5] = [
    [R, D, F, F, D, R],
    [R, D, D, P, R, D],
    [D, R, X, X, D, R],
    [R, D, L, X, X, D],
    [D, R, D, X, X, R],
];

/// One straight street of the grid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StreetLine {
    /// Coordinate of the centre line (x for north-south streets, y for east-west ones).
    pub pos: f32,
    /// Half the road width (kerb to kerb), metres.
    pub half_width: f32,
    /// Whether the drive uses this street (lane markings and crossings are painted).
    pub driven: bool,
}

/// A city block.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Block {
    /// Column from the west.
    pub bx: usize,
    /// Row from the south.
    pub by: usize,
    /// What fills it.
    pub kind: BlockKind,
    /// The area inside the sidewalks.
    pub interior: Rect,
}

/// A place where a car may be parked.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParkingSlot {
    /// Centre x.
    pub x: f32,
    /// Centre y.
    pub y: f32,
    /// Direction of the car's length, radians.
    pub yaw: f32,
    /// How far a car may be shifted along its length and stay in the slot, metres.
    pub slack: f32,
    /// Whether this is a parking-lot stall (fuller) rather than a kerb-side slot.
    pub in_lot: bool,
}

/// The generated town.
#[derive(Clone, Debug)]
pub struct Town {
    /// North-south streets, west to east.
    pub xs: Vec<StreetLine>,
    /// East-west streets, south to north.
    pub ys: Vec<StreetLine>,
    /// All blocks, row by row from the south-west.
    pub blocks: Vec<Block>,
    /// Everything that does not change between drives.
    pub statics: Vec<Primitive>,
    /// Parking places (cars differ per traversal).
    pub slots: Vec<ParkingSlot>,
    /// The painted ground.
    pub ground: GroundMap,
    /// The area of the world (ground map extent).
    pub bounds: Rect,
    /// Street-centre waypoints of the drive (intersections), in order.
    pub route_waypoints: Vec<[f32; 2]>,
    /// The held-out rectangle (the northern street with a bit of its approach).
    pub test_region: Rect,
}

/// Sub-seed tags of the town's random streams.
const TAG_LAYOUT: u64 = 0x4C41_594F;
const TAG_BLOCK: u64 = 0x424C_4F43;
const TAG_STREET: u64 = 0x5354_5245;
const TAG_TEMPLATE: u64 = 0x5445_4D50;

/// Builds the town for a seed.
pub fn generate(seed: u64) -> Town {
    let mut rng = rng_for(seed, TAG_LAYOUT, 0);
    let line = |pos: f32, base: f32, driven: bool, rng: &mut ChaCha8Rng| StreetLine {
        pos,
        half_width: base + if driven { rng.gen_range(0.0..0.6) } else { 0.0 },
        driven,
    };
    let mut xs = Vec::new();
    let mut x = 0.0;
    for (i, base) in [4.5, 6.0, 6.0, 7.0, 6.0, 6.0, 4.5].into_iter().enumerate() {
        xs.push(line(x, base, (1..=5).contains(&i), &mut rng));
        x += rng.gen_range(42.0..54.0);
    }
    let mut ys = Vec::new();
    let mut y = 0.0;
    for (j, base) in [4.5, 6.0, 7.0, 6.0, 6.0, 4.5].into_iter().enumerate() {
        ys.push(line(y, base, (1..=4).contains(&j), &mut rng));
        y += rng.gen_range(42.0..54.0);
    }
    let margin = 45.0;
    let bounds = Rect::new(
        xs[0].pos - margin,
        ys[0].pos - margin,
        xs[6].pos + margin,
        ys[5].pos + margin,
    );
    let mut town = Town {
        blocks: Vec::new(),
        statics: Vec::new(),
        slots: Vec::new(),
        ground: GroundMap::new(bounds, 0.25),
        bounds,
        route_waypoints: Vec::new(),
        test_region: Rect::new(bounds.x0, ys[3].pos + 14.0, bounds.x1, bounds.y1),
        xs,
        ys,
    };
    for (by, row) in KINDS.iter().enumerate() {
        for (bx, &kind) in row.iter().enumerate() {
            let (xa, xb, ya, yb) = (town.xs[bx], town.xs[bx + 1], town.ys[by], town.ys[by + 1]);
            let interior = Rect::new(
                xa.pos + xa.half_width + SIDEWALK_M,
                ya.pos + ya.half_width + SIDEWALK_M,
                xb.pos - xb.half_width - SIDEWALK_M,
                yb.pos - yb.half_width - SIDEWALK_M,
            );
            town.blocks.push(Block {
                bx,
                by,
                kind,
                interior,
            });
        }
    }
    let template = repetitive_template(seed);
    for i in 0..town.blocks.len() {
        let block = town.blocks[i];
        let mut rng = rng_for(seed, TAG_BLOCK, i as u64);
        fill_block(&mut town, &block, &template, &mut rng);
    }
    paint_streets(&mut town);
    furnish_streets(&mut town, seed);
    let (x, y) = (|i: usize| town.xs[i].pos, |j: usize| town.ys[j].pos);
    town.route_waypoints = vec![
        [x(1), y(1)],
        [x(5), y(1)],
        [x(5), y(2)],
        [x(1), y(2)],
        [x(1), y(3)],
        [x(5), y(3)],
        [x(5), y(4)],
        [x(0), y(4)],
    ];
    town
}

impl Town {
    /// The block at a grid index, if it exists.
    pub fn block(&self, bx: isize, by: isize) -> Option<&Block> {
        (bx >= 0 && by >= 0 && bx < 6 && by < 5)
            .then(|| &self.blocks[by as usize * 6 + bx as usize])
    }
}

// ---------------------------------------------------------------- materials and styles

fn jitter(rng: &mut ChaCha8Rng, c: [f32; 3], amount: f32) -> [f32; 3] {
    c.map(|v| (v + rng.gen_range(-amount..amount)).clamp(0.0, 1.0))
}

fn plain(colour: [f32; 3], reflectivity: f32) -> Material {
    Material::Plain {
        colour,
        reflectivity,
    }
}

const CONCRETE: [f32; 3] = [0.62, 0.61, 0.58];
const METAL: [f32; 3] = [0.40, 0.42, 0.44];

fn facade_style(rng: &mut ChaCha8Rng, downtown: bool) -> FacadeStyle {
    const WALLS: [[f32; 3]; 10] = [
        [0.85, 0.80, 0.68],
        [0.93, 0.90, 0.82],
        [0.63, 0.30, 0.22],
        [0.55, 0.55, 0.56],
        [0.62, 0.72, 0.80],
        [0.80, 0.62, 0.30],
        [0.95, 0.95, 0.93],
        [0.45, 0.33, 0.25],
        [0.70, 0.78, 0.62],
        [0.86, 0.58, 0.55],
    ];
    const SIGNS: [[f32; 3]; 5] = [
        [0.80, 0.10, 0.10],
        [0.10, 0.30, 0.75],
        [0.95, 0.75, 0.10],
        [0.10, 0.55, 0.25],
        [0.15, 0.15, 0.15],
    ];
    let pick = WALLS[rng.gen_range(0..WALLS.len())];
    let wall = jitter(rng, pick, 0.05);
    let grey = rng.gen_range(0.25..0.45);
    FacadeStyle {
        wall,
        roof: [grey, grey * 0.97, grey * 0.95],
        glass: jitter(rng, [0.16, 0.22, 0.30], 0.06),
        floor_height: rng.gen_range(2.9..3.5),
        ground_floor: rng.gen_range(3.3..4.5),
        window_spacing: rng.gen_range(2.2..3.8),
        window_width: rng.gen_range(0.35..0.7),
        window_height: rng.gen_range(0.4..0.65),
        shop_front: downtown && rng.gen_bool(0.6),
        sign: SIGNS[rng.gen_range(0..SIGNS.len())],
        salt: rng.gen(),
    }
}

/// The one house style of all repetitive blocks.
struct RowHouse {
    width: f32,
    depth: f32,
    setback: f32,
    height: f32,
    style: FacadeStyle,
}

fn repetitive_template(seed: u64) -> RowHouse {
    let mut rng = rng_for(seed, TAG_TEMPLATE, 0);
    let mut style = facade_style(&mut rng, false);
    style.wall = [0.66, 0.36, 0.28];
    style.ground_floor = 3.2;
    style.floor_height = 3.0;
    style.window_spacing = 2.1;
    style.window_width = 0.5;
    style.window_height = 0.55;
    RowHouse {
        width: 6.5,
        depth: 10.0,
        setback: 2.5,
        height: 9.2,
        style,
    }
}

// ---------------------------------------------------------------- objects

fn tree(prims: &mut Vec<Primitive>, x: f32, y: f32, size: f32, tint: f32) {
    let trunk_h = 2.2 * size;
    let crown = 2.4 * size;
    prims.push(Primitive::cylinder(
        x,
        y,
        0.12 + 0.08 * size,
        0.0,
        trunk_h + crown * 0.3,
        plain([0.35, 0.25, 0.17], 0.3),
    ));
    let colour = [0.16 + 0.1 * tint, 0.36 + 0.12 * tint, 0.12 + 0.05 * tint];
    prims.push(Primitive::ellipsoid(
        Vec3::new(x, y, trunk_h + crown * 0.85),
        crown,
        0.95,
        Material::Foliage { colour },
    ));
}

/// A street lamp at (x, y) whose arm reaches towards `toward` (radians).
fn lamp(prims: &mut Vec<Primitive>, x: f32, y: f32, toward: f32, height: f32) {
    prims.push(Primitive::cylinder(
        x,
        y,
        0.09,
        0.0,
        height,
        plain(METAL, 0.6),
    ));
    let (s, c) = toward.sin_cos();
    prims.push(Primitive::boxed(
        x + c * 0.8,
        y + s * 0.8,
        0.8,
        0.15,
        toward,
        height - 0.25,
        height,
        plain(METAL, 0.6),
    ));
}

fn wall(
    prims: &mut Vec<Primitive>,
    a: [f32; 2],
    b: [f32; 2],
    thick: f32,
    height: f32,
    material: Material,
) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 0.2 {
        return;
    }
    let yaw = dy.atan2(dx);
    prims.push(Primitive::boxed(
        (a[0] + b[0]) * 0.5,
        (a[1] + b[1]) * 0.5,
        len * 0.5,
        thick * 0.5,
        yaw,
        0.0,
        height,
        material,
    ));
}

/// A wall along `a`-`b` with a centred gap of `gap` metres.
fn wall_with_gap(
    prims: &mut Vec<Primitive>,
    a: [f32; 2],
    b: [f32; 2],
    gap: f32,
    thick: f32,
    height: f32,
    m: Material,
) {
    let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    if len <= gap + 0.5 {
        return wall(prims, a, b, thick, height, m);
    }
    let f = (len - gap) * 0.5 / len;
    let p = [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f];
    let q = [b[0] - (b[0] - a[0]) * f, b[1] - (b[1] - a[1]) * f];
    wall(prims, a, p, thick, height, m);
    wall(prims, q, b, thick, height, m);
}

// ---------------------------------------------------------------- blocks

/// A side of a block interior: buildings along it face the street on that side.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    South,
    North,
    West,
    East,
}

/// The axis-aligned rectangle of a lot on `side` of `r`: `u0..u1` along the side (from its
/// start `lo`), `s0..s1` inwards from the street.
fn lot_rect(r: &Rect, side: Side, lo: f32, u0: f32, u1: f32, s0: f32, s1: f32) -> Rect {
    match side {
        Side::South => Rect::new(r.x0 + u0, r.y0 + s0, r.x0 + u1, r.y0 + s1),
        Side::North => Rect::new(r.x0 + u0, r.y1 - s1, r.x0 + u1, r.y1 - s0),
        Side::West => Rect::new(r.x0 + s0, lo + u0, r.x0 + s1, lo + u1),
        Side::East => Rect::new(r.x1 - s1, lo + u0, r.x1 - s0, lo + u1),
    }
}

/// Splits `len` into lots of `min..max` metres (the remainder goes to the last lot).
fn split_lots(rng: &mut ChaCha8Rng, len: f32, min: f32, max: f32) -> Vec<(f32, f32)> {
    let mut lots = Vec::new();
    let mut u = 0.0;
    while len - u >= min {
        let mut w = rng.gen_range(min..max);
        if len - u - w < min {
            w = len - u;
        }
        lots.push((u, u + w));
        u += w;
    }
    lots
}

fn building(prims: &mut Vec<Primitive>, r: Rect, height: f32, style: FacadeStyle) {
    prims.push(Primitive::aabb(
        r.x0,
        r.y0,
        r.x1,
        r.y1,
        0.0,
        height,
        Material::Facade(style),
    ));
}

fn fill_block(town: &mut Town, block: &Block, template: &RowHouse, rng: &mut ChaCha8Rng) {
    let r = block.interior;
    let prims = &mut town.statics;
    match block.kind {
        BlockKind::Downtown => {
            town.ground.fill(r, GroundKind::Paving);
            let d_s = rng.gen_range(9.0..13.0f32).min(r.height() * 0.5 - 1.0);
            let d_n = rng.gen_range(9.0..13.0f32).min(r.height() * 0.5 - 1.0);
            for side in [Side::South, Side::North, Side::West, Side::East] {
                let (lo, len, depth) = match side {
                    Side::South => (r.x0, r.width(), d_s),
                    Side::North => (r.x0, r.width(), d_n),
                    _ => (
                        r.y0 + d_s,
                        r.height() - d_s - d_n,
                        rng.gen_range(9.0..13.0f32).min(r.width() * 0.5 - 1.0),
                    ),
                };
                for (u0, u1) in split_lots(rng, len, 7.0, 18.0) {
                    if u1 - u0 < 9.0 && rng.gen_bool(0.12) {
                        // An alley closed by a wall.
                        let w = lot_rect(&r, side, lo, u0, u1, 0.0, 0.3);
                        prims.push(Primitive::aabb(
                            w.x0,
                            w.y0,
                            w.x1,
                            w.y1,
                            0.0,
                            2.6,
                            plain([0.55, 0.50, 0.45], 0.4),
                        ));
                        continue;
                    }
                    let setback = if rng.gen_bool(0.25) {
                        rng.gen_range(0.5..2.5)
                    } else {
                        0.0
                    };
                    let d = (depth - rng.gen_range(0.0..2.0)).max(setback + 5.0);
                    let style = facade_style(rng, true);
                    let floors = rng.gen_range(1..8) as f32;
                    let height = style.ground_floor + floors * style.floor_height + 0.6;
                    let lot = lot_rect(&r, side, lo, u0, u1, setback, d);
                    building(prims, lot, height, style);
                    if rng.gen_bool(0.35) {
                        // A rooftop structure (stairs, machinery).
                        let (cx, cy) = ((lot.x0 + lot.x1) * 0.5, (lot.y0 + lot.y1) * 0.5);
                        let (hx, hy) =
                            ((lot.width() * 0.2).min(2.0), (lot.height() * 0.2).min(2.0));
                        let m = plain(style.roof.map(|v| v * 1.3), 0.35);
                        prims.push(Primitive::aabb(
                            cx - hx,
                            cy - hy,
                            cx + hx,
                            cy + hy,
                            height,
                            height + 2.2,
                            m,
                        ));
                    }
                }
            }
        }
        BlockKind::Residential => {
            town.ground.fill(r, GroundKind::Grass);
            let hedge = Material::Foliage {
                colour: [0.14, 0.30, 0.12],
            };
            let low_wall = plain([0.75, 0.72, 0.66], 0.4);
            for side in [Side::South, Side::North] {
                for (u0, u1) in split_lots(rng, r.width(), 11.0, 16.0) {
                    let w = (u1 - u0) - rng.gen_range(3.0..6.0);
                    let off = rng.gen_range(0.0..(u1 - u0 - w));
                    let setback = rng.gen_range(3.0..5.5);
                    let depth = rng
                        .gen_range(8.0..11.0f32)
                        .min(r.height() * 0.5 - setback - 0.5);
                    let mut style = facade_style(rng, false);
                    style.ground_floor = 3.0;
                    style.floor_height = 2.9;
                    let height = 3.0 + rng.gen_range(1..3) as f32 * 2.9 + 0.5;
                    building(
                        prims,
                        lot_rect(
                            &r,
                            side,
                            r.x0,
                            u0 + off,
                            u0 + off + w,
                            setback,
                            setback + depth,
                        ),
                        height,
                        style,
                    );
                    // Front hedge or low wall with a gap for the path.
                    let f = lot_rect(&r, side, r.x0, u0 + 0.2, u1 - 0.2, 0.3, 0.6);
                    let (a, b) = if side == Side::South {
                        ([f.x0, f.y0], [f.x1, f.y0])
                    } else {
                        ([f.x0, f.y1], [f.x1, f.y1])
                    };
                    let m = if rng.gen_bool(0.5) { hedge } else { low_wall };
                    wall_with_gap(prims, a, b, 2.5, 0.5, rng.gen_range(0.8..1.3), m);
                    if rng.gen_bool(0.5) {
                        let t = lot_rect(&r, side, r.x0, u0, u1, 1.5, 2.0);
                        let x = rng.gen_range(t.x0..t.x1);
                        tree(
                            prims,
                            x,
                            (t.y0 + t.y1) * 0.5,
                            rng.gen_range(0.6..1.0),
                            rng.gen(),
                        );
                    }
                }
            }
            // Back fences on the short sides.
            for x in [r.x0 + 0.3, r.x1 - 0.3] {
                wall(
                    prims,
                    [x, r.y0 + 1.0],
                    [x, r.y1 - 1.0],
                    0.1,
                    1.6,
                    Material::Fence {
                        colour: [0.50, 0.38, 0.25],
                    },
                );
            }
        }
        BlockKind::Repetitive => {
            town.ground.fill(r, GroundKind::Grass);
            let t = template;
            let n = (r.width() / t.width).floor();
            let start = (r.width() - n * t.width) * 0.5;
            for side in [Side::South, Side::North] {
                for k in 0..n as usize {
                    let u0 = start + k as f32 * t.width;
                    let lot = lot_rect(
                        &r,
                        side,
                        r.x0,
                        u0,
                        u0 + t.width,
                        t.setback,
                        t.setback + t.depth,
                    );
                    building(prims, lot, t.height, t.style);
                    // An identical low front wall with a gap per house.
                    let f = lot_rect(&r, side, r.x0, u0, u0 + t.width, 0.2, 0.5);
                    let (a, b) = if side == Side::South {
                        ([f.x0, f.y0], [f.x1, f.y0])
                    } else {
                        ([f.x0, f.y1], [f.x1, f.y1])
                    };
                    wall_with_gap(prims, a, b, 1.5, 0.3, 0.7, plain([0.80, 0.78, 0.72], 0.4));
                }
            }
        }
        BlockKind::Park => {
            town.ground.fill(r, GroundKind::Grass);
            let (cx, cy) = ((r.x0 + r.x1) * 0.5, (r.y0 + r.y1) * 0.5);
            town.ground.fill(
                Rect::new(r.x0, cy - 1.5, r.x1, cy + 1.5),
                GroundKind::Gravel,
            );
            town.ground.fill(
                Rect::new(cx - 1.5, r.y0, cx + 1.5, r.y1),
                GroundKind::Gravel,
            );
            town.ground.paint(r, GroundKind::Gravel, |x, y| {
                let d = ((x - cx).powi(2) + (y - cy).powi(2)).sqrt();
                d < 5.0
            });
            let stone = plain([0.72, 0.70, 0.66], 0.45);
            prims.push(Primitive::cylinder(cx, cy, 2.6, 0.0, 0.55, stone));
            prims.push(Primitive::cylinder(cx, cy, 0.35, 0.0, 1.9, stone));
            let mut placed: Vec<[f32; 2]> = Vec::new();
            for _ in 0..60 {
                let (x, y) = (
                    rng.gen_range(r.x0 + 2.0..r.x1 - 2.0),
                    rng.gen_range(r.y0 + 2.0..r.y1 - 2.0),
                );
                let on_path = (x - cx).abs() < 3.5 || (y - cy).abs() < 3.5;
                if on_path
                    || placed
                        .iter()
                        .any(|p| (p[0] - x).powi(2) + (p[1] - y).powi(2) < 49.0)
                {
                    continue;
                }
                placed.push([x, y]);
                tree(prims, x, y, rng.gen_range(0.7..1.3), rng.gen());
                if placed.len() >= 9 {
                    break;
                }
            }
            let bench = plain([0.45, 0.32, 0.2], 0.3);
            for (x, y) in [(cx + 6.0, cy + 2.3), (cx - 7.0, cy - 2.3)] {
                prims.push(Primitive::aabb(
                    x - 0.9,
                    y - 0.25,
                    x + 0.9,
                    y + 0.25,
                    0.0,
                    0.5,
                    bench,
                ));
            }
            let fence = Material::Fence {
                colour: [0.15, 0.18, 0.15],
            };
            let c = r.inset(0.3);
            wall_with_gap(prims, [c.x0, c.y0], [c.x1, c.y0], 4.0, 0.06, 1.0, fence);
            wall_with_gap(prims, [c.x0, c.y1], [c.x1, c.y1], 4.0, 0.06, 1.0, fence);
            wall_with_gap(prims, [c.x0, c.y0], [c.x0, c.y1], 4.0, 0.06, 1.0, fence);
            wall_with_gap(prims, [c.x1, c.y0], [c.x1, c.y1], 4.0, 0.06, 1.0, fence);
        }
        BlockKind::ParkingLot => {
            town.ground.fill(r, GroundKind::Lot);
            let concrete = plain(CONCRETE, 0.4);
            let c = r.inset(0.2);
            wall_with_gap(prims, [c.x0, c.y0], [c.x1, c.y0], 7.0, 0.25, 0.7, concrete);
            wall_with_gap(prims, [c.x0, c.y1], [c.x1, c.y1], 7.0, 0.25, 0.7, concrete);
            wall(prims, [c.x0, c.y0], [c.x0, c.y1], 0.25, 0.7, concrete);
            wall(prims, [c.x1, c.y0], [c.x1, c.y1], 0.25, 0.7, concrete);
            let mid = (r.y0 + r.y1) * 0.5;
            // Stall rows: (y of the row's back edge, +1 = cars extend north, -1 = south).
            let rows = [
                (r.y0 + 0.6, 1.0),
                (mid, -1.0),
                (mid, 1.0),
                (r.y1 - 0.6, -1.0),
            ];
            let n = ((r.width() - 2.0) / 2.6).floor() as usize;
            let x_start = r.x0 + (r.width() - n as f32 * 2.6) * 0.5;
            for (y_back, dir) in rows {
                let (ya, yb) = (y_back, y_back + dir * 5.0);
                let (y_lo, y_hi) = (ya.min(yb), ya.max(yb));
                for k in 0..=n {
                    let x = x_start + k as f32 * 2.6;
                    town.ground.fill(
                        Rect::new(x - 0.07, y_lo, x + 0.07, y_hi),
                        GroundKind::Marking,
                    );
                    if k < n {
                        let (sx, sy) = (x + 1.3, (ya + yb) * 0.5);
                        let yaw = FRAC_PI_2 + rng.gen_range(-0.05..0.05);
                        town.slots.push(ParkingSlot {
                            x: sx,
                            y: sy,
                            yaw,
                            slack: 0.3,
                            in_lot: true,
                        });
                    }
                }
            }
            for (fx, fy) in [(0.3, 0.5), (0.7, 0.5)] {
                let (x, y) = (r.x0 + r.width() * fx, r.y0 + r.height() * fy + 0.3);
                lamp(prims, x, y, 0.0, 7.5);
            }
        }
        BlockKind::Field => {
            town.ground.fill(r, GroundKind::DryGrass);
            let fence = Material::Fence {
                colour: [0.55, 0.57, 0.58],
            };
            let c = r.inset(0.5);
            for (a, b) in [
                ([c.x0, c.y0], [c.x1, c.y0]),
                ([c.x0, c.y1], [c.x1, c.y1]),
                ([c.x0, c.y0], [c.x0, c.y1]),
                ([c.x1, c.y0], [c.x1, c.y1]),
            ] {
                wall(prims, a, b, 0.05, 2.0, fence);
            }
            if rng.gen_bool(0.5) {
                // A billboard facing north.
                let x = rng.gen_range(r.x0 + 6.0..r.x1 - 6.0);
                let y = r.y1 - 4.0;
                prims.push(Primitive::cylinder(
                    x - 2.0,
                    y,
                    0.15,
                    0.0,
                    3.2,
                    plain(METAL, 0.6),
                ));
                prims.push(Primitive::cylinder(
                    x + 2.0,
                    y,
                    0.15,
                    0.0,
                    3.2,
                    plain(METAL, 0.6),
                ));
                let colour =
                    [[0.9, 0.2, 0.1], [0.1, 0.4, 0.9], [0.95, 0.8, 0.1]][rng.gen_range(0..3)];
                prims.push(Primitive::aabb(
                    x - 3.5,
                    y - 0.15,
                    x + 3.5,
                    y + 0.15,
                    3.2,
                    6.2,
                    plain(colour, 0.9),
                ));
            } else {
                let x = rng.gen_range(r.x0 + 4.0..r.x1 - 8.0);
                prims.push(Primitive::aabb(
                    x,
                    r.y0 + 5.0,
                    x + 4.0,
                    r.y0 + 8.0,
                    0.0,
                    2.6,
                    plain([0.5, 0.45, 0.4], 0.35),
                ));
            }
        }
    }
}

// ---------------------------------------------------------------- streets

/// Converts street coordinates to world x, y: `along` the street and `across` it.
fn street_xy(vertical: bool, along: f32, across: f32) -> [f32; 2] {
    if vertical {
        [across, along]
    } else {
        [along, across]
    }
}

/// The rectangle `along0..along1` x `across0..across1` of a street.
fn street_rect(vertical: bool, a0: f32, a1: f32, c0: f32, c1: f32) -> Rect {
    if vertical {
        Rect::new(c0, a0, c1, a1)
    } else {
        Rect::new(a0, c0, a1, c1)
    }
}

fn paint_streets(town: &mut Town) {
    let (xs, ys) = (town.xs.clone(), town.ys.clone());
    for pass in 0..3 {
        for vertical in [true, false] {
            let (lines, cross) = if vertical { (&xs, &ys) } else { (&ys, &xs) };
            let first = cross[0];
            let last = cross[cross.len() - 1];
            for l in lines {
                let (a0, a1) = (first.pos - first.half_width, last.pos + last.half_width);
                match pass {
                    0 => {
                        let w = l.half_width + SIDEWALK_M;
                        let r = street_rect(
                            vertical,
                            a0 - SIDEWALK_M,
                            a1 + SIDEWALK_M,
                            l.pos - w,
                            l.pos + w,
                        );
                        town.ground.fill(r, GroundKind::Sidewalk);
                    }
                    1 => {
                        let r = street_rect(
                            vertical,
                            a0,
                            a1,
                            l.pos - l.half_width,
                            l.pos + l.half_width,
                        );
                        town.ground.fill(r, GroundKind::Road);
                    }
                    _ if l.driven => {
                        // Dashed centre line between intersections, zebra crossings at them.
                        let r = street_rect(vertical, a0, a1, l.pos - 0.14, l.pos + 0.14);
                        let crossings: Vec<StreetLine> = cross.clone();
                        town.ground.paint(r, GroundKind::Marking, |x, y| {
                            let along = if vertical { y } else { x };
                            let dash = (along / 3.0).floor() as i32 % 2 == 0;
                            dash && crossings
                                .iter()
                                .all(|c| (along - c.pos).abs() > c.half_width + 5.0)
                        });
                        for c in cross.iter().filter(|c| c.driven) {
                            for s in [-1.0, 1.0] {
                                let (b0, b1) = (
                                    c.pos + s * (c.half_width + 0.8),
                                    c.pos + s * (c.half_width + 3.8),
                                );
                                let r = street_rect(
                                    vertical,
                                    b0.min(b1),
                                    b0.max(b1),
                                    l.pos - l.half_width + 0.5,
                                    l.pos + l.half_width - 0.5,
                                );
                                let pos = l.pos;
                                town.ground.paint(r, GroundKind::Marking, |x, y| {
                                    let across = if vertical { x } else { y };
                                    ((across - pos) / 0.55).floor() as i32 % 2 == 0
                                });
                            }
                        }
                    }
                    _ => {}
                }
            }
        }
    }
}

/// Street trees, lamps, poles and kerb-side parking along every street segment, chosen by
/// the kind of the block on each side.
fn furnish_streets(town: &mut Town, seed: u64) {
    let (xs, ys) = (town.xs.clone(), town.ys.clone());
    let mut segment = 0u64;
    for vertical in [true, false] {
        let (lines, cross) = if vertical { (&xs, &ys) } else { (&ys, &xs) };
        for (li, l) in lines.iter().enumerate() {
            for ci in 0..cross.len() - 1 {
                let (ca, cb) = (cross[ci], cross[ci + 1]);
                let (a0, a1) = (ca.pos + ca.half_width + 2.0, cb.pos - cb.half_width - 2.0);
                for side in [-1.0f32, 1.0] {
                    segment += 1;
                    let mut rng = rng_for(seed, TAG_STREET, segment);
                    // The block on this side: for a vertical street the side -1 is west.
                    let (bx, by) = if vertical {
                        (li as isize - (side < 0.0) as isize, ci as isize)
                    } else {
                        (ci as isize, li as isize - (side < 0.0) as isize)
                    };
                    let kind = town.block(bx, by).map(|b| b.kind);
                    furnish_side(town, &mut rng, vertical, l, side, a0, a1, kind);
                }
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn furnish_side(
    town: &mut Town,
    rng: &mut ChaCha8Rng,
    vertical: bool,
    l: &StreetLine,
    side: f32,
    a0: f32,
    a1: f32,
    kind: Option<BlockKind>,
) {
    let prims = &mut town.statics;
    let across = |off: f32| l.pos + side * (l.half_width + off);
    // The lamp arm points from the sidewalk over the road.
    let toward_road = match (vertical, side > 0.0) {
        (true, true) => std::f32::consts::PI,
        (true, false) => 0.0,
        (false, true) => -FRAC_PI_2,
        (false, false) => FRAC_PI_2,
    };
    let len = a1 - a0;
    let Some(kind) = kind else {
        // Outside the town: a tree line behind the ring road.
        let mut a = a0 - 10.0;
        while a < a1 + 10.0 {
            for depth in [SIDEWALK_M + 4.0, SIDEWALK_M + 10.0] {
                let [x, y] = street_xy(
                    vertical,
                    a + rng.gen_range(-1.5..1.5),
                    across(depth + rng.gen_range(-1.0..1.0)),
                );
                tree(prims, x, y, rng.gen_range(0.9..1.5), rng.gen());
            }
            a += rng.gen_range(5.0..8.0);
        }
        return;
    };
    let lamp_every = if kind == BlockKind::Repetitive {
        30.0
    } else {
        rng.gen_range(22.0..32.0)
    };
    let pole_h = if kind == BlockKind::Field { 8.5 } else { 6.8 };
    if kind == BlockKind::Field || l.driven || side > 0.0 {
        let mut a = a0
            + if kind == BlockKind::Repetitive {
                6.0
            } else {
                rng.gen_range(2.0..10.0)
            };
        while a < a1 {
            let [x, y] = street_xy(vertical, a, across(0.5));
            lamp(prims, x, y, toward_road, pole_h);
            a += lamp_every;
        }
    }
    match kind {
        BlockKind::Repetitive => {
            let mut a = a0 + 3.0;
            while a < a1 {
                let [x, y] = street_xy(vertical, a, across(1.4));
                tree(prims, x, y, 0.75, 0.5);
                a += 10.0;
            }
        }
        BlockKind::Residential | BlockKind::Park => {
            let mut a = a0 + rng.gen_range(1.0..6.0);
            while a < a1 {
                let [x, y] = street_xy(vertical, a, across(1.4));
                tree(prims, x, y, rng.gen_range(0.6..1.2), rng.gen());
                a += rng.gen_range(7.0..15.0);
            }
        }
        BlockKind::Downtown => {
            // A few sign posts and a bus shelter now and then.
            for _ in 0..rng.gen_range(0..3) {
                let a = rng.gen_range(a0..a1);
                let [x, y] = street_xy(vertical, a, across(0.4));
                prims.push(Primitive::cylinder(x, y, 0.05, 0.0, 2.6, plain(METAL, 0.6)));
                let colour =
                    [[0.1, 0.3, 0.8], [0.85, 0.1, 0.1], [0.95, 0.95, 0.95]][rng.gen_range(0..3)];
                prims.push(Primitive::boxed(
                    x,
                    y,
                    0.35,
                    0.04,
                    toward_road + FRAC_PI_2,
                    2.0,
                    2.6,
                    plain(colour, 0.95),
                ));
            }
            if len > 20.0 && rng.gen_bool(0.3) {
                let a = rng.gen_range(a0 + 5.0..a1 - 5.0);
                let [x, y] = street_xy(vertical, a, across(2.4));
                let yaw = toward_road + FRAC_PI_2;
                prims.push(Primitive::boxed(
                    x,
                    y,
                    1.8,
                    0.6,
                    yaw,
                    2.3,
                    2.45,
                    plain([0.3, 0.3, 0.32], 0.5),
                ));
                let [bx, by] = street_xy(vertical, a, across(2.95));
                prims.push(Primitive::boxed(
                    bx,
                    by,
                    1.8,
                    0.05,
                    yaw,
                    0.0,
                    2.3,
                    Material::CarGlass,
                ));
            }
        }
        BlockKind::ParkingLot | BlockKind::Field => {}
    }
    if kind != BlockKind::Field {
        let mut a = a0 + 6.0;
        while a + 4.0 < a1 - 4.0 {
            let [x, y] = street_xy(vertical, a, l.pos + side * (l.half_width - PARK_INSET_M));
            let yaw = if vertical { FRAC_PI_2 } else { 0.0 };
            town.slots.push(ParkingSlot {
                x,
                y,
                yaw,
                slack: 0.6,
                in_lot: false,
            });
            a += 6.0;
        }
    }
}
