//! NetVLAD aggregation, shared by the image NetVLAD and the point branch's
//! NetVLADLoupe (whose c-major flatten is folded into `hidden1` on the host).

pub mod int8;
pub mod sums;

use crate::error::{Error, Result};
use crate::kernels::gemm::{gemm, Act};
use crate::kernels::isa::Kernels;
use crate::kernels::rows::{nonzero, rows, rows_mut};
use crate::kernels::vector::{l2_normalize, softmax};

/// The weights of one NetVLAD layer (always f32: the soft assignment is
/// sensitive to them, and they are small).
#[derive(Clone, Copy, Debug)]
pub struct VladWeights<'a> {
    /// Soft-assignment weights `[c][k]`.
    pub assign: &'a [f32],
    /// Optional assignment bias `[k]` (the Loupe's folded BatchNorm).
    pub assign_bias: Option<&'a [f32]>,
    /// Centroids `[k][c]` (the Loupe's `cluster_weights2`, transposed).
    pub centroids: &'a [f32],
}

/// NetVLAD over `x` (`[n][c]`, overwritten when `normalize_input`):
///
/// ```text
/// a = softmax(x . assign + bias)          per row
/// V[k][c] = sum_n a[n][k] x[n][c] - (sum_n a[n][k]) centroids[k][c]
/// ```
///
/// then each row of `V` L2-normalised, then all of it. `out` is `V`,
/// `[k][c]`. `scratch` holds `2 * n * k + k` floats. Both products run
/// [`gemm`] in the variant `kernels` names.
#[allow(clippy::too_many_arguments)]
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn netvlad(
    kernels: Kernels,
    x: &mut [f32],
    n: usize,
    c: usize,
    k: usize,
    normalize_input: bool,
    weights: VladWeights<'_>,
    scratch: &mut [f32],
    out: &mut [f32],
) -> Result<()> {
    let nk = n.checked_mul(k).ok_or(Error::BadGraph)?;
    let (c_nz, k_nz) = (nonzero(c, Error::BadGraph)?, nonzero(k, Error::BadGraph)?);
    if n == 0
        || c == 0
        || k == 0
        || x.len() != n * c
        || out.len() != k * c
        || weights.centroids.len() != k * c
    {
        return Err(Error::BadGraph);
    }
    let (soft, rest) = scratch.split_at_mut_checked(nk).ok_or(Error::BadGraph)?;
    let (soft_t, rest) = rest.split_at_mut_checked(nk).ok_or(Error::BadGraph)?;
    let mass = rest.get_mut(..k).ok_or(Error::BadGraph)?;
    if normalize_input {
        rows_mut(x, c_nz).for_each(l2_normalize);
    }
    gemm(
        kernels,
        n,
        c,
        k,
        x,
        weights.assign,
        weights.assign_bias,
        None,
        Act::None,
        soft,
    )?;
    rows_mut(soft, k_nz).for_each(softmax);
    mass.fill(0.0);
    for (row, a) in rows(soft, k_nz).enumerate() {
        for (kk, &v) in a.iter().enumerate() {
            if let Some(slot) = soft_t.get_mut(kk * n + row) {
                *slot = v;
            }
            if let Some(m) = mass.get_mut(kk) {
                *m += v;
            }
        }
    }
    let x: &[f32] = x;
    gemm(kernels, k, n, c, soft_t, x, None, None, Act::None, out)?;
    for ((row, centroid), &m) in rows_mut(out, c_nz)
        .zip(rows(weights.centroids, c_nz))
        .zip(mass.iter())
    {
        row.iter_mut()
            .zip(centroid)
            .for_each(|(v, &ct)| *v -= m * ct);
        l2_normalize(row);
    }
    l2_normalize(out);
    Ok(())
}
