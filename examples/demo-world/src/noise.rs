//! Deterministic hashing, seeding and value noise: every random choice in the world derives from
//! the world seed through these functions, never from thread order or hash-map iteration.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The splitmix64 finaliser: a fast, well-mixed 64-bit hash step.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A sub-seed for one purpose (`tag`) and one item (`index`) under the world seed.
pub fn sub_seed(seed: u64, tag: u64, index: u64) -> u64 {
    mix64(mix64(mix64(seed) ^ tag) ^ index)
}

/// A ChaCha8 generator for one purpose and item under the world seed.
pub fn rng_for(seed: u64, tag: u64, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(sub_seed(seed, tag, index))
}

/// A uniform value in [0, 1) hashed from integer lattice coordinates and a salt.
pub fn hash01(ix: i32, iy: i32, salt: u32) -> f32 {
    let h = mix64(((ix as u32 as u64) << 32) ^ (iy as u32 as u64) ^ ((salt as u64) << 17));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth 2D value noise in [0, 1) with unit lattice spacing.
pub fn value_noise(x: f32, y: f32, salt: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash01(ix, iy, salt);
    let b = hash01(ix + 1, iy, salt);
    let c = hash01(ix, iy + 1, salt);
    let d = hash01(ix + 1, iy + 1, salt);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// A standard normal sample (Box-Muller) from a generator.
pub fn gaussian<R: rand::Rng>(rng: &mut R) -> f32 {
    let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
    let u2: f32 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_in_range_and_deterministic() {
        for i in 0..200 {
            let (x, y) = (i as f32 * 0.37 - 20.0, i as f32 * 0.11 + 3.0);
            let v = value_noise(x, y, 5);
            assert!((0.0..1.0).contains(&v));
            assert_eq!(v, value_noise(x, y, 5));
        }
        assert_ne!(value_noise(0.5, 0.5, 1), value_noise(0.5, 0.5, 2));
    }
}
