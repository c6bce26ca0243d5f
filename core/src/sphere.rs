//! Spherical sampling: decoding the per-row tables written by weights-tool.
//!
//! The reference spherical layers (see `reference-model.md` 2.2 and 2.3) sample
//! their input at a fixed grid computed in float64 from the layer geometry
//! ([`SphereGeom`]: input `h x w`, kernel `k x k`, stride `s`). Output row `ho`
//! (input row `h = ho * s`) and tap `t = i * k + j` (kernel row `i`, column `j`)
//! determine the latitude, hence the input row, completely; the longitude is a
//! per-(row, tap) offset plus the output column's own longitude. The tables below
//! therefore store one record per (output row, tap), in `ho`-major order
//! (record `ho * taps + t`), and the column is predicted per output column `wo`
//! from a fixed-point offset with [`SPHERE_Q`] fractional bits.
//!
//! # Common column prediction
//!
//! `off_q` is the exact fractional column position `px` of the (row, tap) at
//! output column 0, in `[0, w)`, as `round(px * 2^Q) mod (w << Q)`. For output
//! column `wo` the runtime position is, in integers,
//!
//! ```text
//! p = ((wo * s) << Q) + off_q   mod (w << Q)        (0 <= p < w << Q)
//! ```
//!
//! # Nearest table (spherical convolution, `grid_sample` nearest, `align_corners=True`)
//!
//! * `rows: &[u32]`, 2 words per (row, tap): `[iy, off_q]`; `iy < h` is the input
//!   row or [`OUTSIDE`] (`u32::MAX`) when the whole (row, tap) reads zero (then
//!   `off_q` must still be `< w << Q` and is ignored).
//! * The predicted input column is `ix = round_half_even(p * (w - 1) / (w << Q))`,
//!   computed exactly in integers (see [`nearest_column`]); it is always `< w`.
//! * `exceptions: &[u16]`, 4 halfwords per record `[ho, t, wo, ix]`, sorted
//!   strictly ascending by `(ho, t, wo)`: every sample where the prediction differs
//!   from the reference; `ix = 0xFFFF` ([`EXCEPTION_OUTSIDE`]) means the sample
//!   reads zero. An exception on a (row, tap) whose `iy` is [`OUTSIDE`] is invalid.
//!
//! [`NearestTable::fill_row`] yields flat pixel indices `iy * w + ix` (HWC
//! layout: pixel `p`'s channels start at `p * C`) or [`OUTSIDE`].
//!
//! # Bilinear table (spherical max-pool, `grid_sample` bilinear, `align_corners=False`)
//!
//! * `rows: &[u32]`, 3 words per (row, tap): `[y0 as i32 as u32, wy.to_bits(), off_q]`
//!   with `y0 = floor(iy)` in `-1 ..= h - 1` and `wy = iy - y0` in `[0, 1)`, exactly
//!   as the reference computes them in float32 (a (row, tap) that reads zero
//!   everywhere, e.g. from a NaN coordinate, is written as `y0 = -1, wy = 0`).
//! * Column: `xq = p - 2^(Q-1)` (that is `px - 0.5`), `x0 = xq >> Q` (floor, may be
//!   -1), `wx = (xq mod 2^Q) / 2^Q` (see [`bilinear_column`]).
//!   This differs from the reference's float32 `((gx + 1) * w - 1) / 2` by about
//!   1e-5 px (weight differences up to ~1.5e-5). Where the rounded `off_q` would put
//!   the one column that lies within 2^-17 px of the wrap seam on the other side
//!   than the reference (`px` rounding to exactly `w`), weights-tool moves `off_q` by
//!   one unit.
//! * Neighbours `(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)` with
//!   weights `(1-wx)(1-wy), wx(1-wy), (1-wx)wy, wx wy`; a neighbour outside the map
//!   has index [`OUTSIDE`] and weight 0 (no longitude wrap in this step).
//!
//! Decoding is stateless (a row's exceptions are found by binary search), does not
//! allocate, and every inconsistency is reported as [`Error::BadTable`].

use crate::error::{Error, Result};

/// Fractional bits of the fixed-point column offsets `off_q`.
pub const SPHERE_Q: u32 = 16;

pub use crate::kernels::taps::{BilinearTap, OUTSIDE};

/// The `ix` value of a nearest-table exception record meaning "reads zero".
pub const EXCEPTION_OUTSIDE: u16 = 0xFFFF;

/// Words per (row, tap) record of a nearest table.
pub const NEAREST_ROW_WORDS: usize = 2;

/// Words per (row, tap) record of a bilinear table.
pub const BILINEAR_ROW_WORDS: usize = 3;

/// Halfwords per exception record of a nearest table.
pub const EXCEPTION_WORDS: usize = 4;

/// Largest accepted kernel size (so that a tap index fits an exception's `u16`).
pub const MAX_KERNEL: usize = 255;

/// Geometry of one spherical layer: input `h x w`, kernel `k x k`, stride.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SphereGeom {
    /// Input height (rows).
    pub h: usize,
    /// Input width (columns).
    pub w: usize,
    /// Kernel size (odd).
    pub k: usize,
    /// Stride in both directions.
    pub stride: usize,
}

impl SphereGeom {
    /// Output height `ceil(h / stride)` (0 for a zero stride).
    pub fn out_h(&self) -> usize {
        if self.stride == 0 {
            0
        } else {
            self.h.div_ceil(self.stride)
        }
    }

    /// Output width `ceil(w / stride)` (0 for a zero stride).
    pub fn out_w(&self) -> usize {
        if self.stride == 0 {
            0
        } else {
            self.w.div_ceil(self.stride)
        }
    }

    /// Taps per output position, `k * k` (saturating).
    pub fn taps(&self) -> usize {
        self.k.saturating_mul(self.k)
    }

    /// Checks `h, w, k, stride >= 1`, `k` odd and at most [`MAX_KERNEL`],
    /// `h < 32768` and `w < 32768`.
    pub fn validate(&self) -> Result<()> {
        let ok = self.h >= 1
            && self.w >= 1
            && self.k >= 1
            && self.stride >= 1
            && self.k % 2 == 1
            && self.k <= MAX_KERNEL
            && self.h < 32768
            && self.w < 32768;
        if ok {
            Ok(())
        } else {
            Err(Error::BadTable)
        }
    }

    /// `w << Q`, the fixed-point period of a column position.
    fn period_q(&self) -> u64 {
        (self.w as u64) << SPHERE_Q
    }

    /// Number of (row, tap) records, checked.
    fn records(&self) -> Result<usize> {
        self.out_h().checked_mul(self.taps()).ok_or(Error::BadTable)
    }
}

/// Fixed-point column position `p` of output column `wo` (see the module docs),
/// or `None` unless `0 < w < 32768` and `off_q < w << Q`.
fn column_position(w: usize, stride: usize, off_q: u32, wo: usize) -> Option<u64> {
    if w == 0 || w >= 32768 {
        return None;
    }
    let period = (w as u64) << SPHERE_Q;
    if u64::from(off_q) >= period {
        return None;
    }
    let wm = w as u64;
    let base = (((wo as u64) % wm) * ((stride as u64) % wm) % wm) << SPHERE_Q;
    Some((base + u64::from(off_q)) % period)
}

/// Whether the power-of-two walk of [`NearestTable::fill_row`] never meets
/// a tie: the remainder bits of its accumulator are `low` at the first
/// column and grow by `step` per column (both below the period `2^shift`;
/// the wrap between runs subtracts a multiple of `2^shift`, so they are
/// `low + wo step` modulo `2^shift`). They can only reach 0 if `low` is a
/// multiple of `2^v`, `v` the trailing zeros of `step` (`2^v` divides `wo
/// step` and `2^shift`); and with `step == 0` only if `low` is 0.
#[cfg(any(target_arch = "arm", test))]
#[inline(always)]
fn ties_impossible(low: u32, step: u32) -> bool {
    match step {
        0 => low != 0,
        s => low & ((1u32 << s.trailing_zeros()) - 1) != 0,
    }
}

/// The columns of one run of the power-of-two walk without the tie test
/// (no tie met, [`ties_impossible`]): `out[wo]` is `row_base` plus the
/// accumulator `acc + wo d` shifted right by `shift`, wrapping; returns
/// the accumulator after the run. The shifts of widths 16 to 128 as
/// constants, so the column is one add with a shifted operand (Thumb-2
/// has no register-shifted operand).
#[cfg(any(target_arch = "arm", test))]
#[inline(always)]
fn walk_without_ties(out: &mut [u32], row_base: u32, acc: u32, d: u32, shift: u32) -> u32 {
    /// The loop for a shift of `S`.
    #[inline(always)]
    fn run<const S: u32>(out: &mut [u32], row_base: u32, mut acc: u32, d: u32) -> u32 {
        for o in out.iter_mut() {
            *o = row_base.wrapping_add(acc >> S);
            acc = acc.wrapping_add(d);
        }
        acc
    }
    match shift {
        20 => run::<20>(out, row_base, acc, d),
        21 => run::<21>(out, row_base, acc, d),
        22 => run::<22>(out, row_base, acc, d),
        23 => run::<23>(out, row_base, acc, d),
        _ => {
            let mut acc = acc;
            for o in out.iter_mut() {
                *o = row_base.wrapping_add(acc.wrapping_shr(shift));
                acc = acc.wrapping_add(d);
            }
            acc
        }
    }
}

/// `round_half_even(num / den)` for `den > 0`, exactly.
fn div_round_half_even(num: u64, den: u64) -> Option<u64> {
    let q = num.checked_div(den)?;
    let r = num.checked_rem(den)?;
    Some(q + round_up(q, r, den))
}

/// 1 when `q + r / den` (with `0 <= r < den`) rounds half-to-even up to `q + 1`.
#[inline]
fn round_up(q: u64, r: u64, den: u64) -> u64 {
    let twice = r << 1;
    u64::from(twice > den || (twice == den && q & 1 == 1))
}

/// The predicted nearest-table column of output column `wo` for a (row, tap)
/// with offset `off_q`: `round_half_even(p * (w - 1) / (w << Q))`. `None` unless
/// `0 < w < 32768` and `off_q < w << Q`. This is the function [`NearestTable::fill_row`]
/// evaluates (incrementally); weights-tool uses it to find the exceptions.
pub fn nearest_column(w: usize, stride: usize, off_q: u32, wo: usize) -> Option<u32> {
    let p = column_position(w, stride, off_q, wo)?;
    let m = (w as u64).checked_sub(1)?;
    let ix = div_round_half_even(p.checked_mul(m)?, (w as u64) << SPHERE_Q)?;
    u32::try_from(ix).ok()
}

/// The bilinear-table column of output column `wo` for a (row, tap) with offset
/// `off_q`: `(x0, wx)` with `x0 = floor(px - 0.5)` (in `-1 ..= w - 1`) and
/// `wx = px - 0.5 - x0`. `None` unless `0 < w < 32768` and `off_q < w << Q`.
pub fn bilinear_column(w: usize, stride: usize, off_q: u32, wo: usize) -> Option<(i32, f32)> {
    let p = column_position(w, stride, off_q, wo)?;
    Some(split_x(p))
}

/// `(x0, wx)` from a fixed-point position `p < 2^31`.
#[inline]
fn split_x(p: u64) -> (i32, f32) {
    let xq = p as i64 - (1i64 << (SPHERE_Q - 1));
    let x0 = (xq >> SPHERE_Q) as i32;
    let frac = (xq & ((1i64 << SPHERE_Q) - 1)) as f32;
    (x0, frac * (1.0 / (1u32 << SPHERE_Q) as f32))
}

/// Walks the fixed-point column positions of one (row, tap) across output
/// columns without divisions.
struct ColumnWalk {
    /// Current position `p`.
    p: u64,
    /// Period `w << Q`.
    period: u64,
    /// Step `((s mod w) << Q)`.
    step: u64,
}

impl ColumnWalk {
    fn new(geom: &SphereGeom, off_q: u32) -> Self {
        let w = geom.w.max(1) as u64;
        ColumnWalk {
            p: u64::from(off_q),
            period: w << SPHERE_Q,
            step: ((geom.stride as u64) % w) << SPHERE_Q,
        }
    }

    #[inline]
    fn advance(&mut self) {
        self.p += self.step;
        if self.p >= self.period {
            self.p -= self.period;
        }
    }
}

/// `(p (w - 1) / (w << Q), p (w - 1) % (w << Q))`, the start of a
/// nearest-table column walk, for `p < w << Q` and `0 < w < 32768`
/// (`None` otherwise), in 32-bit arithmetic (a 64-bit division is a
/// library call on 32-bit cores): with `p = pi 2^Q + pf` and `pi (w - 1) =
/// qa w + ra`, `p (w - 1) = qa (w << Q) + (ra 2^Q + pf (w - 1))`, whose
/// last term is below `2^(Q+1) w <= 2^32`.
fn walk_start(p: u64, w: usize) -> Option<(u64, u64)> {
    let w = u32::try_from(w).ok().filter(|&w| w > 0 && w < 32768)?;
    let p = u32::try_from(p).ok()?;
    let period = w << SPHERE_Q;
    if p >= period {
        return None;
    }
    let m = w - 1;
    let (pi, pf) = (p >> SPHERE_Q, p & ((1 << SPHERE_Q) - 1));
    let a = pi * m;
    let (qa, ra) = (a.checked_div(w)?, a.checked_rem(w)?);
    let b = (ra << SPHERE_Q) + pf * m;
    let (qb, rb) = (b.checked_div(period)?, b.checked_rem(period)?);
    Some((u64::from(qa + qb), u64::from(rb)))
}

/// Number of exception records `e` with `key(e) < bound`, for records sorted by
/// `key`; `exceptions.len()` must be a multiple of 4.
fn lower_bound(exceptions: &[u16], bound: (u16, u16, u16)) -> usize {
    let key = |e: usize| -> (u16, u16, u16) {
        let b = e * EXCEPTION_WORDS;
        (
            exceptions.get(b).copied().unwrap_or(u16::MAX),
            exceptions.get(b + 1).copied().unwrap_or(u16::MAX),
            exceptions.get(b + 2).copied().unwrap_or(u16::MAX),
        )
    };
    let (mut lo, mut hi) = (0usize, exceptions.len() / EXCEPTION_WORDS);
    while lo < hi {
        let mid = lo + (hi - lo) / 2;
        if key(mid) < bound {
            lo = mid + 1;
        } else {
            hi = mid;
        }
    }
    lo
}

/// Nearest-neighbour sampling table of one spherical convolution (module docs).
#[derive(Clone, Copy, Debug)]
pub struct NearestTable<'a> {
    geom: SphereGeom,
    rows: &'a [u32],
    exceptions: &'a [u16],
}

impl<'a> NearestTable<'a> {
    /// Validates lengths (`rows.len() == out_h * taps * 2`,
    /// `exceptions.len() % 4 == 0`), ranges (`iy < h` or [`OUTSIDE`],
    /// `off_q < w << Q`; exception fields in range, `ix < w` or
    /// [`EXCEPTION_OUTSIDE`]), strict `(ho, t, wo)` order of the exceptions and that
    /// no exception sits on an [`OUTSIDE`] row.
    pub fn new(geom: SphereGeom, rows: &'a [u32], exceptions: &'a [u16]) -> Result<Self> {
        geom.validate()?;
        let records = geom.records()?;
        if rows.len()
            != records
                .checked_mul(NEAREST_ROW_WORDS)
                .ok_or(Error::BadTable)?
            || !exceptions.len().is_multiple_of(EXCEPTION_WORDS)
        {
            return Err(Error::BadTable);
        }
        let period = geom.period_q();
        for rec in rows.chunks_exact(NEAREST_ROW_WORDS) {
            let (iy, off_q) = (rec[0], rec[1]);
            if (iy != OUTSIDE && iy as usize >= geom.h) || u64::from(off_q) >= period {
                return Err(Error::BadTable);
            }
        }
        let (out_h, out_w, taps) = (geom.out_h(), geom.out_w(), geom.taps());
        let mut prev: Option<(u16, u16, u16)> = None;
        for e in exceptions.chunks_exact(EXCEPTION_WORDS) {
            let (ho, t, wo, ix) = (e[0], e[1], e[2], e[3]);
            let key = (ho, t, wo);
            if prev.is_some_and(|p| p >= key)
                || ho as usize >= out_h
                || t as usize >= taps
                || wo as usize >= out_w
                || (ix != EXCEPTION_OUTSIDE && ix as usize >= geom.w)
            {
                return Err(Error::BadTable);
            }
            let rec = (ho as usize * taps + t as usize) * NEAREST_ROW_WORDS;
            if rows.get(rec).copied().ok_or(Error::BadTable)? == OUTSIDE {
                return Err(Error::BadTable);
            }
            prev = Some(key);
        }
        Ok(NearestTable {
            geom,
            rows,
            exceptions,
        })
    }

    /// The layer geometry.
    pub fn geom(&self) -> SphereGeom {
        self.geom
    }

    /// The number of exception records.
    pub fn exception_count(&self) -> usize {
        self.exceptions.len() / EXCEPTION_WORDS
    }

    /// Fills `out[t * out_w + wo]` with the flat input pixel index `iy * w + ix`
    /// (HWC layout: pixel `p`'s channels start at `p * C`) or [`OUTSIDE`], for
    /// every tap `t` and output column `wo` of output row `ho`. `out.len()` must
    /// be `taps * out_w`; otherwise, or for `ho >= out_h`, [`Error::BadTable`].
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub fn fill_row(&self, ho: usize, out: &mut [u32]) -> Result<()> {
        let g = &self.geom;
        let (out_w, taps) = (g.out_w(), g.taps());
        if ho >= g.out_h() || out.len() != taps.checked_mul(out_w).ok_or(Error::BadTable)? {
            return Err(Error::BadTable);
        }
        let w = g.w as u64;
        let m = w - 1;
        let period = g.period_q();
        // Quotient and remainder of (step * m) / period, to walk p * m / period.
        let step_q = (g.stride as u64).checked_rem(w).ok_or(Error::BadTable)? << SPHERE_Q;
        let prod = step_q * m;
        let (dq, dr) = (
            prod.checked_div(period).ok_or(Error::BadTable)?,
            prod.checked_rem(period).ok_or(Error::BadTable)?,
        );
        // A power-of-two period up to 2^24 (`w` a power of two up to 256):
        // `q 2^shift + r` fits a word wherever the columns are written (`q <=
        // m < 2^(32 - shift)` there), so the walk is one add per column.
        let shift =
            (period.is_power_of_two() && period <= 1 << 24).then(|| period.trailing_zeros());
        let base = ho * taps;
        for (t, dst) in out.chunks_exact_mut(out_w.max(1)).enumerate().take(taps) {
            let rec = (base + t) * NEAREST_ROW_WORDS;
            let iy = self.rows.get(rec).copied().ok_or(Error::BadTable)?;
            let off_q = self.rows.get(rec + 1).copied().ok_or(Error::BadTable)?;
            if iy == OUTSIDE {
                dst.fill(OUTSIDE);
                continue;
            }
            let row_base = iy.wrapping_mul(g.w as u32);
            let walk = ColumnWalk::new(g, off_q);
            let (q, r) = walk_start(walk.p, g.w).ok_or(Error::BadTable)?;
            // The walk in 32 bits (64-bit adds and
            // compares double the cost on 32-bit cores): a valid geometry
            // has `w < 32768` and `off_q < period`, so `period < 2^31` and
            // `p`, `r` stay below `2 * period < 2^32`; `q` only feeds `ix` (taken modulo 2^32)
            // and its lowest bit, so wrapping it is exact.
            let (Ok(period), Ok(p), Ok(step), Ok(r), Ok(dr)) = (
                u32::try_from(period),
                u32::try_from(walk.p),
                u32::try_from(walk.step),
                u32::try_from(r),
                u32::try_from(dr),
            ) else {
                return Err(Error::BadTable);
            };
            if period > 1 << 31 || p >= period {
                return Err(Error::BadTable);
            }
            let (dq, m) = (dq as u32, m as u32);
            // Biased by half a period (`period` is even): `q`, `r` become
            // the quotient and remainder of `p * m + period / 2`, whose
            // quotient is the rounded one, ties up; a tie (`r == 0` now)
            // rounds to even instead, one less when `q` is odd.
            let half = period >> 1;
            let (mut q, mut r) = if r >= half {
                ((q as u32).wrapping_add(1), r - half)
            } else {
                (q as u32, r + half)
            };
            // The columns in runs that do not wrap around the period (one
            // wrap at most for a valid geometry): inside a run `p` needs no
            // tracking; between runs `p * m` drops by `period * m`.
            let mut p = p;
            let mut rest = dst;
            if let Some(shift) = shift {
                // `acc = q 2^shift + r` modulo 2^32: adding `dq 2^shift + dr`
                // carries `r + dr >= period` into `q`, and `q` is exact
                // whenever it is at most `m`, as it is where a column is
                // written (`p < period`).
                let mask = (1u32 << shift) - 1;
                let d = (dq << shift).wrapping_add(dr);
                let mut acc = (q << shift).wrapping_add(r);
                // On Cortex-M (and in host tests), a row whose walk meets
                // no tie takes a loop without the tie test
                // (`ties_impossible`).
                #[cfg(any(target_arch = "arm", test))]
                let no_ties = ties_impossible(acc & mask, d & mask);
                while !rest.is_empty() {
                    let run = (period - 1 - p)
                        .checked_div(step)
                        .map_or(rest.len(), |d| (d as usize).saturating_add(1))
                        .min(rest.len());
                    let (now, later) = rest.split_at_mut(run);
                    #[cfg(any(target_arch = "arm", test))]
                    let now = if no_ties {
                        acc = walk_without_ties(now, row_base, acc, d, shift);
                        &mut []
                    } else {
                        now
                    };
                    for o in now.iter_mut() {
                        let q = acc >> shift;
                        let tie = u32::from(acc & mask == 0) & q;
                        *o = row_base.wrapping_add(q.wrapping_sub(tie & 1));
                        acc = acc.wrapping_add(d);
                    }
                    p = p
                        .wrapping_add((run as u32).wrapping_mul(step))
                        .wrapping_sub(period);
                    acc = acc.wrapping_sub(m << shift);
                    rest = later;
                }
                continue;
            }
            while !rest.is_empty() {
                // Columns before `p` reaches `period`: `p + (run - 1) *
                // step < period`.
                let run = (period - 1 - p)
                    .checked_div(step)
                    .map_or(rest.len(), |d| (d as usize).saturating_add(1))
                    .min(rest.len());
                let (now, later) = rest.split_at_mut(run);
                for o in now.iter_mut() {
                    let tie = u32::from(r == 0) & q;
                    *o = row_base.wrapping_add(q.wrapping_sub(tie & 1));
                    q = q.wrapping_add(dq);
                    r += dr;
                    if r >= period {
                        r -= period;
                        q = q.wrapping_add(1);
                    }
                }
                // `p + run * step < period + step <= 2 period`; it is at
                // least `period` when `later` is not empty.
                p = p
                    .wrapping_add((run as u32).wrapping_mul(step))
                    .wrapping_sub(period);
                q = q.wrapping_sub(m);
                rest = later;
            }
        }
        // Exceptions of this row.
        let Ok(ho16) = u16::try_from(ho) else {
            return Ok(());
        };
        let lo = lower_bound(self.exceptions, (ho16, 0, 0));
        let hi = match ho16.checked_add(1) {
            Some(next) => lower_bound(self.exceptions, (next, 0, 0)),
            None => self.exception_count(),
        };
        for e in lo..hi {
            let b = e * EXCEPTION_WORDS;
            let rec = self
                .exceptions
                .get(b..b + EXCEPTION_WORDS)
                .ok_or(Error::BadTable)?;
            let (t, wo, ix) = (rec[1] as usize, rec[2] as usize, rec[3]);
            let iy = self
                .rows
                .get((base + t) * NEAREST_ROW_WORDS)
                .copied()
                .ok_or(Error::BadTable)?;
            let slot = out.get_mut(t * out_w + wo).ok_or(Error::BadTable)?;
            *slot = if ix == EXCEPTION_OUTSIDE || iy == OUTSIDE {
                OUTSIDE
            } else {
                iy.wrapping_mul(g.w as u32).wrapping_add(u32::from(ix))
            };
        }
        Ok(())
    }
}

/// Bilinear sampling table of one spherical max-pool (module docs).
#[derive(Clone, Copy, Debug)]
pub struct BilinearTable<'a> {
    geom: SphereGeom,
    rows: &'a [u32],
}

impl<'a> BilinearTable<'a> {
    /// Validates the geometry, `rows.len() == out_h * taps * 3`, `y0` in
    /// `-1 ..= h - 1`, `wy` finite in `[0, 1)` and `off_q < w << Q`.
    pub fn new(geom: SphereGeom, rows: &'a [u32]) -> Result<Self> {
        geom.validate()?;
        let records = geom.records()?;
        if rows.len()
            != records
                .checked_mul(BILINEAR_ROW_WORDS)
                .ok_or(Error::BadTable)?
        {
            return Err(Error::BadTable);
        }
        let period = geom.period_q();
        for rec in rows.chunks_exact(BILINEAR_ROW_WORDS) {
            let y0 = rec[0] as i32;
            let wy = f32::from_bits(rec[1]);
            let ok = y0 >= -1
                && (y0 as i64) < geom.h as i64
                && wy.is_finite()
                && (0.0..1.0).contains(&wy)
                && u64::from(rec[2]) < period;
            if !ok {
                return Err(Error::BadTable);
            }
        }
        Ok(BilinearTable { geom, rows })
    }

    /// The layer geometry.
    pub fn geom(&self) -> SphereGeom {
        self.geom
    }

    /// Fills `out[t * out_w + wo]` for every tap `t` and output column `wo` of
    /// output row `ho`. `out.len()` must be `taps * out_w`; otherwise, or for
    /// `ho >= out_h`, [`Error::BadTable`].
    #[cfg_attr(target_arch = "x86_64", inline(always))]
    pub fn fill_row(&self, ho: usize, out: &mut [BilinearTap]) -> Result<()> {
        let g = &self.geom;
        let (out_w, taps) = (g.out_w(), g.taps());
        if ho >= g.out_h() || out.len() != taps.checked_mul(out_w).ok_or(Error::BadTable)? {
            return Err(Error::BadTable);
        }
        let (h, w) = (g.h as i64, g.w as i64);
        for (t, dst) in out.chunks_exact_mut(out_w.max(1)).enumerate().take(taps) {
            let rec = (ho * taps + t) * BILINEAR_ROW_WORDS;
            let r = self
                .rows
                .get(rec..rec + BILINEAR_ROW_WORDS)
                .ok_or(Error::BadTable)?;
            let y0 = i64::from(r[0] as i32);
            let wy = f32::from_bits(r[1]);
            let rows_in = [(0..h).contains(&y0), (0..h).contains(&(y0 + 1))];
            let row_base = [y0 * w, (y0 + 1) * w];
            let wys = [1.0 - wy, wy];
            let mut walk = ColumnWalk::new(g, r[2]);
            for (wo, o) in dst.iter_mut().enumerate() {
                if wo > 0 {
                    walk.advance();
                }
                let (x0, wx) = split_x(walk.p);
                let x0 = i64::from(x0);
                let wxs = [1.0 - wx, wx];
                let cols_in = [(0..w).contains(&x0), (0..w).contains(&(x0 + 1))];
                let mut tap = BilinearTap::default();
                for n in 0..4 {
                    let (dy, dx) = (n >> 1, n & 1);
                    if rows_in[dy] && cols_in[dx] {
                        tap.idx[n] = (row_base[dy] + x0 + dx as i64) as u32;
                        tap.weight[n] = wxs[dx] * wys[dy];
                    } else {
                        tap.idx[n] = OUTSIDE;
                    }
                }
                *o = tap;
            }
        }
        Ok(())
    }

    /// The (row, tap) record of output row `ho` and tap `t` decoded for a
    /// walk over the output columns ([`BilinearSpan`]); [`Error::BadTable`]
    /// for `ho >= out_h` or `t >= taps`. The values [`Self::fill_row`]
    /// writes for column `wo` follow from it: see [`BilinearSpan`].
    #[inline]
    pub fn span(&self, ho: usize, t: usize) -> Result<BilinearSpan> {
        let g = &self.geom;
        let taps = g.taps();
        if ho >= g.out_h() || t >= taps {
            return Err(Error::BadTable);
        }
        let rec = (ho * taps + t) * BILINEAR_ROW_WORDS;
        let r = self
            .rows
            .get(rec..rec + BILINEAR_ROW_WORDS)
            .ok_or(Error::BadTable)?;
        let off_q = r[2];
        let (x0, wx) = split_x(u64::from(off_q));
        let col = off_q >> SPHERE_Q;
        Ok(BilinearSpan {
            y0: r[0] as i32,
            wy: f32::from_bits(r[1]),
            wx,
            col,
            lag: col.wrapping_sub(x0 as u32),
        })
    }
}

/// One (row, tap) of a [`BilinearTable`] for a walk over the output
/// columns. The column step `(s mod w) << Q` is a whole number of columns,
/// so the fraction of `p`, hence `wx`, is the same in every output column,
/// and `x0` moves by whole columns: in output column `wo`, with `P = (col +
/// wo (s mod w)) mod w`, `x0 = P - lag`; the neighbours and weights are
/// those of the module docs for this `x0`, `y0`, `wx` and `wy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BilinearSpan {
    /// `y0 = floor(iy)`, in `-1 ..= h - 1`.
    pub y0: i32,
    /// `wy = iy - y0`, in `[0, 1)`.
    pub wy: f32,
    /// `wx`, in `[0, 1)`, the same in every output column.
    pub wx: f32,
    /// `floor(p / 2^Q)` in output column 0, below `w`.
    pub col: u32,
    /// 1 when `x0 = floor(p / 2^Q) - 1` (the fraction of `p` is below
    /// one half), else 0.
    pub lag: u32,
}

#[cfg(test)]
mod tests;
