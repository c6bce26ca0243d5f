//! Small 3D vector and ray types, and an axis-aligned rectangle in the ground plane.

use std::ops::{Add, Mul, Neg, Sub};

/// A 3D vector in world metres (x east, y north, z up) or a direction.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vec3 {
    /// East.
    pub x: f32,
    /// North.
    pub y: f32,
    /// Up.
    pub z: f32,
}

impl Vec3 {
    /// A vector from its components.
    pub const fn new(x: f32, y: f32, z: f32) -> Self {
        Self { x, y, z }
    }

    /// Dot product.
    pub fn dot(self, o: Self) -> f32 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    /// Euclidean length.
    pub fn length(self) -> f32 {
        self.dot(self).sqrt()
    }

    /// This vector scaled to unit length (returned unchanged if it is zero).
    pub fn normalized(self) -> Self {
        let l = self.length();
        if l > 0.0 {
            self * (1.0 / l)
        } else {
            self
        }
    }

    /// A unit direction from azimuth (counter-clockwise from +x) and elevation, in radians.
    pub fn from_angles(azimuth: f32, elevation: f32) -> Self {
        let (se, ce) = elevation.sin_cos();
        let (sa, ca) = azimuth.sin_cos();
        Self::new(ce * ca, ce * sa, se)
    }
}

impl Add for Vec3 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl Sub for Vec3 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

impl Mul<f32> for Vec3 {
    type Output = Self;
    fn mul(self, s: f32) -> Self {
        Self::new(self.x * s, self.y * s, self.z * s)
    }
}

impl Neg for Vec3 {
    type Output = Self;
    fn neg(self) -> Self {
        Self::new(-self.x, -self.y, -self.z)
    }
}

/// A ray: origin and unit direction.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    /// Start point.
    pub origin: Vec3,
    /// Unit direction.
    pub dir: Vec3,
}

impl Ray {
    /// The point at parameter `t` (metres along the ray).
    pub fn at(&self, t: f32) -> Vec3 {
        self.origin + self.dir * t
    }
}

/// An axis-aligned rectangle in the ground plane, `x0 <= x1`, `y0 <= y1`, in metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    /// West edge.
    pub x0: f32,
    /// South edge.
    pub y0: f32,
    /// East edge.
    pub x1: f32,
    /// North edge.
    pub y1: f32,
}

impl Rect {
    /// A rectangle from its edges.
    pub const fn new(x0: f32, y0: f32, x1: f32, y1: f32) -> Self {
        Self { x0, y0, x1, y1 }
    }

    /// Whether the point lies inside (edges included).
    pub fn contains(&self, x: f32, y: f32) -> bool {
        x >= self.x0 && x <= self.x1 && y >= self.y0 && y <= self.y1
    }

    /// East-west extent.
    pub fn width(&self) -> f32 {
        self.x1 - self.x0
    }

    /// North-south extent.
    pub fn height(&self) -> f32 {
        self.y1 - self.y0
    }

    /// The rectangle shrunk by `m` on every side (grown if negative).
    pub fn inset(&self, m: f32) -> Self {
        Self::new(self.x0 + m, self.y0 + m, self.x1 - m, self.y1 - m)
    }
}
