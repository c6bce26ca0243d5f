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
/// [`gemm`] in the variant `kernels` names. A zero or overflowing size, or
/// a length that does not match, is [`Error::BadGraph`].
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
    let nc = n.checked_mul(c).ok_or(Error::BadGraph)?;
    let kc = k.checked_mul(c).ok_or(Error::BadGraph)?;
    let (c_nz, k_nz) = (nonzero(c, Error::BadGraph)?, nonzero(k, Error::BadGraph)?);
    if n == 0
        || c == 0
        || k == 0
        || x.len() != nc
        || out.len() != kc
        || weights.centroids.len() != kc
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
            // `kk < k`, `row < n`: below `n * k` (checked above).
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Sizes whose products overflow `usize` (standing in for Cortex-M's
    /// 32-bit overflows) are errors, never panics; a consistent call runs.
    #[test]
    fn netvlad_rejects_absurd_sizes() {
        let bad = Err(Error::BadGraph);
        let half = usize::MAX / 2 + 1;
        let (n, c, k) = (2, 3, 2);
        let assign = [0.5f32; 3 * 2];
        let centroids = [0.25f32; 2 * 3];
        let weights = VladWeights {
            assign: &assign,
            assign_bias: None,
            centroids: &centroids,
        };
        let mut x = [1.0f32; 2 * 3];
        let mut scratch = [0.0f32; 2 * 2 * 2 + 2];
        let mut out = [0.0f32; 2 * 3];
        let kernels = Kernels::detect();
        let mut run = |n: usize, c: usize, k: usize, x: &mut [f32], out: &mut [f32]| {
            netvlad(kernels, x, n, c, k, false, weights, &mut scratch, out)
        };
        assert_eq!(run(n, c, k, &mut x, &mut out), Ok(()));
        assert!(out.iter().all(|v| v.is_finite()));
        for (n, c, k) in [
            // `n * c` overflows (`n * k` does not).
            (half, 2, 1),
            (usize::MAX, 3, 1),
            // `k * c` overflows.
            (1, 2, half),
            (1, usize::MAX, 2),
            // `n * k` overflows.
            (half, 1, 2),
            (usize::MAX, usize::MAX, usize::MAX),
            // 65536 x 65536: 2^32, a 32-bit overflow, here a bad length.
            (1 << 16, 1 << 16, 1),
            (0, 3, 2),
            (2, 0, 2),
            (2, 3, 0),
        ] {
            assert_eq!(run(n, c, k, &mut x, &mut out), bad, "{n} {c} {k}");
            assert_eq!(run(n, c, k, &mut [], &mut []), bad, "{n} {c} {k}");
        }
    }
}
