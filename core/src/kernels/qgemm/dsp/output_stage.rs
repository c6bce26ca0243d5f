//! The table-driven 32-bit output stages of the DSP GEMM (ARMv7E-M:
//! Cortex-M4, M7): the per-channel constants of a GEMM's requantization are
//! worked out once per call, so each output costs a multiply-accumulate, a
//! few shifts and the clamp, with no 64-bit variable shift.
//!
//! Both are bit-identical to the reference output stages of
//! [`crate::kernels::requant`] (proofs on [`PlainTable`] and
//! [`ResidualTable`]; unit tests against the references on the host, where
//! this module compiles for them, and the firmware test under QEMU). A
//! requantization they do not cover makes `new` return `None`, and the
//! caller keeps the general path.

// Host test builds compile the module only for its unit tests.
#![cfg_attr(not(panoloc_arm_dsp), allow(dead_code))]

use core::mem::MaybeUninit;

use super::fill_uninit;
use crate::kernels::requant::{Requant, Residual};

/// Most channels (columns of `c`) a table holds.
pub const TABLE_CHANNELS: usize = 128;

/// Storage for a table's channels (not zeroed; a table initializes what it
/// uses).
pub type Channels<T> = [MaybeUninit<T>; TABLE_CHANNELS];

/// Uninitialized storage for a table's channels.
pub const fn channels<T: Copy>() -> Channels<T> {
    [MaybeUninit::uninit(); TABLE_CHANNELS]
}

/// One channel of a [`PlainTable`].
#[derive(Clone, Copy, Debug, Default)]
pub struct PlainChannel {
    /// `2^30 + 2^(30 + e)`, `e = -shift`.
    round: i64,
    /// The Q31 multiplier.
    multiplier: i32,
    /// `e - 1`.
    shift: u32,
}

/// The output stage without residual for requantizations with a right
/// shift (`shift <= -1`, the usual case: real multipliers below 0.5).
///
/// TFLite's value is `RDBP(h, e)` with `h = floor((acc * M + 2^30) / 2^31)`
/// (SRDHM for `M >= 0`) and `e = -shift >= 1`, and `RDBP(h, e) = floor((h +
/// 2^(e-1) - [h < 0]) / 2^e)`. Folding the inner floor into the outer one,
/// that is `floor((acc * M + 2^30 + 2^(30+e) - [h < 0] 2^31) / 2^(31+e))`:
/// one `SMLAL` onto a per-channel constant, then the high word shifted right
/// by `e - 1`. `[h < 0]` may be replaced by `[acc < 0]`: they differ only
/// when `acc < 0` and `h = 0` (`acc * M + 2^30` in `0 .. 2^31`), where the
/// quotient lies in `[1/2 - 2^-e, 1/2)` and floors to 0 = `RDBP(0, e)`. The
/// 64-bit sum stays below `2^63` in magnitude, and `|value| <= 2^30`, so the
/// zero point is a plain add.
#[derive(Clone, Copy, Debug)]
pub struct PlainTable<'a> {
    channels: &'a [PlainChannel],
}

impl<'a> PlainTable<'a> {
    /// The table of `rq` in `buf`, or `None` if there are more than
    /// [`TABLE_CHANNELS`] channels or one is not valid or has `shift >= 0`.
    pub fn new(rq: &[Requant], buf: &'a mut Channels<PlainChannel>) -> Option<Self> {
        if rq.len() > TABLE_CHANNELS || !rq.iter().all(|r| r.is_valid() && r.shift < 0) {
            return None;
        }
        let channels = fill_uninit(
            buf,
            rq.iter().map(|r| {
                let e = r.shift.unsigned_abs() & 31;
                PlainChannel {
                    round: (1i64 << 30) + (1i64 << (30 + e)),
                    multiplier: r.multiplier,
                    shift: e.saturating_sub(1),
                }
            }),
        );
        Some(PlainTable { channels })
    }

    /// `out[jj] = clamp(zero_point + MultiplyByQuantizedMultiplier(acc[jj],
    /// rq[j0 + jj]), min, max)`, bit-identical to
    /// [`crate::kernels::requant`]'s `requant_one` (`zero_point` in `-128 ..=
    /// 127`); outputs past the table are left alone.
    #[inline(always)]
    pub fn row(&self, j0: usize, out: &mut [i8], acc: &[i32], zero_point: i32, min: i8, max: i8) {
        // The usual upper bound 127 is `SSAT`'s, so that clamp is one
        // instruction.
        if max == i8::MAX {
            self.row_with(j0, out, acc, zero_point, min, i8::MAX);
        } else {
            self.row_with(j0, out, acc, zero_point, min, max);
        }
    }

    /// [`Self::row`] (inlined with `max` a constant when it is 127).
    #[inline(always)]
    fn row_with(&self, j0: usize, out: &mut [i8], acc: &[i32], zero_point: i32, min: i8, max: i8) {
        let channels = self.channels.get(j0..).unwrap_or(&[]);
        let (lo, hi) = (i32::from(min), i32::from(max));
        for ((o, &x), c) in out.iter_mut().zip(acc).zip(channels) {
            // `-2^31` when `x < 0`.
            let round = c.round + (i64::from(x >> 31) << 31);
            let sum = round + i64::from(x) * i64::from(c.multiplier);
            let v = ((sum >> 32) as i32) >> (c.shift & 31);
            let v = v.wrapping_add(zero_point).clamp(-128, 127);
            *o = v.max(lo).min(hi) as i8;
        }
    }
}

/// One channel of a [`ResidualTable`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ResidualChannel {
    /// The Q31 multiplier (0 or at least `2^30`).
    multiplier: i32,
    /// `L = 17 + shift` in `0 ..= 31` (0 if the multiplier is 0).
    shift: u32,
}

/// `SMMULR`: `(a * b + 2^31) >> 32`, the rounded high word of the product.
#[inline(always)]
fn smmulr(a: i32, b: i32) -> i32 {
    ((i64::from(a) * i64::from(b) + (1 << 31)) >> 32) as i32
}

/// The residual output stage ([`Residual`]) in 32-bit arithmetic.
///
/// A term `round_up(x * M * 2^-s)` with `s = 15 - shift` in `1 ..= 32`
/// (`shift` in `-17 ..= 14`) is `floor((x 2^L * M + 2^31) / 2^32)` with `L =
/// 32 - s = 17 + shift`: `SMMULR(x << L, M)`, exact when `x << L` does not
/// overflow. For the residual term `|x| = |res - z_res| <= 255`, so `L <=
/// 20` (`shift <= 3`) never overflows and `|t2| < 2^27`. For the
/// accumulator term, if `acc << L` overflows then `|acc| >= 2^(31-L)` and,
/// with `M >= 2^30`, `|t1| >= 2^29`: the output is `max` (or `min`) for
/// any `|t2| < 2^27`, and so is it with `t1` replaced by `+-2^30`. With `M
/// = 0`, `t1 = 0` and `L = 0` is used. `|t1| <= 2^30 + 1`, so `t1 + t2 +
/// 2^15 + z 2^16` fits `i32`, and its arithmetic shift by 16 is the
/// reference's `((t1 + t2 + 2^15) >> 16) + z`. The overflow test is skipped
/// when `|bias[j]| + k 2^14 < 2^(31-L)` for every channel (then `|acc|`
/// cannot reach `2^(31-L)`).
#[derive(Clone, Copy, Debug)]
pub struct ResidualTable<'a> {
    channels: &'a [ResidualChannel],
    /// Whether an accumulator may overflow its left shift.
    check: bool,
    /// `L` of the residual term, in `0 ..= 20`.
    res_shift: u32,
    /// `z_res << res_shift`.
    res_offset: i32,
    /// The residual's Q31 multiplier.
    res_multiplier: i32,
    /// `2^15 + z_out 2^16`.
    round: i32,
}

impl<'a> ResidualTable<'a> {
    /// The table of the requantizations `rq` (with the GEMM's `bias` and
    /// `k`, which bound the accumulators), the residual `res` and the output
    /// zero point, or `None` if there are more than [`TABLE_CHANNELS`]
    /// channels, a requantization is invalid, a channel's multiplier is in
    /// `1 .. 2^30` or its shift outside `-17 ..= 14`, or the residual's
    /// shift is outside `-17 ..= 3`. The channels go to `buf` (at most
    /// its length).
    pub fn new(
        rq: &[Requant],
        bias: &[i32],
        k: usize,
        res: &Residual<'_>,
        zero_point: i32,
        buf: &'a mut [MaybeUninit<ResidualChannel>],
    ) -> Option<Self> {
        let rr = res.requant;
        if rq.len() > buf.len().min(TABLE_CHANNELS)
            || bias.len() != rq.len()
            || !rr.is_valid()
            || !(-17..=3).contains(&rr.shift)
        {
            return None;
        }
        let products = (k as u64).checked_mul(1 << 14)?;
        let covered = |r: &Requant| {
            r.is_valid()
                && (-17..=14).contains(&r.shift)
                && (r.multiplier == 0 || r.multiplier >= 1 << 30)
        };
        if !rq.iter().all(covered) {
            return None;
        }
        let shift = |r: &Requant| {
            if r.multiplier == 0 {
                0
            } else {
                (17 + r.shift) as u32 & 31
            }
        };
        let check = rq.iter().zip(bias).any(|(r, &b)| {
            u64::from(b.unsigned_abs()).saturating_add(products) >= 1u64 << (31 - shift(r))
        });
        let channels = fill_uninit(
            buf,
            rq.iter().map(|r| ResidualChannel {
                multiplier: r.multiplier,
                shift: shift(r),
            }),
        );
        let res_shift = (17 + rr.shift) as u32;
        Some(ResidualTable {
            channels,
            check,
            res_shift,
            res_offset: res.zero_point.clamp(-128, 127) << res_shift,
            res_multiplier: rr.multiplier,
            round: (1 << 15) + (zero_point.clamp(-128, 127) << 16),
        })
    }

    /// Whether an accumulator may overflow its left shift (then only
    /// [`Self::row`] covers the table).
    #[inline(always)]
    pub fn checks(&self) -> bool {
        self.check
    }

    /// The outputs `[row 0 col j, row 0 col j+1, row 1 col j, row 1 col
    /// j+1]` of the sums `acc` (that order) and residual values `res`
    /// (`[row 0, row 1]`, columns `j` and `j + 1`), clamped to `min ..=
    /// 127`, as [`Self::row`] computes them; `None` past the table. For a
    /// table that does not [`Self::checks`].
    #[inline(always)]
    pub fn quad(&self, j: usize, acc: [i32; 4], res: [[i8; 2]; 2], min: i8) -> Option<[i8; 4]> {
        let (Some(&c0), Some(&c1)) = (self.channels.get(j), self.channels.get(j + 1)) else {
            return None;
        };
        let t = self.terms();
        let one =
            |x: i32, r: i8, c: ResidualChannel| t.value::<false>(x, r, c).max(i32::from(min)) as i8;
        Some([
            one(acc[0], res[0][0], c0),
            one(acc[1], res[0][1], c1),
            one(acc[2], res[1][0], c0),
            one(acc[3], res[1][1], c1),
        ])
    }

    /// The residual term's constants, and `round`.
    #[inline(always)]
    fn terms(&self) -> Terms {
        Terms {
            l2: self.res_shift & 31,
            off2: self.res_offset,
            m2: self.res_multiplier,
            round: self.round,
        }
    }

    /// The residual output stage over a row: `out[jj]` for `acc[jj]`,
    /// channel `j0 + jj` and residual value `res[jj]`, clamped to `min ..=
    /// max`, bit-identical to [`crate::kernels::requant`]'s
    /// `requant_residual`; outputs past the table are left alone.
    #[inline(always)]
    pub fn row(&self, j0: usize, out: &mut [i8], acc: &[i32], res: &[i8], min: i8, max: i8) {
        match (self.check, max == i8::MAX) {
            (true, _) => self.row_with::<true>(j0, out, acc, res, min, max),
            (false, true) => self.row_with::<false>(j0, out, acc, res, min, i8::MAX),
            (false, false) => self.row_with::<false>(j0, out, acc, res, min, max),
        }
    }

    /// [`Self::row`], testing the accumulators' shifts for overflow when
    /// `CHECK`.
    #[inline(always)]
    fn row_with<const CHECK: bool>(
        &self,
        j0: usize,
        out: &mut [i8],
        acc: &[i32],
        res: &[i8],
        min: i8,
        max: i8,
    ) {
        let channels = self.channels.get(j0..).unwrap_or(&[]);
        let (lo, hi, t) = (i32::from(min), i32::from(max), self.terms());
        for (((o, &x), &r), &c) in out.iter_mut().zip(acc).zip(res).zip(channels) {
            *o = t.value::<CHECK>(x, r, c).max(lo).min(hi) as i8;
        }
    }
}

/// A [`ResidualTable`]'s constants of the residual term, and its
/// rounding and zero point.
#[derive(Clone, Copy)]
struct Terms {
    /// `L` of the residual term.
    l2: u32,
    /// `z_res << l2`.
    off2: i32,
    /// The residual's Q31 multiplier.
    m2: i32,
    /// `2^15 + z_out 2^16`.
    round: i32,
}

impl Terms {
    /// One output in `-128 ..= 127` before the lower clamp, for the sum
    /// `x`, residual value `r` and channel `c` (see [`ResidualTable`]).
    #[inline(always)]
    fn value<const CHECK: bool>(self, x: i32, r: i8, c: ResidualChannel) -> i32 {
        let l = c.shift & 31;
        let y = x.wrapping_shl(l);
        let t1 = if CHECK && (y >> l) != x {
            // `+-2^30` (`-2^30 - 1`), beyond the clamp whatever `t2`.
            (x >> 31) ^ (1 << 30)
        } else {
            smmulr(y, c.multiplier)
        };
        let t2 = smmulr((i32::from(r) << self.l2).wrapping_sub(self.off2), self.m2);
        (t1.wrapping_add(t2).wrapping_add(self.round) >> 16).clamp(-128, 127)
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::requant::{requant_one, requant_residual, OutputStage};
    use crate::kernels::test_rng::Rng;
    use std::vec::Vec;

    fn acc(rng: &mut Rng, i: u32) -> i32 {
        match i % 6 {
            0 => rng.next() as i32,
            1 => [i32::MIN, i32::MAX, 0, -1, 1, i32::MIN + 1][(i / 6 % 6) as usize],
            _ => rng.next() as i32 >> (rng.next() % 32),
        }
    }

    fn multiplier(rng: &mut Rng, i: u32) -> i32 {
        match i % 9 {
            0 => 0,
            1 => i32::MAX,
            2 => 1 << 30,
            _ => rng.range(1 << 30, i32::MAX),
        }
    }

    /// The plain table against TFLite's form, every right shift, extreme
    /// accumulators and multipliers, every clamp.
    #[test]
    fn plain_table_equals_tflite_form() {
        let mut rng = Rng(0x0dd5_eed5);
        for i in 0..4000u32 {
            let n = 1 + rng.below(TABLE_CHANNELS);
            let rq: Vec<Requant> = (0..n)
                .map(|c| Requant {
                    multiplier: multiplier(&mut rng, i + c as u32),
                    shift: rng.range(-31, -1),
                })
                .collect();
            let mut buf = channels();
            let table = PlainTable::new(&rq, &mut buf).unwrap();
            let accs: Vec<i32> = (0..n).map(|c| acc(&mut rng, i * 7 + c as u32)).collect();
            let z = rng.range(-128, 127);
            let (min, max) = match i % 3 {
                0 => (i8::MIN, i8::MAX),
                1 => (z as i8, i8::MAX),
                _ => {
                    let (a, b) = (rng.range(-128, 127) as i8, rng.range(-128, 127) as i8);
                    (a.min(b), a.max(b))
                }
            };
            let j0 = rng.below(n);
            let mut got = std::vec![0i8; n - j0];
            table.row(j0, &mut got, &accs[j0..], z, min, max);
            for (jj, &g) in got.iter().enumerate() {
                let j = j0 + jj;
                assert_eq!(
                    g,
                    requant_one(accs[j], rq[j], z, min, max),
                    "{:?} {}",
                    rq[j],
                    accs[j]
                );
            }
        }
        // Shifts it does not take.
        let r = |shift| Requant {
            multiplier: 1 << 30,
            shift,
        };
        let mut buf = channels();
        assert!(PlainTable::new(&[r(-3), r(0)], &mut buf).is_none());
        assert!(PlainTable::new(&[r(-32)], &mut buf).is_none());
        assert!(PlainTable::new(&[r(-3); TABLE_CHANNELS + 1], &mut buf).is_none());
    }

    /// The residual table against the reference epilogue, over every shift
    /// it takes, with and without the overflow test, extreme accumulators.
    #[test]
    fn residual_table_equals_reference() {
        let mut rng = Rng(0x5e51_d0a1);
        let mut checked = [0u32; 2];
        for i in 0..6000u32 {
            let n = 1 + rng.below(24);
            let rq: Vec<Requant> = (0..n)
                .map(|c| Requant {
                    multiplier: multiplier(&mut rng, i + c as u32),
                    shift: if i % 4 == 0 {
                        rng.range(-17, 14)
                    } else {
                        rng.range(-12, -4)
                    },
                })
                .collect();
            // Small biases and k (no overflow test) or anything.
            let small = i % 2 == 0;
            let k = if small {
                rng.below(200)
            } else {
                rng.below(5000)
            };
            let bias: Vec<i32> = (0..n)
                .map(|_| {
                    if small {
                        rng.range(-1 << 12, 1 << 12)
                    } else {
                        rng.next() as i32 >> (rng.next() % 8)
                    }
                })
                .collect();
            let values = rng.i8s(n);
            let res = Residual {
                values: &values,
                zero_point: rng.range(-128, 127),
                requant: Requant {
                    multiplier: multiplier(&mut rng, i),
                    shift: rng.range(-17, 3),
                },
            };
            let z = rng.range(-128, 127);
            let (min, max) = match i % 3 {
                0 => (i8::MIN, i8::MAX),
                1 => (z as i8, i8::MAX),
                _ => {
                    let (a, b) = (rng.range(-128, 127) as i8, rng.range(-128, 127) as i8);
                    (a.min(b), a.max(b))
                }
            };
            let mut buf = channels();
            let Some(table) = ResidualTable::new(&rq, &bias, k, &res, z, &mut buf) else {
                // Only a channel multiplier in 1 .. 2^30 is refused here.
                assert!(rq
                    .iter()
                    .any(|r| r.multiplier > 0 && r.multiplier < 1 << 30));
                continue;
            };
            checked[usize::from(table.check)] += 1;
            // Accumulators the bound allows, or anything with the test.
            let accs: Vec<i32> = (0..n)
                .map(|c| {
                    if table.check {
                        acc(&mut rng, i * 5 + c as u32)
                    } else {
                        let b = (k as i64) << 14;
                        bias[c].wrapping_add(rng.range(-b.min(i32::MAX as i64) as i32, b as i32))
                    }
                })
                .collect();
            let stage = OutputStage {
                bias: &bias,
                requant: &rq,
                zero_point: z,
                min,
                max,
            };
            let mut got = std::vec![0i8; n];
            table.row(0, &mut got, &accs, &values, min, max);
            for j in 0..n {
                let want = requant_residual(
                    accs[j],
                    rq[j],
                    values[j],
                    res.zero_point,
                    res.requant,
                    &stage,
                );
                assert_eq!(
                    got[j], want,
                    "{:?} acc {} res {:?} z {z}",
                    rq[j], accs[j], res
                );
            }
        }
        assert!(checked.iter().all(|&c| c > 200), "{checked:?}");
        let r = |multiplier, shift| Requant { multiplier, shift };
        let values = [0i8; 1];
        let res = |shift| Residual {
            values: &values,
            zero_point: 0,
            requant: r(1 << 30, shift),
        };
        let mut buf = channels();
        assert!(ResidualTable::new(&[r(1 << 30, -3)], &[0], 9, &res(0), 0, &mut buf).is_some());
        assert!(ResidualTable::new(&[r(1 << 30, -3)], &[0], 9, &res(4), 0, &mut buf).is_none());
        assert!(ResidualTable::new(&[r(1 << 30, -18)], &[0], 9, &res(0), 0, &mut buf).is_none());
        assert!(ResidualTable::new(&[r(1 << 30, 15)], &[0], 9, &res(0), 0, &mut buf).is_none());
        assert!(ResidualTable::new(&[r(5, -3)], &[0], 9, &res(0), 0, &mut buf).is_none());
        assert!(ResidualTable::new(&[r(1 << 30, -3)], &[], 9, &res(0), 0, &mut buf).is_none());
    }
}
