//! The reference spherical sampling grid (reference-model.md 2.2, 2.3), emulated
//! exactly on the host, and the builders of the fixed-point tables that
//! [`panoloc::sphere`] decodes (the table format is documented there).
//!
//! The grid is computed in `f64` with the same operations in the same order as the
//! reference's numpy code (`GridGenerator`), using the system libm for the
//! transcendentals, then cast to `f32` exactly where the reference does. numpy
//! before 1.22, or without AVX512, uses that same libm; newer numpy on AVX512 CPUs
//! differs from it by an ulp in some `tan` / `arctan` / `arcsin` results, which did
//! not change any index at the sizes of `host-tests/golden/sphere`.
//!
//! Sample order everywhere: `[(ho * taps + t) * out_w + wo]`, tap `t = i * k + j`.

use std::f64::consts::PI;

use anyhow::{bail, ensure, Context, Result};
use panoloc::sphere::{
    bilinear_column, nearest_column, BilinearTable, BilinearTap, NearestTable, SphereGeom,
    EXCEPTION_OUTSIDE, OUTSIDE, SPHERE_Q,
};

/// Per-(output row, tap) part of the reference grid.
#[derive(Clone, Copy, Debug)]
struct RowTap {
    /// `py = (lat / pi + 0.5) * H` (f64).
    py: f64,
    /// The one-argument `atan` longitude offset (f64), before `+ lon_w`.
    lon: f64,
}

/// Python's float `%` (numpy `remainder`): the result has the sign of `m`.
fn py_mod(x: f64, m: f64) -> f64 {
    let r = x % m;
    if r != 0.0 {
        if (r < 0.0) != (m < 0.0) {
            r + m
        } else {
            r
        }
    } else {
        0.0f64.copysign(m)
    }
}

/// Validated geometry, as a `SphereGeom`.
fn geom(h: usize, w: usize, k: usize, s: usize) -> Result<SphereGeom> {
    let g = SphereGeom { h, w, k, stride: s };
    g.validate()
        .map_err(|e| anyhow::anyhow!("bad spherical layer geometry {h}x{w} k{k} s{s}: {e}"))?;
    Ok(g)
}

/// The grid's (row, tap) part, `[ho * taps + t]`, as the reference's numpy code
/// computes it.
fn row_taps(g: &SphereGeom) -> Vec<RowTap> {
    let (hf, wf, k) = (g.h as f64, g.w as f64, g.k);
    let dlat = PI / hf;
    let dlon = 2.0 * PI / wf;
    let half = (k / 2) as i64;
    let r: Vec<f64> = (-half..=half).map(|v| v as f64).collect();
    let ker_x: Vec<f64> = r.iter().map(|&v| (v * dlon).tan()).collect();
    let ker_y: Vec<f64> = r
        .iter()
        .map(|&v| (v * dlat).tan() / (v * dlon).cos())
        .collect();
    // Per tap: kx, ky, rho, cos_nu, sin_nu.
    let mut tap = Vec::with_capacity(k * k);
    for (i, &ky) in ker_y.iter().enumerate() {
        for (j, &kx) in ker_x.iter().enumerate() {
            let mut rho = (kx * kx + ky * ky).sqrt();
            if i == k / 2 && j == k / 2 {
                rho = 1e-8;
            }
            let nu = rho.atan();
            tap.push((kx, ky, rho, nu.cos(), nu.sin()));
        }
    }
    let mut out = Vec::with_capacity(g.out_h() * k * k);
    for ho in 0..g.out_h() {
        let hrow = (ho * g.stride) as f64;
        let lat_h = ((hrow / hf) - 0.5) * PI;
        let (sin_h, cos_h) = (lat_h.sin(), lat_h.cos());
        for &(kx, ky, rho, cos_nu, sin_nu) in &tap {
            let lat = (cos_nu * sin_h + ky * sin_nu * cos_h / rho).asin();
            let lon = (kx * sin_nu / (rho * cos_h * cos_nu - ky * sin_h * sin_nu)).atan();
            out.push(RowTap {
                py: (lat / PI + 0.5) * hf,
                lon,
            });
        }
    }
    out
}

/// `lon_w` of every output column.
fn column_lons(g: &SphereGeom) -> Vec<f64> {
    let wf = g.w as f64;
    (0..g.out_w())
        .map(|wo| (((wo * g.stride) as f64 / wf) - 0.5) * (2.0 * PI))
        .collect()
}

/// `px` (f64, in `[0, W]`) of a (row, tap) at a column with longitude `lon_w`.
#[inline]
fn px_of(rt: &RowTap, lon_w: f64, wf: f64) -> f64 {
    let lon = rt.lon + lon_w;
    py_mod((lon / (2.0 * PI) + 0.5) * wf, wf)
}

/// The f32 grid coordinate `(p / size) * 2 - 1` of a pixel position.
#[inline]
fn to_grid(p: f64, size: f64) -> f32 {
    ((p / size) * 2.0 - 1.0) as f32
}

/// Nearest index of one f32 grid coordinate (`align_corners=True`), or `None`
/// outside `[0, size - 1]` (or NaN).
#[inline]
fn nearest_index(g: f32, size: usize) -> Option<u32> {
    let i = ((g + 1.0) * ((size as f32 - 1.0) / 2.0)).round_ties_even();
    if i >= 0.0 && i <= size as f32 - 1.0 {
        Some(i as u32)
    } else {
        None
    }
}

/// Bilinear source coordinate of one f32 grid coordinate (`align_corners=False`):
/// `((g + 1) * size - 1) / 2` in f32.
#[inline]
fn bilinear_coord(g: f32, size: usize) -> f32 {
    ((g + 1.0) * size as f32 - 1.0) / 2.0
}

/// `round(px * 2^Q) mod (W << Q)`, the table offset of a position `px` in `[0, W]`.
fn offset_q(px: f64, w: usize) -> u32 {
    let period = (w as u64) << SPHERE_Q;
    let q = (px * f64::from(1u32 << SPHERE_Q)).round_ties_even();
    let q = if q.is_finite() && q >= 0.0 {
        q as u64
    } else {
        0
    };
    (q % period) as u32
}

/// The reference sampling grid `[gx, gy]` (f32, as fed to `grid_sample`), in the
/// order `[(ho * taps + t) * out_w + wo]`. Panics on an invalid geometry (see
/// [`SphereGeom::validate`]).
pub fn reference_grid(h: usize, w: usize, k: usize, s: usize) -> Vec<[f32; 2]> {
    let g = geom(h, w, k, s).expect("valid spherical geometry");
    let (hf, wf) = (h as f64, w as f64);
    let lons = column_lons(&g);
    let mut out = Vec::with_capacity(g.out_h() * g.taps() * g.out_w());
    for rt in row_taps(&g) {
        let gy = to_grid(rt.py, hf);
        for &lon_w in &lons {
            out.push([to_grid(px_of(&rt, lon_w, wf), wf), gy]);
        }
    }
    out
}

/// The reference nearest sample `(iy, ix)` (spherical convolution,
/// `grid_sample(mode='nearest', align_corners=True)`), `None` where it reads zero,
/// in the order of [`reference_grid`]. Panics on an invalid geometry.
pub fn reference_nearest(h: usize, w: usize, k: usize, s: usize) -> Vec<Option<(u32, u32)>> {
    reference_grid(h, w, k, s)
        .into_iter()
        .map(|[gx, gy]| Some((nearest_index(gy, h)?, nearest_index(gx, w)?)))
        .collect()
}

/// The reference bilinear sample (spherical max-pool,
/// `grid_sample(mode='bilinear', align_corners=False)`): neighbour indices and
/// weights exactly as the reference's f32 arithmetic gives them, in the order of
/// [`reference_grid`]. Panics on an invalid geometry.
pub fn reference_bilinear(h: usize, w: usize, k: usize, s: usize) -> Vec<BilinearTap> {
    reference_grid(h, w, k, s)
        .into_iter()
        .map(|[gx, gy]| bilinear_tap_exact(gx, gy, h, w))
        .collect()
}

/// One exact f32 bilinear sample, outside neighbours as [`OUTSIDE`] with weight 0.
fn bilinear_tap_exact(gx: f32, gy: f32, h: usize, w: usize) -> BilinearTap {
    let (ix, iy) = (bilinear_coord(gx, w), bilinear_coord(gy, h));
    let (x0, y0) = (ix.floor(), iy.floor());
    let (wx, wy) = (ix - x0, iy - y0);
    let mut tap = BilinearTap::default();
    if !(ix.is_finite() && iy.is_finite()) {
        tap.idx = [OUTSIDE; 4];
        return tap;
    }
    let (x0, y0) = (x0 as i64, y0 as i64);
    for n in 0..4 {
        let (dy, dx) = ((n >> 1) as i64, (n & 1) as i64);
        let (x, y) = (x0 + dx, y0 + dy);
        if (0..w as i64).contains(&x) && (0..h as i64).contains(&y) {
            tap.idx[n] = (y * w as i64 + x) as u32;
            let fx = if dx == 1 { wx } else { 1.0 - wx };
            let fy = if dy == 1 { wy } else { 1.0 - wy };
            tap.weight[n] = fx * fy;
        } else {
            tap.idx[n] = OUTSIDE;
        }
    }
    tap
}

/// Nearest (spherical convolution) table of one layer: see [`panoloc::sphere`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct NearestTables {
    /// `[iy, off_q]` per (output row, tap).
    pub rows: Vec<u32>,
    /// `[ho, t, wo, ix]` records where the fixed-point prediction is not exact.
    pub exceptions: Vec<u16>,
}

impl NearestTables {
    /// Number of exception records.
    pub fn exception_count(&self) -> usize {
        self.exceptions.len() / 4
    }
}

/// Builds the nearest table of a spherical convolution on an `h x w` input with a
/// `k x k` kernel and stride `s`, then checks it by decoding every output row with
/// [`NearestTable`] and comparing with [`reference_nearest`]; any mismatch is an
/// error.
pub fn build_nearest(h: usize, w: usize, k: usize, s: usize) -> Result<NearestTables> {
    let g = geom(h, w, k, s)?;
    let (hf, wf) = (h as f64, w as f64);
    let (taps, out_w) = (g.taps(), g.out_w());
    let lons = column_lons(&g);
    let mut tables = NearestTables::default();
    for (rec, rt) in row_taps(&g).iter().enumerate() {
        let (ho, t) = (rec / taps, rec % taps);
        let iy = nearest_index(to_grid(rt.py, hf), h);
        let off_q = offset_q(px_of(rt, lons[0], wf), w);
        tables.rows.push(iy.unwrap_or(OUTSIDE));
        tables.rows.push(off_q);
        if iy.is_none() {
            continue;
        }
        for (wo, &lon_w) in lons.iter().enumerate() {
            let exact = nearest_index(to_grid(px_of(rt, lon_w, wf), wf), w);
            let predicted = nearest_column(w, s, off_q, wo).context("column prediction")?;
            if exact != Some(predicted) {
                let ix = match exact {
                    Some(ix) => u16::try_from(ix)?,
                    None => EXCEPTION_OUTSIDE,
                };
                tables.exceptions.extend_from_slice(&[
                    u16::try_from(ho)?,
                    u16::try_from(t)?,
                    u16::try_from(wo)?,
                    ix,
                ]);
            }
        }
    }
    // Check: decode every row and compare with the reference.
    let reference = reference_nearest(h, w, k, s);
    let table = NearestTable::new(g, &tables.rows, &tables.exceptions)
        .map_err(|e| anyhow::anyhow!("nearest table {h}x{w} k{k} s{s} rejected: {e}"))?;
    let mut row = vec![0u32; taps * out_w];
    for ho in 0..g.out_h() {
        table
            .fill_row(ho, &mut row)
            .map_err(|e| anyhow::anyhow!("fill_row {ho}: {e}"))?;
        for t in 0..taps {
            for wo in 0..out_w {
                let want = match reference[(ho * taps + t) * out_w + wo] {
                    Some((iy, ix)) => iy * w as u32 + ix,
                    None => OUTSIDE,
                };
                let got = row[t * out_w + wo];
                if got != want {
                    bail!("nearest table {h}x{w} k{k} s{s}: row {ho} tap {t} column {wo} decodes to {got}, reference {want}");
                }
            }
        }
    }
    Ok(tables)
}

/// Largest difference, over pixel indices, between the weights two bilinear
/// samples give that pixel (outside neighbours count as weight 0).
pub fn bilinear_difference(a: &BilinearTap, b: &BilinearTap) -> f32 {
    let weight_of = |tap: &BilinearTap, idx: u32| -> f32 {
        (0..4)
            .filter(|&n| tap.idx[n] == idx)
            .map(|n| tap.weight[n])
            .sum()
    };
    a.idx
        .iter()
        .chain(b.idx.iter())
        .filter(|&&i| i != OUTSIDE)
        .map(|&i| (weight_of(a, i) - weight_of(b, i)).abs())
        .fold(0.0, f32::max)
}

/// Builds the bilinear (spherical max-pool) table of an `h x w` input, kernel `k`,
/// stride `s`: `[y0, wy bits, off_q]` per (output row, tap). `off_q` is
/// `round(px * 2^Q) mod (W << Q)` of the column-0 position; where that puts one
/// column on the other side of the longitude seam than the reference (a position
/// within 2^-17 px of `W`), it is moved by one unit so that the decoded neighbours
/// agree. The result is checked against [`reference_bilinear`] (indices of
/// non-negligible weights equal, weights within 1e-3).
pub fn build_bilinear(h: usize, w: usize, k: usize, s: usize) -> Result<Vec<u32>> {
    let g = geom(h, w, k, s)?;
    let (hf, wf) = (h as f64, w as f64);
    let lons = column_lons(&g);
    let period = (w as u32) << SPHERE_Q;
    let mut rows = Vec::with_capacity(g.out_h() * g.taps() * 3);
    let mut exact = Vec::with_capacity(lons.len());
    for rt in row_taps(&g) {
        let gy = to_grid(rt.py, hf);
        let iy = bilinear_coord(gy, h);
        exact.clear();
        exact.extend(lons.iter().map(|&lon_w| to_grid(px_of(&rt, lon_w, wf), wf)));
        let (y0, wy) = if iy.is_finite() && exact.iter().all(|gx| gx.is_finite()) {
            let y0 = iy.floor();
            (y0 as i32, iy - y0)
        } else {
            (-1, 0.0)
        };
        ensure!(
            (0.0..1.0).contains(&wy),
            "bilinear row weight {wy} out of range"
        );
        let base = offset_q(px_of(&rt, lons[0], wf), w);
        // Try the rounded offset, then one unit either side, keeping the best.
        let mut best = (f32::INFINITY, base);
        for cand in [base, (base + period - 1) % period, (base + 1) % period] {
            let mut worst = 0.0f32;
            for (wo, &gx) in exact.iter().enumerate() {
                let want = bilinear_tap_exact(gx, gy, h, w);
                let (x0, wx) = bilinear_column(w, s, cand, wo).context("bilinear column")?;
                let got = bilinear_tap_from(x0, wx, y0, wy, h, w);
                worst = worst.max(bilinear_difference(&want, &got));
            }
            if worst < best.0 {
                best = (worst, cand);
            }
            if worst < 1e-3 {
                break;
            }
        }
        ensure!(
            best.0 < 1e-3,
            "bilinear table {h}x{w} k{k} s{s}: weight difference {} at a (row, tap)",
            best.0
        );
        rows.extend_from_slice(&[y0 as u32, wy.to_bits(), best.1]);
    }
    BilinearTable::new(g, &rows)
        .map_err(|e| anyhow::anyhow!("bilinear table {h}x{w} k{k} s{s} rejected: {e}"))?;
    Ok(rows)
}

/// A bilinear sample from decoded row and column parts (as the core decodes it).
fn bilinear_tap_from(x0: i32, wx: f32, y0: i32, wy: f32, h: usize, w: usize) -> BilinearTap {
    let mut tap = BilinearTap::default();
    for n in 0..4 {
        let (dy, dx) = ((n >> 1) as i64, (n & 1) as i64);
        let (x, y) = (i64::from(x0) + dx, i64::from(y0) + dy);
        if (0..w as i64).contains(&x) && (0..h as i64).contains(&y) {
            tap.idx[n] = (y * w as i64 + x) as u32;
            let fx = if dx == 1 { wx } else { 1.0 - wx };
            let fy = if dy == 1 { wy } else { 1.0 - wy };
            tap.weight[n] = fx * fy;
        } else {
            tap.idx[n] = OUTSIDE;
        }
    }
    tap
}

/// Decodes a whole bilinear table with [`BilinearTable`], in the order of
/// [`reference_grid`].
pub fn decode_bilinear(
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    rows: &[u32],
) -> Result<Vec<BilinearTap>> {
    let g = geom(h, w, k, s)?;
    let table =
        BilinearTable::new(g, rows).map_err(|e| anyhow::anyhow!("bilinear table rejected: {e}"))?;
    let (taps, out_w) = (g.taps(), g.out_w());
    let mut out = Vec::with_capacity(g.out_h() * taps * out_w);
    let mut row = vec![BilinearTap::default(); taps * out_w];
    for ho in 0..g.out_h() {
        table
            .fill_row(ho, &mut row)
            .map_err(|e| anyhow::anyhow!("fill_row {ho}: {e}"))?;
        out.extend_from_slice(&row);
    }
    Ok(out)
}

/// Decodes a whole nearest table with [`NearestTable`]: flat indices or
/// [`OUTSIDE`], in the order of [`reference_grid`].
pub fn decode_nearest(
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    tables: &NearestTables,
) -> Result<Vec<u32>> {
    let g = geom(h, w, k, s)?;
    let table = NearestTable::new(g, &tables.rows, &tables.exceptions)
        .map_err(|e| anyhow::anyhow!("nearest table rejected: {e}"))?;
    let (taps, out_w) = (g.taps(), g.out_w());
    let mut out = Vec::with_capacity(g.out_h() * taps * out_w);
    let mut row = vec![0u32; taps * out_w];
    for ho in 0..g.out_h() {
        table
            .fill_row(ho, &mut row)
            .map_err(|e| anyhow::anyhow!("fill_row {ho}: {e}"))?;
        out.extend_from_slice(&row);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn py_mod_semantics() {
        assert_eq!(py_mod(-1e-17, 16.0), 16.0);
        assert_eq!(py_mod(-0.5, 16.0), 15.5);
        assert_eq!(py_mod(17.0, 16.0), 1.0);
        assert_eq!(py_mod(-16.0, 16.0).to_bits(), 0.0f64.to_bits());
        assert_eq!(py_mod(3.0, 16.0), 3.0);
    }
}
