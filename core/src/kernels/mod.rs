//! Compute kernels: pure functions over slices, knowing nothing of blobs or
//! models (they import nothing from the rest of the crate but its error
//! type). Activations are row-major `[rows][channels]` matrices (an image is
//! `[H * W][C]`, HWC).
//!
//! One family per module, each with its API, its scalar reference and its
//! run-time dispatch in `mod.rs` and one file per variant ([`isa`] names
//! them): [`gemm`] (f32 GEMM), [`qgemm`] (int8 GEMM), [`vlad`] (NetVLAD, f32
//! and int8, with its integer [`vlad::sums`]), [`distance`], [`gather`]
//! (im2col) and [`pool`] (max-pools); shared pieces ([`requant`],
//! [`quantize`], [`vector`], [`align`], [`taps`], [`rows`]) are defined
//! once.

pub mod align;
pub(crate) mod bytes;
pub mod distance;
pub mod gather;
pub mod gemm;
pub mod isa;
pub mod pool;
pub mod qgemm;
pub mod quantize;
pub mod requant;
pub mod rows;
#[cfg(target_arch = "x86_64")]
mod sse2;
pub mod taps;
#[cfg(test)]
pub(crate) mod test_rng;
pub mod vector;
pub mod vlad;

/// `x`, checked to be `Some` in debug builds: for the lookups that a
/// kernel's validated shapes guarantee. Release builds keep the caller's
/// fallback (and no panic path); the tests, which run with debug
/// assertions, fail on a broken invariant instead of computing with zeros.
#[inline(always)]
pub(crate) fn invariant<T>(x: Option<T>) -> Option<T> {
    debug_assert!(x.is_some(), "a kernel's shape invariant does not hold");
    x
}
