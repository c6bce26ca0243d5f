//! The int8 point branch's tail: squeeze-and-excitation gates and NetVLAD
//! computed from the int8 output of the last per-point layer, which is never
//! widened to f32 (at paper size that is a 4096 x 1024 tensor).
//!
//! # Features
//!
//! Channel `ch` of the int8 features `q[i][ch]` (`[n][c]`, row-major) has the
//! real value `x = g[ch] * (scale[ch] * q + offset[ch])`: a [`ChannelAffine`]
//! per channel (a per-tensor quantization `s * (q - z)` is `scale = s`,
//! `offset = -s * z` on every channel) and optional gates `g` from
//! [`squeeze_excite_gates_i8`] (else 1).
//!
//! # Arithmetic of [`netvlad_i8`]
//!
//! With `u = g * scale` and `o = g * offset` per channel, `n` points and `k`
//! clusters:
//!
//! 1. The assignment weights `w[j][ch] = u[ch] * assign[j][ch]` are quantized
//!    per cluster `j` to 15 bits, symmetric: `wq = round(w * W / M[j])` with
//!    `M[j] = max_ch |w[j][ch]|` and `W` = [`super::sums::weight_limit`]`(c)` (16383
//!    for 1024 channels), step `s[j] = M[j] / W`; the bias is
//!    `b[j] = bias[j] + sum_ch o[ch] * assign[j][ch]`.
//! 2. Logits `l[i][j] = s[j] * L[i][j] + b[j]`, with the exact integers
//!    `L = q . wq` of [`super::sums::logits`].
//! 3. `a[i] = softmax(l[i])`, with [`exp_approx`].
//! 4. The soft assignment is quantized per cluster to 15 bits: step
//!    `t[j] = max_i a[i][j] / 32767`, `aq = round(a / t[j])`, so every weight
//!    moves by at most `t[j] / 2`; the cluster mass is
//!    `m[j] = t[j] * sum_i aq[i][j]`.
//! 5. `S[j][ch] = sum_i aq[i][j] * q[i][ch]`, exact ([`super::sums::aggregate`]).
//! 6. `V[j][ch] = t[j] * u[ch] * S[j][ch] + m[j] * (o[ch] - centroids[j][ch])`,
//!    then each row of `V` L2-normalised, then all of it (as
//!    [`super::netvlad`]).
//!
//! Steps 5 and 6 are exactly `V[j] = sum_i t[j] aq[i][j] (x[i] - centroids[j])`:
//! the NetVLAD residuals of the real features, weighted by the quantized
//! assignment. Compared with the f32 NetVLAD over the same features, the
//! only errors are the 15-bit assignment weights (step 1) and the 15-bit
//! soft assignment (step 4): the tests find the descriptor within 5e-5
//! (relative L2) of the f32 one. (With 8 bits each, twice as fast on VNNI,
//! the golden point models' int8 descriptors moved away from the f32 ones by
//! up to 2e-4 in cosine; with 15 bits they agree with an f32 NetVLAD over
//! the same int8 features to 1e-5.)
//!
//! # Determinism
//!
//! The integer sums are exact on every path ([`super::sums`]: AVX-512 VNNI, SSE2 or
//! portable, each tested against its scalar reference), and every f32 step
//! is scalar code in a fixed order (no fused multiply-add, fixed partial
//! sums), so [`netvlad_i8`] and [`squeeze_excite_gates_i8`] give the same
//! bits on every target.
//!
//! No function here allocates or panics: lengths are checked up front and a
//! mismatch is [`Error::BadGraph`].

use super::sums::{
    aggregate, aggregate_scratch_bytes, logits, logits_scratch_bytes, weight_limit, A_MAX,
};
use crate::error::{Error, Result};
use crate::kernels::align::align_up;
use crate::kernels::bytes::cast_mut;
use crate::kernels::isa::Kernels;
use crate::kernels::quantize::round_half_away_clamped;
use crate::kernels::rows::{nonzero, rows, rows_mut};
use crate::kernels::vector::{l2_normalize, sigmoid};

const TWO: core::num::NonZeroUsize = core::num::NonZeroUsize::MIN.saturating_add(1);

/// The real value of one int8 feature channel: `x = scale * q + offset`.
/// Stored as the `(scale bits, offset bits)` pairs of an int8 parameter
/// section (see [`crate::graph`]).
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C)]
pub struct ChannelAffine {
    /// Step between adjacent int8 values.
    pub scale: f32,
    /// Real value of the int8 value 0.
    pub offset: f32,
}

impl ChannelAffine {
    /// Whether the loader accepts it: a finite positive scale and a finite
    /// offset.
    pub fn is_valid(self) -> bool {
        self.scale.is_finite() && self.scale > 0.0 && self.offset.is_finite()
    }
}

/// The f32 weights of [`netvlad_i8`] (both matrices cluster-major, so that
/// each cluster's row is contiguous).
#[derive(Clone, Copy, Debug)]
pub struct VladI8Weights<'a> {
    /// Soft-assignment weights `[k][c]` (quantized per cluster at run time,
    /// after the channel scales and gates are folded in).
    pub assign: &'a [f32],
    /// Optional assignment bias `[k]`.
    pub assign_bias: Option<&'a [f32]>,
    /// Centroids `[k][c]`.
    pub centroids: &'a [f32],
}

/// Most points [`netvlad_i8`] accepts ([`super::sums::MAX_POINTS`]).
pub const VLAD_MAX_POINTS: usize = super::sums::MAX_POINTS;

/// Most rows [`squeeze_excite_gates_i8`] accepts: its per-channel sums of
/// int8 values are exact in `i32` up to `2^23` rows.
pub const SE_MAX_ROWS: usize = 1 << 23;

/// The pieces of [`netvlad_i8`]'s scratch, in bytes, in order.
#[derive(Clone, Copy, Debug)]
struct Layout {
    /// The 15-bit assignment weights, i16 `[k][c]`.
    weights: usize,
    /// i64 mass sums `[k]`, then f32 `s[k]`, `b[k]`, `t[k]`.
    clusters: usize,
    /// f32 `u[c]`, `o[c]`.
    channels: usize,
    /// i32 logits `[n][2k]`, then the f32 soft assignment in the first `k`
    /// of each row.
    soft: usize,
    /// The 15-bit soft assignment, u16 `[n][k]`.
    assign: usize,
    /// i64 `S`, `[k][c]`.
    sums: usize,
    /// Scratch of [`super::sums::logits`] and [`super::sums::aggregate`] (one at a time).
    kernels: usize,
}

impl Layout {
    fn new(n: usize, c: usize, k: usize) -> Option<Layout> {
        let kc = k.checked_mul(c)?;
        let nk = n.checked_mul(k)?;
        Some(Layout {
            weights: align_up(kc.checked_mul(2)?)?,
            clusters: align_up(k.checked_mul(20)?)?,
            channels: align_up(c.checked_mul(8)?)?,
            soft: align_up(nk.checked_mul(8)?)?,
            assign: align_up(nk.checked_mul(2)?)?,
            sums: align_up(kc.checked_mul(8)?)?,
            kernels: logits_scratch_bytes(n, c, k)?.max(aggregate_scratch_bytes(n, c, k)?),
        })
    }

    fn total(&self) -> Option<usize> {
        [
            self.clusters,
            self.channels,
            self.soft,
            self.assign,
            self.sums,
            self.kernels,
        ]
        .iter()
        .try_fold(self.weights, |a, &b| a.checked_add(b))
    }
}

/// Bytes of scratch [`netvlad_i8`] needs for `n` points, `c` channels and `k`
/// clusters (`None` if that overflows `usize`). The same on every target, so
/// a blob planned on a host runs on a device.
pub fn netvlad_i8_scratch_bytes(n: usize, c: usize, k: usize) -> Option<usize> {
    Layout::new(n, c, k)?.total()
}

/// Rows [`squeeze_excite_gates_i8`] sums in 16 bits before widening.
const SE_BLOCK_ROWS: usize = 256;

/// Bytes of scratch [`squeeze_excite_gates_i8`] needs (`None` on overflow).
pub fn squeeze_excite_i8_scratch_bytes(c: usize, hidden: usize) -> Option<usize> {
    c.checked_mul(2)?.checked_add(hidden)?.checked_mul(4)
}

/// `e^x` without a library call, branch-free so that loops over it
/// vectorise: Cody-Waite reduction `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and
/// Cephes' degree-6 polynomial for `e^r` (no fused multiply-add, so the same
/// bits on every target). Within 2 ulp of the exact `e^x` (1.5 ulp measured
/// against `libm::expf`) for `x` in `-87 ..= 88`; `x` is clamped to that
/// range first (NaN gives `e^-87`), so the result is always a finite normal
/// number.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    const LOG2E: f32 = core::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to an integer (ties to even) and leaves
    // that integer in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    // Not `clamp`: NaN must become a number too (`max` returns the other
    // operand).
    #[allow(clippy::manual_clamp)]
    let x = x.max(-87.0).min(88.0);
    let t = x * LOG2E + ROUND;
    let nf = t - ROUND;
    let r = (x - nf * LN2_HI) - nf * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5; // Cephes' 5.0000001201e-1, rounded to f32
    let y = p * r * r + r + 1.0;
    // `nf` in -126 ..= 127 and `y` in [0.7, 1.42]: adding `nf` to the
    // exponent field stays within the normal range.
    let n = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    f32::from_bits(y.to_bits().wrapping_add((n as u32) << 23))
}

/// Smallest exponent [`softmax_row`] evaluates: `e^-64 < 2^-92`, far below
/// the `2^-16` resolution of the quantized assignment, and large enough that
/// no softmax value is subnormal (subnormal arithmetic is slow on x86).
const EXP_FLOOR: f32 = -64.0;

/// Lanes of the partial maxima and sums of [`softmax_row`].
const LANES: usize = 16;

/// Softmax of one row in place with [`exp_approx`]: the maximum, the
/// exponentials (of at least [`EXP_FLOOR`]), their sum in [`LANES`] partial sums (element `j` into
/// partial `j % LANES`, in order) added in a fixed tree, then every
/// exponential times the reciprocal of the sum. Every step is a plain loop
/// LLVM vectorises, with the same result on every target.
#[inline(always)]
fn softmax_row(row: &mut [f32]) {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for chunk in &mut chunks {
        lanes
            .iter_mut()
            .zip(chunk)
            .for_each(|(m, &v)| *m = m.max(v));
    }
    lanes
        .iter_mut()
        .zip(chunks.remainder())
        .for_each(|(m, &v)| *m = m.max(v));
    let max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    row.iter_mut()
        .for_each(|v| *v = exp_approx((*v - max).max(EXP_FLOOR)));
    let mut part = [0.0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for chunk in &mut chunks {
        part.iter_mut().zip(chunk).for_each(|(p, &v)| *p += v);
    }
    part.iter_mut()
        .zip(chunks.remainder())
        .for_each(|(p, &v)| *p += v);
    let inv = 1.0 / tree_sum(&mut part);
    row.iter_mut().for_each(|v| *v *= inv);
}

/// The squeeze-and-excitation gates of int8 features `q` (`[rows][c]`, real
/// values per [`ChannelAffine`]): `gates = sigmoid(relu(mean . fc1) . fc2)`
/// with `mean[ch]` the mean over rows of channel `ch`'s real value, `fc1`
/// `[c][hidden]` and `fc2` `[hidden][c]`. The squeeze-excited features are
/// `gates[ch] * x[i][ch]`, which [`netvlad_i8`] applies.
///
/// The channel sums are exact `i32` (`rows <= SE_MAX_ROWS`), the mean is
/// `scale * (sum / rows) + offset`, and each dense layer sums in input order
/// (no fused multiply-add), so the result is the same on every target.
/// `scratch` holds [`squeeze_excite_i8_scratch_bytes`] bytes. Bad lengths,
/// `rows` of 0 or above [`SE_MAX_ROWS`] are [`Error::BadGraph`].
#[allow(clippy::too_many_arguments)]
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn squeeze_excite_gates_i8(
    q: &[i8],
    rows: usize,
    c: usize,
    hidden: usize,
    features: &[ChannelAffine],
    fc1: &[f32],
    fc2: &[f32],
    scratch: &mut [u8],
    gates: &mut [f32],
) -> Result<()> {
    let need = squeeze_excite_i8_scratch_bytes(c, hidden).ok_or(Error::BadGraph)?;
    let ch = c.checked_mul(hidden).ok_or(Error::BadGraph)?;
    if rows == 0
        || rows > SE_MAX_ROWS
        || c == 0
        || hidden == 0
        || Some(q.len()) != rows.checked_mul(c)
        || features.len() != c
        || fc1.len() != ch
        || fc2.len() != ch
        || gates.len() != c
        || scratch.len() < need
    {
        return Err(Error::BadGraph);
    }
    let (sums, rest) = scratch.split_at_mut_checked(c * 4).ok_or(Error::BadGraph)?;
    let (mean, rest) = rest.split_at_mut_checked(c * 4).ok_or(Error::BadGraph)?;
    let h = rest.get_mut(..hidden * 4).ok_or(Error::BadGraph)?;
    let sums: &mut [i32] = cast_mut(sums)?;
    sums.fill(0);
    {
        // Blocks of SE_BLOCK_ROWS rows summed in `i16` (in `mean`'s
        // scratch, before the means), twice the lanes of `i32`:
        // |block sum| <= 128 * SE_BLOCK_ROWS = 2^15, exact (-2^15 fits).
        // The rows are taken SE_BLOCK_ROWS at a time from one iterator
        // (no block length to compute, so no chunk size that could be 0).
        let partial: &mut [i16] = cast_mut(mean.get_mut(..c * 2).ok_or(Error::BadGraph)?)?;
        let mut q_rows = q.chunks_exact(c);
        while q_rows.len() > 0 {
            partial.fill(0);
            for row in q_rows.by_ref().take(SE_BLOCK_ROWS) {
                for (p, &v) in partial.iter_mut().zip(row) {
                    *p = p.wrapping_add(i16::from(v));
                }
            }
            for (s, &p) in sums.iter_mut().zip(partial.iter()) {
                // |sum| <= 128 * rows <= 2^30: exact.
                *s = s.wrapping_add(i32::from(p));
            }
        }
    }
    let (mean, h): (&mut [f32], &mut [f32]) = (cast_mut(mean)?, cast_mut(h)?);
    let inv_rows = 1.0 / rows as f32;
    for ((m, &s), f) in mean.iter_mut().zip(sums.iter()).zip(features) {
        *m = f.scale * (s as f32 * inv_rows) + f.offset;
    }
    h.fill(0.0);
    for (&m, w) in mean.iter().zip(fc1.chunks_exact(hidden)) {
        h.iter_mut().zip(w).for_each(|(o, &wv)| *o += m * wv);
    }
    h.iter_mut().for_each(|v| *v = v.max(0.0));
    gates.fill(0.0);
    for (&hv, w) in h.iter().zip(fc2.chunks_exact(c)) {
        gates.iter_mut().zip(w).for_each(|(o, &wv)| *o += hv * wv);
    }
    gates.iter_mut().for_each(|g| *g = sigmoid(*g));
    Ok(())
}

/// The sum of `a[i] * b[i]` in [`LANES`] partial sums added in a fixed tree
/// (vectorises; the same bits on every target).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut part = [0.0f32; LANES];
    let mut ca = a.chunks_exact(LANES);
    let mut cb = b.chunks_exact(LANES);
    for (x, y) in (&mut ca).zip(&mut cb) {
        part.iter_mut()
            .zip(x.iter().zip(y))
            .for_each(|(p, (&u, &v))| *p += u * v);
    }
    part.iter_mut()
        .zip(ca.remainder().iter().zip(cb.remainder()))
        .for_each(|(p, (&u, &v))| *p += u * v);
    tree_sum(&mut part)
}

/// Adds `part` pairwise in a fixed tree (halves, then quarters, ...).
#[inline(always)]
fn tree_sum(part: &mut [f32; LANES]) -> f32 {
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        let (lo, hi) = part.split_at_mut(width);
        lo.iter_mut().zip(hi.iter()).for_each(|(a, &b)| *a += b);
    }
    part[0]
}

/// NetVLAD over int8 features `q` (`[n][c]`), as specified in the module
/// documentation; the result `V` (`[k][c]` f32) is written to `out` (its
/// `k * c * 4` bytes, 4-byte aligned). `features` is `[c]`, `gates` `[c]`
/// when given; `scratch` holds at least [`netvlad_i8_scratch_bytes`] bytes,
/// 4-byte aligned. The integer sums run in the variant `kernels` names
/// (every variant gives the same bits). Bad lengths, `n` above [`VLAD_MAX_POINTS`] or bad
/// alignment are [`Error::BadGraph`] (or [`Error::Misaligned`]). Non-finite
/// weights or gates never panic; they give non-finite descriptors.
#[allow(clippy::too_many_arguments)]
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn netvlad_i8(
    kernels: Kernels,
    q: &[i8],
    n: usize,
    c: usize,
    k: usize,
    features: &[ChannelAffine],
    gates: Option<&[f32]>,
    weights: VladI8Weights<'_>,
    scratch: &mut [u8],
    out: &mut [u8],
) -> Result<()> {
    let layout = Layout::new(n, c, k).ok_or(Error::BadGraph)?;
    let need = layout.total().ok_or(Error::BadGraph)?;
    let kc = k.checked_mul(c).ok_or(Error::BadGraph)?;
    let (c_nz, k_nz) = (nonzero(c, Error::BadGraph)?, nonzero(k, Error::BadGraph)?);
    let k2 = k_nz.checked_mul(TWO).ok_or(Error::BadGraph)?;
    if n == 0
        || n > VLAD_MAX_POINTS
        || c == 0
        || k == 0
        || Some(q.len()) != n.checked_mul(c)
        || features.len() != c
        || gates.is_some_and(|g| g.len() != c)
        || weights.assign.len() != kc
        || weights.assign_bias.is_some_and(|b| b.len() != k)
        || weights.centroids.len() != kc
        || Some(out.len()) != kc.checked_mul(4)
        || scratch.len() < need
    {
        return Err(Error::BadGraph);
    }
    let (wq, rest) = scratch
        .split_at_mut_checked(layout.weights)
        .ok_or(Error::BadGraph)?;
    let (clusters, rest) = rest
        .split_at_mut_checked(layout.clusters)
        .ok_or(Error::BadGraph)?;
    let (channels, rest) = rest
        .split_at_mut_checked(layout.channels)
        .ok_or(Error::BadGraph)?;
    let (soft, rest) = rest
        .split_at_mut_checked(layout.soft)
        .ok_or(Error::BadGraph)?;
    let (aq, rest) = rest
        .split_at_mut_checked(layout.assign)
        .ok_or(Error::BadGraph)?;
    let (sums, rest) = rest
        .split_at_mut_checked(layout.sums)
        .ok_or(Error::BadGraph)?;
    let sums_scratch = rest.get_mut(..layout.kernels).ok_or(Error::BadGraph)?;
    let wq: &mut [i16] = cast_mut::<i16>(wq)?.get_mut(..kc).ok_or(Error::BadGraph)?;
    let (mass, per_cluster) = clusters
        .split_at_mut_checked(8 * k)
        .ok_or(Error::BadGraph)?;
    let mass: &mut [i64] = cast_mut::<i64>(mass)?.get_mut(..k).ok_or(Error::BadGraph)?;
    let per_cluster: &mut [f32] = cast_mut(per_cluster)?;
    let (step, rest) = per_cluster.split_at_mut_checked(k).ok_or(Error::BadGraph)?;
    let (bias, rest) = rest.split_at_mut_checked(k).ok_or(Error::BadGraph)?;
    let t = rest.get_mut(..k).ok_or(Error::BadGraph)?;
    let channels: &mut [f32] = cast_mut(channels)?;
    let (u, rest) = channels.split_at_mut_checked(c).ok_or(Error::BadGraph)?;
    let o = rest.get_mut(..c).ok_or(Error::BadGraph)?;
    let aq: &mut [u16] = cast_mut::<u16>(aq)?
        .get_mut(..n * k)
        .ok_or(Error::BadGraph)?;
    let soft = soft.get_mut(..n * 2 * k * 4).ok_or(Error::BadGraph)?;
    let sums: &mut [i64] = cast_mut::<i64>(sums)?
        .get_mut(..kc)
        .ok_or(Error::BadGraph)?;

    // Channels: u = g * scale, o = g * offset.
    for ((uv, ov), f) in u.iter_mut().zip(o.iter_mut()).zip(features) {
        *uv = f.scale;
        *ov = f.offset;
    }
    if let Some(g) = gates {
        u.iter_mut().zip(g).for_each(|(v, &g)| *v *= g);
        o.iter_mut().zip(g).for_each(|(v, &g)| *v *= g);
    }

    // 1. Per-cluster 15-bit assignment weights, and the folded bias.
    let limit = weight_limit(c);
    for (j, ((row, dst), (st, b))) in rows(weights.assign, c_nz)
        .zip(rows_mut(wq, c_nz))
        .zip(step.iter_mut().zip(bias.iter_mut()))
        .enumerate()
    {
        let max = row
            .iter()
            .zip(u.iter())
            .fold(0.0f32, |m, (&w, &uv)| m.max(abs(uv * w)));
        let ok = max > 0.0 && max.is_finite();
        let inv = if ok { f32::from(limit) / max } else { 0.0 };
        *st = if ok { max / f32::from(limit) } else { 0.0 };
        let lim = i32::from(limit);
        for ((d, &w), &uv) in dst.iter_mut().zip(row).zip(u.iter()) {
            *d = round_half_away_clamped(uv * w * inv, -lim, lim) as i16;
        }
        let b0 = weights.assign_bias.and_then(|b| b.get(j)).copied();
        *b = b0.unwrap_or(0.0) + dot(o, row);
    }

    // 2. Integer logits, then 3. the softmax (in the first k of each row);
    // `t` tracks each cluster's largest assignment.
    logits(kernels, n, c, k, q, wq, sums_scratch, cast_mut(soft)?)?;
    let soft: &mut [f32] = cast_mut(soft)?;
    t.fill(0.0);
    for row in rows_mut(soft, k2) {
        let row = row.get_mut(..k).unwrap_or(&mut []);
        for ((v, &s), &b) in row.iter_mut().zip(step.iter()).zip(bias.iter()) {
            *v = (v.to_bits() as i32) as f32 * s + b;
        }
        softmax_row(row);
        t.iter_mut()
            .zip(row.iter())
            .for_each(|(m, &a)| *m = m.max(a));
    }

    // 4. The 15-bit assignment and the masses; `step` now holds
    // A_MAX / max and `t` the step max / A_MAX.
    let a_max = f32::from(A_MAX);
    for (r, tv) in step.iter_mut().zip(t.iter_mut()) {
        let ok = *tv > 0.0 && tv.is_finite();
        *r = if ok { a_max / *tv } else { 0.0 };
        *tv = if ok { *tv / a_max } else { 0.0 };
    }
    mass.fill(0);
    for (row, dst) in rows(soft, k2).zip(rows_mut(aq, k_nz)) {
        for (((d, &a), &r), m) in dst
            .iter_mut()
            .zip(row)
            .zip(step.iter())
            .zip(mass.iter_mut())
        {
            let w = round_half_away_clamped(a * r, 0, i32::from(A_MAX));
            *d = w as u16;
            *m += i64::from(w);
        }
    }

    // 5. Exact integer aggregation, then 6. the f32 result.
    aggregate(kernels, n, c, k, aq, q, sums_scratch, sums)?;
    let v: &mut [f32] = cast_mut(out)?;
    for ((((row, centroid), srow), &tv), &m) in rows_mut(v, c_nz)
        .zip(rows(weights.centroids, c_nz))
        .zip(rows(sums, c_nz))
        .zip(t.iter())
        .zip(mass.iter())
    {
        let m = tv * m as f32;
        for ((((x, &s), &uv), &ov), &ct) in row
            .iter_mut()
            .zip(srow)
            .zip(u.iter())
            .zip(o.iter())
            .zip(centroid)
        {
            *x = tv * uv * s as f32 + m * (ov - ct);
        }
        l2_normalize(row);
    }
    l2_normalize(v);
    Ok(())
}

/// `|x|` by clearing the sign bit (vectorises; `f32::abs` is not in `core`
/// at the MSRV).
#[inline(always)]
fn abs(x: f32) -> f32 {
    f32::from_bits(x.to_bits() & 0x7fff_ffff)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec;
    use std::vec::Vec;

    use crate::kernels::test_rng::Rng;

    /// Ulps between two positive finite floats.
    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i32).abs_diff(b.to_bits() as i32)
    }

    #[test]
    fn exp_approx_within_2_ulp_of_libm() {
        let mut worst = 0;
        let mut x = -87.0f32;
        while x <= 88.0 {
            worst = worst.max(ulps(exp_approx(x), libm::expf(x)));
            x += 1.0 / 1024.0;
        }
        let mut rng = Rng(99);
        for _ in 0..200_000 {
            let x = rng.f32() * 87.0;
            worst = worst.max(ulps(exp_approx(x), libm::expf(x)));
            let x = rng.f32() * 0.01;
            worst = worst.max(ulps(exp_approx(x), libm::expf(x)));
        }
        // libm is within 1 ulp of exact: 1 + 1 bounds the documented 2.
        assert!(worst <= 1, "worst {worst} ulp");
        // Table of known values.
        for (x, want) in [
            (0.0f32, 1.0f32),
            (1.0, core::f32::consts::E),
            (-1.0, 1.0 / core::f32::consts::E),
            (core::f32::consts::LN_2, 2.0),
            (-10.0, 4.539_993e-5),
        ] {
            assert!(ulps(exp_approx(x), want) <= 2, "{x}");
        }
        // Clamped: always finite and normal.
        for x in [-1e30, -88.0, -200.0, f32::NEG_INFINITY, f32::NAN] {
            assert_eq!(exp_approx(x), exp_approx(-87.0), "{x}");
        }
        for x in [1e30, 89.0, f32::INFINITY] {
            assert_eq!(exp_approx(x), exp_approx(88.0), "{x}");
            assert!(exp_approx(x).is_finite());
        }
        assert!(exp_approx(-87.0).is_normal());
    }

    /// The f32 NetVLAD of the real (dequantized, gated) features.
    fn float_netvlad(
        q: &[i8],
        n: usize,
        c: usize,
        k: usize,
        features: &[ChannelAffine],
        gates: Option<&[f32]>,
        w: VladI8Weights<'_>,
    ) -> Vec<f32> {
        let mut x: Vec<f32> = q
            .chunks_exact(c)
            .flat_map(|row| {
                row.iter().enumerate().map(|(ch, &v)| {
                    let g = gates.map_or(1.0, |g| g[ch]);
                    g * (features[ch].scale * f32::from(v) + features[ch].offset)
                })
            })
            .collect();
        let mut scratch = vec![0.0f32; (2 * n + 1) * k];
        let mut out = vec![0.0f32; k * c];
        // The f32 kernel takes the assignment channel-major.
        let assign: Vec<f32> = (0..c * k).map(|i| w.assign[(i % k) * c + i / k]).collect();
        let fw = super::super::VladWeights {
            assign: &assign,
            assign_bias: w.assign_bias,
            centroids: w.centroids,
        };
        super::super::netvlad(
            crate::kernels::isa::Kernels::PORTABLE,
            &mut x,
            n,
            c,
            k,
            false,
            fw,
            &mut scratch,
            &mut out,
        )
        .unwrap();
        out
    }

    fn cosine(a: &[f32], b: &[f32]) -> f32 {
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        let na: f32 = a.iter().map(|x| x * x).sum();
        let nb: f32 = b.iter().map(|x| x * x).sum();
        dot / libm::sqrtf(na * nb)
    }

    /// Runs `netvlad_i8` on an aligned buffer.
    #[allow(clippy::too_many_arguments)]
    fn run_i8(
        q: &[i8],
        n: usize,
        c: usize,
        k: usize,
        features: &[ChannelAffine],
        gates: Option<&[f32]>,
        w: VladI8Weights<'_>,
    ) -> Result<Vec<f32>> {
        let bytes = netvlad_i8_scratch_bytes(n, c, k).unwrap();
        let mut scratch = vec![0u32; bytes.div_ceil(4)];
        let mut out = vec![0.0f32; k * c];
        // SAFETY: test-only byte views of u32 / f32 buffers.
        let (s, o) = unsafe {
            (
                core::slice::from_raw_parts_mut(scratch.as_mut_ptr().cast::<u8>(), bytes),
                core::slice::from_raw_parts_mut(out.as_mut_ptr().cast::<u8>(), k * c * 4),
            )
        };
        netvlad_i8(Kernels::detect(), q, n, c, k, features, gates, w, s, o)?;
        Ok(out)
    }

    struct Case {
        q: Vec<i8>,
        features: Vec<ChannelAffine>,
        gates: Vec<f32>,
        assign: Vec<f32>,
        bias: Vec<f32>,
        centroids: Vec<f32>,
    }

    fn case(n: usize, c: usize, k: usize, rng: &mut Rng) -> Case {
        let zp = rng.below(200) as i32 - 100;
        let per_channel = rng.next().is_multiple_of(2);
        Case {
            q: rng.i8s(n * c),
            features: (0..c)
                .map(|_| {
                    let scale = if per_channel {
                        0.01 + 0.02 * (rng.f32() + 1.0)
                    } else {
                        0.02
                    };
                    let offset = if per_channel {
                        rng.f32()
                    } else {
                        -scale * zp as f32
                    };
                    ChannelAffine { scale, offset }
                })
                .collect(),
            gates: (0..c).map(|_| 0.5 + 0.5 * rng.f32()).collect(),
            assign: (0..c * k).map(|_| rng.f32() * 0.5).collect(),
            bias: (0..k).map(|_| rng.f32()).collect(),
            centroids: (0..k * c).map(|_| rng.f32()).collect(),
        }
    }

    impl Case {
        fn weights(&self) -> VladI8Weights<'_> {
            VladI8Weights {
                assign: &self.assign,
                assign_bias: Some(&self.bias),
                centroids: &self.centroids,
            }
        }
    }

    #[test]
    fn netvlad_i8_follows_float_netvlad() {
        let mut rng = Rng(0x0bad_cafe);
        for &(n, c, k) in &[
            (64usize, 32usize, 8usize),
            (300, 70, 16),
            (513, 96, 9),
            (2, 5, 3),
        ] {
            let t = case(n, c, k, &mut rng);
            for gates in [None, Some(&t.gates[..])] {
                let got = run_i8(&t.q, n, c, k, &t.features, gates, t.weights()).unwrap();
                let want = float_netvlad(&t.q, n, c, k, &t.features, gates, t.weights());
                // With 15-bit weights and assignment, the int8 NetVLAD is the
                // f32 one to within float rounding and the 1/32767 steps.
                let err: f32 = got.iter().zip(&want).map(|(a, b)| (a - b) * (a - b)).sum();
                let rel = libm::sqrtf(err);
                let what = |what: &str| {
                    std::format!("n={n} c={c} k={k} gates={}: {what}", gates.is_some())
                };
                assert!(cosine(&got, &want) > 0.99999, "{}", what("cosine"));
                assert!(rel < 2e-4, "{} {rel}", what("relative L2"));
                let norm: f32 = got.iter().map(|x| x * x).sum();
                assert!((norm - 1.0).abs() < 1e-4);
                // Deterministic.
                let again = run_i8(&t.q, n, c, k, &t.features, gates, t.weights()).unwrap();
                assert!(got
                    .iter()
                    .zip(&again)
                    .all(|(a, b)| a.to_bits() == b.to_bits()));
            }
        }
    }

    #[test]
    fn netvlad_i8_rejects_bad_arguments_and_survives_bad_values() {
        let mut rng = Rng(5);
        let (n, c, k) = (9, 6, 4);
        let t = case(n, c, k, &mut rng);
        let bad = Err(Error::BadGraph);
        let w = t.weights();
        let f = &t.features;
        assert!(run_i8(&t.q, n, c, k, f, None, w).is_ok());
        assert_eq!(run_i8(&t.q[1..], n, c, k, f, None, w), bad);
        assert_eq!(run_i8(&t.q, n, c, k, &f[1..], None, w), bad);
        assert_eq!(run_i8(&t.q, n, c, k, f, Some(&t.gates[1..]), w), bad);
        let short = VladI8Weights {
            assign: &t.assign[1..],
            ..w
        };
        assert_eq!(run_i8(&t.q, n, c, k, f, None, short), bad);
        let short = VladI8Weights {
            assign_bias: Some(&t.bias[1..]),
            ..w
        };
        assert_eq!(run_i8(&t.q, n, c, k, f, None, short), bad);
        let short = VladI8Weights {
            centroids: &t.centroids[1..],
            ..w
        };
        assert_eq!(run_i8(&t.q, n, c, k, f, None, short), bad);
        // Short scratch or output, zero and huge dims.
        let mut scratch = vec![0u8; 16];
        let mut out = vec![0u8; k * c * 4];
        let bad_unit = Err(Error::BadGraph);
        let mut call = |q: &[i8], n| {
            netvlad_i8(
                Kernels::detect(),
                q,
                n,
                c,
                k,
                f,
                None,
                w,
                &mut scratch,
                &mut out,
            )
        };
        assert_eq!(call(&t.q, n), bad_unit);
        assert_eq!(call(&[], 0), bad_unit);
        assert_eq!(call(&t.q, usize::MAX), bad_unit);
        assert_eq!(netvlad_i8_scratch_bytes(usize::MAX, 2, 2), None);
        assert_eq!(netvlad_i8_scratch_bytes(4, usize::MAX, 2), None);
        // Non-finite weights and gates: no panic.
        let nan_assign = vec![f32::NAN; c * k];
        let nan = VladI8Weights {
            assign: &nan_assign,
            ..w
        };
        assert!(run_i8(&t.q, n, c, k, f, None, nan).is_ok());
        let inf_gates = vec![f32::INFINITY; c];
        assert!(run_i8(&t.q, n, c, k, f, Some(&inf_gates), w).is_ok());
        let zero_assign = vec![0.0; c * k];
        let zero = VladI8Weights {
            assign: &zero_assign,
            assign_bias: None,
            ..w
        };
        let v = run_i8(&t.q, n, c, k, f, None, zero).unwrap();
        assert!(v.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn squeeze_excite_gates_follow_float() {
        // 37 rows; 600 (past two 16-bit blocks) with channels 0 and 1 at
        // the int8 extremes.
        for rows in [37, 600] {
            squeeze_excite_case(rows);
        }
    }

    fn squeeze_excite_case(rows: usize) {
        let mut rng = Rng(0xfeed);
        let (c, hidden) = (24, 6);
        let mut t = case(rows, c, 1, &mut rng);
        if rows > SE_BLOCK_ROWS {
            for row in t.q.chunks_exact_mut(c) {
                row[0] = i8::MIN;
                row[1] = i8::MAX;
            }
        }
        let fc1: Vec<f32> = (0..c * hidden).map(|_| rng.f32()).collect();
        let fc2: Vec<f32> = (0..c * hidden).map(|_| rng.f32()).collect();
        let mut scratch = vec![0u32; squeeze_excite_i8_scratch_bytes(c, hidden).unwrap() / 4];
        // SAFETY: test-only byte view of a u32 buffer.
        let s = unsafe {
            core::slice::from_raw_parts_mut(scratch.as_mut_ptr().cast::<u8>(), scratch.len() * 4)
        };
        let mut gates = vec![0.0; c];
        squeeze_excite_gates_i8(
            &t.q,
            rows,
            c,
            hidden,
            &t.features,
            &fc1,
            &fc2,
            s,
            &mut gates,
        )
        .unwrap();
        // Float reference in f64.
        let mean: Vec<f64> = (0..c)
            .map(|ch| {
                let f = t.features[ch];
                (0..rows)
                    .map(|i| f64::from(f.scale) * f64::from(t.q[i * c + ch]) + f64::from(f.offset))
                    .sum::<f64>()
                    / rows as f64
            })
            .collect();
        let h: Vec<f64> = (0..hidden)
            .map(|j| {
                (0..c)
                    .map(|ch| mean[ch] * f64::from(fc1[ch * hidden + j]))
                    .sum::<f64>()
                    .max(0.0)
            })
            .collect();
        for (ch, &g) in gates.iter().enumerate() {
            let z: f64 = (0..hidden).map(|j| h[j] * f64::from(fc2[j * c + ch])).sum();
            let want = 1.0 / (1.0 + (-z).exp());
            assert!((f64::from(g) - want).abs() < 1e-5, "{ch}: {g} vs {want}");
        }
        let bad = Err(Error::BadGraph);
        let call = |q: &[i8], rows, s: &mut [u8], g: &mut [f32]| {
            squeeze_excite_gates_i8(q, rows, c, hidden, &t.features, &fc1, &fc2, s, g)
        };
        assert_eq!(call(&t.q[1..], rows, s, &mut gates), bad);
        assert_eq!(call(&t.q, 0, s, &mut gates), bad);
        assert_eq!(call(&t.q, SE_MAX_ROWS + 1, s, &mut gates), bad);
        assert_eq!(call(&t.q, rows, s, &mut gates[1..]), bad);
        let len = s.len();
        assert_eq!(call(&t.q, rows, &mut s[..len - 4], &mut gates), bad);
    }
}
