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
mod tests {
    use super::*;

    fn geom(h: usize, w: usize, k: usize, stride: usize) -> SphereGeom {
        SphereGeom { h, w, k, stride }
    }

    /// Reference-style nearest column for a (row, tap) whose exact position at
    /// column 0 is an integer `c0` (so off_q is exact): round(px * (w-1)/w).
    fn direct(w: usize, s: usize, off_q: u32, wo: usize) -> u32 {
        nearest_column(w, s, off_q, wo).unwrap()
    }

    #[test]
    fn geometry() {
        let g = geom(8, 16, 1, 2);
        assert_eq!((g.out_h(), g.out_w(), g.taps()), (4, 8, 1));
        assert!(g.validate().is_ok());
        assert_eq!(geom(17, 40, 3, 2).out_h(), 9);
        for bad in [
            geom(0, 16, 1, 1),
            geom(8, 0, 1, 1),
            geom(8, 16, 0, 1),
            geom(8, 16, 2, 1),
            geom(8, 16, 1, 0),
            geom(8, 32768, 1, 1),
            geom(32768, 16, 1, 1),
            geom(8, 16, 257, 1),
            geom(usize::MAX, usize::MAX, usize::MAX, usize::MAX),
        ] {
            assert_eq!(bad.validate(), Err(Error::BadTable), "{bad:?}");
            assert!(NearestTable::new(bad, &[], &[]).is_err());
            assert!(BilinearTable::new(bad, &[]).is_err());
        }
        assert_eq!(geom(8, 16, 1, 0).out_h(), 0);
    }

    /// The documented quirk: an 8x16 input, k = 1, s = 2 reads columns
    /// 0,2,4,6,8,9,11,13 and rows round(h (H-1)/H).
    #[test]
    fn downsample_quirk_8x16() {
        let g = geom(8, 16, 1, 2);
        // Exact positions of the 1x1 tap: px = w, py = h, so off_q = 0.
        let rows: [u32; 8] = core::array::from_fn(|i| {
            if i % 2 == 0 {
                // iy = round_half_even(h * 7 / 8) for h = 0, 2, 4, 6.
                let h = (i / 2 * 2) as u64;
                div_round_half_even(h * 7, 8).unwrap() as u32
            } else {
                0
            }
        });
        assert_eq!([rows[0], rows[2], rows[4], rows[6]], [0, 2, 4, 5]);
        let t = NearestTable::new(g, &rows, &[]).unwrap();
        let mut out = [0u32; 8];
        t.fill_row(0, &mut out).unwrap();
        assert_eq!(out, [0, 2, 4, 6, 8, 9, 11, 13]);
        t.fill_row(3, &mut out).unwrap();
        assert_eq!(out, [80, 82, 84, 86, 88, 89, 91, 93]);
        for (wo, &o) in out.iter().enumerate() {
            assert_eq!(direct(16, 2, 0, wo), o - 80);
        }
    }

    #[test]
    fn hand_checked_tiny_case() {
        // 2 x 4 input, k = 1, s = 1: 2 output rows x 4 columns.
        let g = geom(2, 4, 1, 1);
        // Row 0: iy 1, offset 1.5 columns -> p = 1.5, 2.5, 3.5, 0.5 columns;
        // ix = rhe(p * 3 / 4) = rhe(1.125, 1.875, 2.625, 0.375) = 1, 2, 3, 0.
        // Row 1: iy 0, offset 2/3 column rounded to Q16 (just above 2/3).
        let half = 1u32 << (SPHERE_Q - 1);
        let off1 = (2u32 << SPHERE_Q) / 3 + 1; // round(2/3 * 2^16) = 43691
        assert_eq!(off1, 43691);
        let rows = [1, 3 * half, 0, off1];
        let exc = [1u16, 0, 2, 1, 1, 0, 3, EXCEPTION_OUTSIDE];
        let t = NearestTable::new(g, &rows, &exc).unwrap();
        let mut out = [0u32; 4];
        t.fill_row(0, &mut out).unwrap();
        assert_eq!(out, [5, 6, 7, 4]);
        t.fill_row(1, &mut out).unwrap();
        // p = 0.667, 1.667, 2.667, 3.667 -> p * 3/4 = 0.500004, 1.25, 2.0, 2.75
        // -> 1, 1, 2, 3; the exceptions set wo 2 -> column 1 and wo 3 -> outside.
        assert_eq!(out, [1, 1, 1, OUTSIDE]);
        // Without exceptions.
        let t = NearestTable::new(g, &rows, &[]).unwrap();
        t.fill_row(1, &mut out).unwrap();
        assert_eq!(out, [1, 1, 2, 3]);
        assert_eq!(div_round_half_even(5, 10), Some(0));
        assert_eq!(div_round_half_even(15, 10), Some(2));
        assert_eq!(div_round_half_even(25, 10), Some(2));
        assert_eq!(div_round_half_even(26, 10), Some(3));
        assert_eq!(div_round_half_even(1, 0), None);
        // Tie in the table: w = 3, offset 0.75 col: p*2/3 = 0.5 -> 0.
        let g3 = geom(1, 3, 1, 1);
        let rows3 = [0, 3 * (1 << (SPHERE_Q - 2))];
        let t3 = NearestTable::new(g3, &rows3, &[]).unwrap();
        let mut o3 = [0u32; 3];
        t3.fill_row(0, &mut o3).unwrap();
        // p = 0.75, 1.75, 2.75 -> * 2/3 = 0.5 (tie -> 0), 1.1667 -> 1, 1.8333 -> 2.
        assert_eq!(o3, [0, 1, 2]);
    }

    #[test]
    fn walk_start_equals_64_bit_division() {
        let mut x = 0x1234_5678u32;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        for i in 0..200_000u32 {
            let w = match i % 4 {
                0 => [1, 2, 32767, 32766][(i / 4 % 4) as usize],
                _ => 1 + next() % 32767,
            } as usize;
            let period = (w as u64) << SPHERE_Q;
            let p = match i % 3 {
                0 => period - 1 - u64::from(next() % 3).min(period - 1),
                _ => u64::from(next()) % period,
            };
            let start = p * (w as u64 - 1);
            assert_eq!(
                walk_start(p, w),
                Some((start / period, start % period)),
                "{p} {w}"
            );
        }
        assert_eq!(walk_start(1 << SPHERE_Q, 1), None);
        assert_eq!(walk_start(0, 0), None);
        assert_eq!(walk_start(0, 32768), None);
    }

    /// `ties_impossible` against the remainders it reasons about, walked
    /// one by one over two periods (it is exact there: with `low` a
    /// multiple of `2^v`, `step / 2^v` is odd, so some column meets 0).
    #[test]
    fn ties_impossible_is_exact() {
        for shift in [3u32, 5, 8] {
            let period = 1u32 << shift;
            for low in 0..period {
                for step in 0..period {
                    let meets = (0..2 * period).any(|wo| (low + wo * step) % period == 0);
                    assert_eq!(ties_impossible(low, step), !meets, "{shift} {low} {step}");
                }
            }
        }
        assert!(ties_impossible(1 << 15, 1 << 16));
        assert!(!ties_impossible(1 << 16, 1 << 16));
    }

    #[test]
    fn incremental_matches_direct() {
        const MAX_W: usize = 1024;
        let mut out = [0u32; 9 * MAX_W];
        for &(w, s) in &[
            (16usize, 2usize),
            (40, 2),
            (17, 3),
            (1, 1),
            (5, 7),
            (1024, 1),
            (1000, 2),
            (32767, 40),
            (17, 4),
            (7, 6),
            (2, 1),
            (3, 2),
            // Powers of two up to 256: the one-add walk.
            (4, 3),
            (8, 1),
            (32, 3),
            (64, 1),
            (128, 2),
            (256, 2),
            (256, 255),
            (512, 2),
        ] {
            let g = geom(1, w, 3, s);
            let (taps, out_w) = (g.taps(), g.out_w());
            let period = (w as u32) << SPHERE_Q;
            let offs = [
                0u32,
                1,
                12345,
                period / 2,
                period - 1,
                77777,
                3,
                99,
                period / 3,
            ];
            let mut rows = [0u32; 18];
            for t in 0..taps {
                rows[2 * t + 1] = offs[t] % period;
            }
            let table = NearestTable::new(g, &rows, &[]).unwrap();
            let out = &mut out[..taps * out_w];
            table.fill_row(0, out).unwrap();
            for t in 0..taps {
                for wo in 0..out_w {
                    let got = out[t * out_w + wo];
                    assert_eq!(
                        got,
                        direct(w, s, rows[2 * t + 1], wo),
                        "w {w} s {s} t {t} wo {wo}"
                    );
                    assert!(got < w as u32);
                }
            }
        }
    }

    #[test]
    fn nearest_rejects_bad_tables() {
        let g = geom(4, 8, 3, 2); // out 2 x 4, 9 taps
        let good = [0u32; 2 * 9 * 2];
        assert!(NearestTable::new(g, &good, &[]).is_ok());
        // Lengths.
        assert!(NearestTable::new(g, &good[1..], &[]).is_err());
        assert!(NearestTable::new(g, &[0; 38], &[]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 0, 0]).is_err());
        // Ranges.
        let mut bad = good;
        bad[0] = 4;
        assert!(NearestTable::new(g, &bad, &[]).is_err());
        bad[0] = OUTSIDE;
        assert!(NearestTable::new(g, &bad, &[]).is_ok());
        // Exception on an OUTSIDE row.
        assert!(NearestTable::new(g, &bad, &[0, 0, 0, 1]).is_err());
        let mut bad = good;
        bad[1] = 8 << SPHERE_Q;
        assert!(NearestTable::new(g, &bad, &[]).is_err());
        bad[1] = (8 << SPHERE_Q) - 1;
        assert!(NearestTable::new(g, &bad, &[]).is_ok());
        // Exception ranges and order.
        assert!(NearestTable::new(g, &good, &[1, 8, 3, 7]).is_ok());
        assert!(NearestTable::new(g, &good, &[1, 8, 3, EXCEPTION_OUTSIDE]).is_ok());
        assert!(NearestTable::new(g, &good, &[2, 0, 0, 0]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 9, 0, 0]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 0, 4, 0]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 0, 0, 8]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 1, 0, 0, 0, 0, 3, 0]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 1, 0, 0, 0, 1, 0, 0]).is_err());
        assert!(NearestTable::new(g, &good, &[0, 0, 3, 0, 0, 1, 0, 0]).is_ok());
        assert!(NearestTable::new(g, &good, &[u16::MAX; 4]).is_err());
        // fill_row argument checks.
        let t = NearestTable::new(g, &good, &[]).unwrap();
        let mut out = [0u32; 36];
        assert!(t.fill_row(0, &mut out).is_ok());
        assert!(t.fill_row(2, &mut out).is_err());
        assert!(t.fill_row(usize::MAX, &mut out).is_err());
        assert!(t.fill_row(0, &mut out[..35]).is_err());
        assert_eq!(t.geom(), g);
    }

    #[test]
    fn exceptions_apply_to_their_row_only() {
        let g = geom(4, 8, 1, 1); // 4 x 8 out, 1 tap
        let mut rows = [0u32; 8];
        for ho in 0..4 {
            rows[2 * ho] = ho as u32;
        }
        let exc = [
            0u16,
            0,
            7,
            3,
            2,
            0,
            0,
            EXCEPTION_OUTSIDE,
            2,
            0,
            5,
            0,
            3,
            0,
            1,
            6,
        ];
        let t = NearestTable::new(g, &rows, &exc).unwrap();
        assert_eq!(t.exception_count(), 4);
        let mut out = [0u32; 8];
        let mut rowsout = [[0u32; 8]; 4];
        for (ho, r) in rowsout.iter_mut().enumerate() {
            t.fill_row(ho, &mut out).unwrap();
            *r = out;
        }
        // Base prediction: rhe(c * 7 / 8) for c = 0..8 = 0,1,2,3,4,4,5,6.
        let base = [0u32, 1, 2, 3, 4, 4, 5, 6];
        let mut want = [[0u32; 8]; 4];
        for (ho, row) in want.iter_mut().enumerate() {
            for (v, b) in row.iter_mut().zip(base) {
                *v = ho as u32 * 8 + b;
            }
        }
        want[0][7] = 3;
        want[2][0] = OUTSIDE;
        want[2][5] = 16;
        want[3][1] = 30;
        assert_eq!(rowsout, want);
    }

    #[test]
    fn bilinear_table() {
        let g = geom(2, 4, 1, 1);
        let half = 1u32 << (SPHERE_Q - 1);
        // Row 0: y0 = -1, wy = 0.5, px(0) = 0.5 + 0.25 -> xq = 0.25: x0 = 0, wx = 0.25.
        // Row 1: y0 = 1, wy = 0.25, px(0) = 0.25 -> xq = -0.25: x0 = -1, wx = 0.75.
        let rows = [
            (-1i32) as u32,
            0.5f32.to_bits(),
            half + (half >> 1),
            1,
            0.25f32.to_bits(),
            half >> 1,
        ];
        let t = BilinearTable::new(g, &rows).unwrap();
        assert_eq!(t.geom(), g);
        let mut out = [BilinearTap::default(); 4];
        t.fill_row(0, &mut out).unwrap();
        assert_eq!(out[0].idx, [OUTSIDE, OUTSIDE, 0, 1]);
        assert_eq!(out[0].weight, [0.0, 0.0, 0.375, 0.125]);
        // Last column: px = 3.75 -> x0 = 3, wx = 0.25, x0 + 1 = 4 outside.
        assert_eq!(out[3].idx, [OUTSIDE, OUTSIDE, 3, OUTSIDE]);
        assert_eq!(out[3].weight, [0.0, 0.0, 0.375, 0.0]);
        t.fill_row(1, &mut out).unwrap();
        assert_eq!(out[0].idx, [OUTSIDE, 4, OUTSIDE, OUTSIDE]);
        assert_eq!(out[0].weight, [0.0, 0.75 * 0.75, 0.0, 0.0]);
        assert_eq!(out[1].idx, [4, 5, OUTSIDE, OUTSIDE]);
        assert_eq!(out[1].weight, [0.25 * 0.75, 0.75 * 0.75, 0.0, 0.0]);
        assert_eq!(bilinear_column(4, 1, half >> 1, 1), Some((0, 0.75)));
        assert_eq!(bilinear_column(4, 1, 4 << SPHERE_Q, 1), None);
        assert_eq!(
            bilinear_column(usize::MAX, usize::MAX, u32::MAX, usize::MAX),
            None
        );
        assert_eq!(nearest_column(usize::MAX, usize::MAX, 0, usize::MAX), None);
        assert_eq!(nearest_column(0, 1, 0, 0), None);
        let c = nearest_column(32767, usize::MAX, (32767 << SPHERE_Q) - 1, usize::MAX);
        assert!(c.is_some_and(|c| c < 32767));
        // Rejections.
        assert!(BilinearTable::new(g, &rows[..5]).is_err());
        let mut bad = rows;
        bad[0] = (-2i32) as u32;
        assert!(BilinearTable::new(g, &bad).is_err());
        bad[0] = 2;
        assert!(BilinearTable::new(g, &bad).is_err());
        let mut bad = rows;
        bad[1] = 1.0f32.to_bits();
        assert!(BilinearTable::new(g, &bad).is_err());
        bad[1] = f32::NAN.to_bits();
        assert!(BilinearTable::new(g, &bad).is_err());
        bad[1] = (-0.5f32).to_bits();
        assert!(BilinearTable::new(g, &bad).is_err());
        let mut bad = rows;
        bad[2] = 4 << SPHERE_Q;
        assert!(BilinearTable::new(g, &bad).is_err());
        assert!(t.fill_row(2, &mut out).is_err());
        assert!(t.fill_row(0, &mut out[..3]).is_err());
    }

    /// The column walk of [`BilinearTable::span`] gives the neighbours and
    /// weights of [`BilinearTable::fill_row`], across widths, strides and
    /// the wrap seam.
    #[test]
    fn bilinear_span_walk_equals_fill_row() {
        extern crate std;
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (h, w, k, stride) in [
            (1, 1, 1, 1),
            (3, 5, 3, 2),
            (4, 8, 3, 3),
            (5, 16, 1, 1),
            (2, 3, 3, 7),
        ] {
            let g = geom(h, w, k, stride);
            let period = (w as u32) << SPHERE_Q;
            let mut rows = std::vec::Vec::new();
            for r in 0..g.out_h() * g.taps() {
                let y0 = (next() % (h as u64 + 1)) as i32 - 1;
                let wy = (next() % 1000) as f32 / 1000.0;
                let off_q = match r % 4 {
                    0 => next() as u32 % period,
                    1 => period - 1 - next() as u32 % 3,
                    2 => next() as u32 % 3,
                    _ => (next() as u32 % w as u32) << SPHERE_Q | 1 << (SPHERE_Q - 1),
                };
                rows.extend([y0 as u32, wy.to_bits(), off_q]);
            }
            let t = BilinearTable::new(g, &rows).unwrap();
            let mut taps = std::vec![BilinearTap::default(); g.taps() * g.out_w()];
            for ho in 0..g.out_h() {
                t.fill_row(ho, &mut taps).unwrap();
                for tap in 0..g.taps() {
                    let span = t.span(ho, tap).unwrap();
                    let mut p = span.col;
                    for wo in 0..g.out_w() {
                        let x0 = p as i64 - i64::from(span.lag);
                        let (wxs, wys) = ([1.0 - span.wx, span.wx], [1.0 - span.wy, span.wy]);
                        let mut want = BilinearTap::default();
                        for n in 0..4 {
                            let (x, y) =
                                (x0 + (n & 1) as i64, i64::from(span.y0) + (n >> 1) as i64);
                            if (0..w as i64).contains(&x) && (0..h as i64).contains(&y) {
                                want.idx[n] = (y * w as i64 + x) as u32;
                                want.weight[n] = wxs[n & 1] * wys[n >> 1];
                            } else {
                                want.idx[n] = OUTSIDE;
                            }
                        }
                        assert_eq!(taps[tap * g.out_w() + wo], want, "{g:?} {ho} {tap} {wo}");
                        p = (p + (stride % w) as u32) % w as u32;
                    }
                }
            }
            assert!(t.span(g.out_h(), 0).is_err());
            assert!(t.span(0, g.taps()).is_err());
        }
    }

    /// Random tables and geometries never panic (overflow checks are on in tests).
    #[test]
    fn random_tables_never_panic() {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut words = [0u32; 64];
        let mut halves = [0u16; 16];
        let mut idx = [0u32; 64];
        let mut taps = [BilinearTap::default(); 64];
        for round in 0..20000 {
            let pick = |v: u64| -> usize {
                match v % 4 {
                    0 => (v >> 8) as usize % 4,
                    1 => (v >> 8) as usize % 40,
                    2 => usize::MAX - (v >> 8) as usize % 3,
                    _ => 32766 + (v >> 8) as usize % 3,
                }
            };
            let g = geom(pick(next()), pick(next()), pick(next()), pick(next()));
            let g = if round % 2 == 0 {
                geom(
                    1 + next() as usize % 3,
                    1 + next() as usize % 9,
                    1,
                    1 + next() as usize % 4,
                )
            } else {
                g
            };
            for w in words.iter_mut() {
                *w = match next() % 4 {
                    0 => u32::MAX,
                    1 => next() as u32 % 8,
                    2 => next() as u32 % (9 << SPHERE_Q),
                    _ => next() as u32,
                };
            }
            for x in halves.iter_mut() {
                *x = next() as u16 % 10;
            }
            let nw = next() as usize % 65;
            let nh = next() as usize % 17;
            if let Ok(t) = NearestTable::new(g, &words[..nw], &halves[..nh]) {
                for ho in 0..3 {
                    let n = next() as usize % 65;
                    let _ = t.fill_row(ho, &mut idx[..n]);
                }
            }
            if let Ok(t) = BilinearTable::new(g, &words[..nw]) {
                for ho in 0..3 {
                    let n = next() as usize % 65;
                    let _ = t.fill_row(ho, &mut taps[..n]);
                }
            }
            let _ = nearest_column(pick(next()), pick(next()), next() as u32, pick(next()));
            let _ = bilinear_column(pick(next()), pick(next()), next() as u32, pick(next()));
        }
    }
}
