//! Compute kernels: pure functions over slices, knowing nothing of blobs or
//! models (they import nothing from the rest of the crate but its error
//! type). Activations are row-major `[rows][channels]` matrices (an image is
//! `[H * W][C]`, HWC).
//!
//! One family per module, each with its API, its scalar reference and its
//! run-time dispatch in `mod.rs` and one file per variant ([`isa`] names
//! them): [`gemm`] (f32 GEMM), [`qgemm`] (int8 GEMM), [`vlad`] (NetVLAD, f32
//! and int8, with its integer [`vlad::sums`]), [`distance`]; shared pieces
//! ([`requant`], [`quantize`], [`vector`], [`align`], [`taps`]) are defined
//! once.

pub mod align;
pub mod bilinear_pool_i8;
pub(crate) mod bytes;
pub mod distance;
pub mod gather;
#[cfg(any(target_arch = "arm", test))]
pub mod gather_fixed_c;
pub mod gemm;
pub mod isa;
pub mod pool;
pub mod qgemm;
pub mod quantize;
pub mod requant;
pub mod rows;
pub mod taps;
#[cfg(test)]
pub(crate) mod test_rng;
pub mod vector;
pub mod vlad;
#[cfg(target_arch = "x86_64")]
mod x86_64;

/// `x`, checked to be `Some` in debug builds: for the lookups that a
/// kernel's validated shapes guarantee. Release builds keep the caller's
/// fallback (and no panic path); the tests, which run with debug
/// assertions, fail on a broken invariant instead of computing with zeros.
#[inline(always)]
pub(crate) fn invariant<T>(x: Option<T>) -> Option<T> {
    debug_assert!(x.is_some(), "a kernel's shape invariant does not hold");
    x
}
