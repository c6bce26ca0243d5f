//! The seeded xorshift generator the kernel tests draw their cases from.

extern crate std;
use std::vec::Vec;

/// A 32-bit xorshift generator; the seed must not be 0.
pub struct Rng(pub u32);

impl Rng {
    /// The next 32 random bits.
    pub fn next(&mut self) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 17;
        self.0 ^= self.0 << 5;
        self.0
    }

    /// Uniform in `0 .. n`.
    pub fn below(&mut self, n: usize) -> usize {
        self.next() as usize % n
    }

    /// Uniform in `lo ..= hi`.
    pub fn range(&mut self, lo: i32, hi: i32) -> i32 {
        let span = (i64::from(hi) - i64::from(lo) + 1) as u64;
        (i64::from(lo) + (u64::from(self.next()) % span) as i64) as i32
    }

    /// Uniform in [-1, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next() >> 8) as f32 / (1u32 << 23) as f32 - 1.0
    }

    /// Fills `v` with [`Rng::f32`] values.
    pub fn fill(&mut self, v: &mut [f32]) {
        v.iter_mut().for_each(|x| *x = self.f32());
    }

    /// `len` uniform int8 values.
    pub fn i8s(&mut self, len: usize) -> Vec<i8> {
        (0..len).map(|_| self.next() as i8).collect()
    }
}
