//! What the gather and pool kernels read from a sampling table: flat pixel
//! indices (or [`OUTSIDE`]) and bilinear taps. The tables themselves are
//! decoded by [`crate::sphere`].

/// Index value meaning "this sample lies outside the map and reads zero".
pub const OUTSIDE: u32 = u32::MAX;

/// One bilinear sample: four neighbour pixel indices and their weights.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BilinearTap {
    /// Flat pixel indices `y * w + x` of the neighbours `(x0, y0)`, `(x0 + 1, y0)`,
    /// `(x0, y0 + 1)`, `(x0 + 1, y0 + 1)`, or [`OUTSIDE`] (then the weight is 0).
    pub idx: [u32; 4],
    /// Bilinear weights of the four neighbours.
    pub weight: [f32; 4],
}
