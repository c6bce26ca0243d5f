//! Compute kernels: pure functions over slices, knowing nothing of blobs or
//! models. Activations are row-major `[rows][channels]` matrices (an image is
//! `[H * W][C]`, HWC).

pub mod distance;
pub mod gather;
pub mod gemm;
pub mod int8;
pub mod isa;
pub mod pool;
pub mod rows;
#[cfg(test)]
pub(crate) mod test_rng;
pub mod vector;
pub mod vlad;
pub mod vlad_i8;
