//! The ground plane's surface types (road, lane markings, sidewalk, grass, ...) as a raster
//! over the town, with their colours and LiDAR reflectivities.

use crate::geom::Rect;
use crate::noise::value_noise;

/// A kind of ground surface.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum GroundKind {
    /// Lawn and verges.
    Grass = 0,
    /// Dry grass of open fields.
    DryGrass,
    /// Road asphalt.
    Road,
    /// White paint on roads and parking lots.
    Marking,
    /// Sidewalk slabs.
    Sidewalk,
    /// Paved courtyards.
    Paving,
    /// Gravel park paths.
    Gravel,
    /// Parking-lot asphalt (lighter than roads).
    Lot,
}

impl GroundKind {
    fn from_u8(v: u8) -> Self {
        match v {
            1 => Self::DryGrass,
            2 => Self::Road,
            3 => Self::Marking,
            4 => Self::Sidewalk,
            5 => Self::Paving,
            6 => Self::Gravel,
            7 => Self::Lot,
            _ => Self::Grass,
        }
    }

    /// Base colour (RGB in [0, 1]) before texture noise.
    pub fn base_colour(self) -> [f32; 3] {
        match self {
            Self::Grass => [0.30, 0.50, 0.22],
            Self::DryGrass => [0.58, 0.55, 0.33],
            Self::Road => [0.24, 0.24, 0.26],
            Self::Marking => [0.88, 0.88, 0.84],
            Self::Sidewalk => [0.62, 0.60, 0.57],
            Self::Paving => [0.55, 0.47, 0.42],
            Self::Gravel => [0.70, 0.65, 0.55],
            Self::Lot => [0.36, 0.36, 0.37],
        }
    }

    /// LiDAR reflectivity in [0, 1].
    pub fn reflectivity(self) -> f32 {
        match self {
            Self::Marking => 0.8,
            Self::Road | Self::Lot => 0.12,
            Self::Grass | Self::DryGrass => 0.3,
            _ => 0.25,
        }
    }
}

/// A raster of ground kinds with square cells; outside it the ground is grass.
#[derive(Clone, Debug)]
pub struct GroundMap {
    x0: f32,
    y0: f32,
    res: f32,
    nx: usize,
    ny: usize,
    cells: Vec<u8>,
}

impl GroundMap {
    /// A map of `bounds` with cells of `res` metres, all grass.
    pub fn new(bounds: Rect, res: f32) -> Self {
        let nx = (bounds.width() / res).ceil() as usize;
        let ny = (bounds.height() / res).ceil() as usize;
        Self {
            x0: bounds.x0,
            y0: bounds.y0,
            res,
            nx,
            ny,
            cells: vec![GroundKind::Grass as u8; nx * ny],
        }
    }

    /// The area covered.
    pub fn bounds(&self) -> Rect {
        Rect::new(
            self.x0,
            self.y0,
            self.x0 + self.nx as f32 * self.res,
            self.y0 + self.ny as f32 * self.res,
        )
    }

    /// The kind at a world point.
    pub fn kind_at(&self, x: f32, y: f32) -> GroundKind {
        let (fx, fy) = ((x - self.x0) / self.res, (y - self.y0) / self.res);
        if fx < 0.0 || fy < 0.0 || fx >= self.nx as f32 || fy >= self.ny as f32 {
            return GroundKind::Grass;
        }
        GroundKind::from_u8(self.cells[fy as usize * self.nx + fx as usize])
    }

    /// Sets every cell whose centre lies in `r` and satisfies `keep(x, y)` to `kind`.
    pub fn paint(&mut self, r: Rect, kind: GroundKind, keep: impl Fn(f32, f32) -> bool) {
        let ix0 = ((r.x0 - self.x0) / self.res).floor().max(0.0) as usize;
        let iy0 = ((r.y0 - self.y0) / self.res).floor().max(0.0) as usize;
        let ix1 = (((r.x1 - self.x0) / self.res).ceil().max(0.0) as usize).min(self.nx);
        let iy1 = (((r.y1 - self.y0) / self.res).ceil().max(0.0) as usize).min(self.ny);
        for iy in iy0..iy1 {
            let y = self.y0 + (iy as f32 + 0.5) * self.res;
            for ix in ix0..ix1 {
                let x = self.x0 + (ix as f32 + 0.5) * self.res;
                if r.contains(x, y) && keep(x, y) {
                    self.cells[iy * self.nx + ix] = kind as u8;
                }
            }
        }
    }

    /// Sets every cell whose centre lies in `r` to `kind`.
    pub fn fill(&mut self, r: Rect, kind: GroundKind) {
        self.paint(r, kind, |_, _| true);
    }

    /// The textured colour of the ground at a world point.
    pub fn colour_at(&self, x: f32, y: f32) -> [f32; 3] {
        let kind = self.kind_at(x, y);
        let base = kind.base_colour();
        let n = match kind {
            GroundKind::Grass | GroundKind::DryGrass => {
                0.7 * value_noise(x * 0.35, y * 0.35, 11) + 0.3 * value_noise(x * 2.0, y * 2.0, 12)
            }
            GroundKind::Sidewalk | GroundKind::Paving => {
                // Slabs with darker joints.
                let (u, v) = ((x * 1.25).fract().abs(), (y * 1.25).fract().abs());
                if u < 0.06 || v < 0.06 {
                    0.0
                } else {
                    0.5 + 0.2 * value_noise(x * 1.25, y * 1.25, 13)
                }
            }
            _ => 0.5 + 0.5 * (value_noise(x * 0.5, y * 0.5, 14) - 0.5),
        };
        let f = 0.82 + 0.36 * n;
        [base[0] * f, base[1] * f, base[2] * f]
    }
}
