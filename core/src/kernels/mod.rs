//! Compute kernels: pure functions over slices, knowing nothing of blobs or
//! models. Activations are row-major `[rows][channels]` matrices (an image is
//! `[H * W][C]`, HWC).

#[cfg(any(target_arch = "arm", test))]
pub mod bilinear_pool_i8;
pub mod distance;
pub mod gather;
#[cfg(any(target_arch = "arm", test))]
pub mod gather_fixed_c;
pub mod gemm;
pub mod int8;
pub mod pool;
#[cfg(any(panoloc_arm_dsp, test))]
mod qgemm_dsp;
pub mod rows;
#[cfg(test)]
pub(crate) mod test_rng;
pub mod vector;
pub mod vlad;
pub mod vlad_i8;
