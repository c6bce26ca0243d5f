//! The spherical bilinear max-pool on int8 in a form with a straight channel
//! loop (no per-channel bounds checks or branches), the form the int8 graph
//! runs on every target: Cortex-M has no branches per channel, and LLVM
//! vectorises the loop (on x86-64 the AVX2 build runs it several times
//! faster than the reference form). Bit-identical to the reference
//! [`super::bilinear_max_pool_row_i8`].

use crate::error::{Error, Result};
#[cfg(test)]
use crate::kernels::pool::q15_weight;
#[cfg(test)]
use crate::kernels::taps::BilinearTap;
use crate::sphere::BilinearTable;

/// Channels per block of [`tap_max_two_pass`].
const BLOCK: usize = 32;

/// Output row `ho` of the spherical bilinear max-pool on int8 straight
/// from its table: the results of the reference
/// [`super::bilinear_max_pool_row_i8`] on the taps
/// [`BilinearTable::fill_row`] writes, without writing them. Per (row,
/// tap) once (`TapRows`): the four Q15 weights and the two input rows;
/// per output column a step of the column and one test for a neighbour
/// column outside the map (then it reads the other at weight 0). `src` is
/// the `[h][w][c]` input (at least `h w c` values), `out` the `[out_w][c]`
/// row, else [`Error::BadGraph`]; a bad `ho`, [`Error::BadTable`]. On
/// Cortex-M 8 and 16 channels take `table_row_fixed`.
#[cfg_attr(target_arch = "x86_64", inline(always))]
pub fn bilinear_max_pool_table_row_i8(
    src: &[i8],
    c: usize,
    zero_point: i32,
    table: &BilinearTable,
    ho: usize,
    out: &mut [i8],
) -> Result<()> {
    #[cfg(target_arch = "arm")]
    match c {
        8 => return table_row_fixed::<8>(src, zero_point, table, ho, out),
        16 => return table_row_fixed::<16>(src, zero_point, table, ho, out),
        _ => {}
    }
    table_row_any(src, c, zero_point, table, ho, out)
}

/// [`bilinear_max_pool_table_row_i8`] for any number of channels.
#[cfg_attr(target_arch = "x86_64", inline(always))]
fn table_row_any(
    src: &[i8],
    c: usize,
    zero_point: i32,
    table: &BilinearTable,
    ho: usize,
    out: &mut [i8],
) -> Result<()> {
    check_row(src, c, zero_point, table, out)?;
    let z = zero_point;
    // Cortex-M: the first two corners' sums of a block of channels.
    #[cfg(target_arch = "arm")]
    let mut sums = [0i32; BLOCK];
    out.fill(i8::MIN);
    for t in 0..table.geom().taps() {
        let tap = TapRows::new(src, c, table, ho, t)?;
        let mut col = tap.col;
        for dst in out.chunks_exact_mut(c) {
            let ([xa, xb], weight) = tap.columns(col);
            let [r0, r1] = tap.rows;
            let corner = [
                pixel_of(r0, xa, c)?,
                pixel_of(r0, xb, c)?,
                pixel_of(r1, xa, c)?,
                pixel_of(r1, xb, c)?,
            ];
            #[cfg(target_arch = "arm")]
            tap_max_two_pass(dst, corner, weight, z, &mut sums);
            #[cfg(not(target_arch = "arm"))]
            tap_max(dst, corner, weight, z);
            col = tap.next(col);
        }
    }
    Ok(())
}

/// [`bilinear_max_pool_table_row_i8`] for `C` channels: each pixel an
/// array, the two neighbour columns always adjacent ([`TapRows::pair`],
/// one bounds test per row) and the tap in one pass of [`tap_max_fixed`]
/// over blocks of 8 channels, its values in registers. A map 1 pixel wide
/// takes [`table_row_any`].
#[cfg_attr(not(target_arch = "arm"), allow(dead_code))]
#[inline(always)]
fn table_row_fixed<const C: usize>(
    src: &[i8],
    zero_point: i32,
    table: &BilinearTable,
    ho: usize,
    out: &mut [i8],
) -> Result<()> {
    if table.geom().w < 2 {
        return table_row_any(src, C, zero_point, table, ho, out);
    }
    check_row(src, C, zero_point, table, out)?;
    out.fill(i8::MIN);
    let (dst, _) = out.as_chunks_mut::<C>();
    for t in 0..table.geom().taps() {
        let tap = TapRows::new(src, C, table, ho, t)?;
        let [r0, r1] = tap.rows.map(|r| r.as_chunks::<C>().0);
        let sets = tap.pair_weights(zero_point);
        let mut col = tap.col;
        for d in dst.iter_mut() {
            let (xa, tw) = tap.pair(col, &sets);
            let (Some([a0, b0]), Some([a1, b1])) = (pixel_pair(r0, xa), pixel_pair(r1, xa)) else {
                return Err(Error::BadGraph);
            };
            if !C.is_multiple_of(8) {
                tap_max_fixed(d, [a0, b0, a1, b1], tw);
                col = tap.next(col);
                continue;
            }
            // In blocks of 8 channels (16 at once spill registers), each
            // found at its offset from the two rows' pixels (one pointer
            // per row).
            for (k, d) in d.as_chunks_mut::<8>().0.iter_mut().enumerate() {
                // Always `Some`: `k < C / 8`.
                if let (Some(a0), Some(b0), Some(a1), Some(b1)) =
                    (block(a0, k), block(b0, k), block(a1, k), block(b1, k))
                {
                    tap_max_fixed(d, [a0, b0, a1, b1], tw);
                }
            }
            col = tap.next(col);
        }
    }
    Ok(())
}

/// The argument checks of [`bilinear_max_pool_table_row_i8`]: `c` and
/// the zero point, `out.len() == out_w c`, `src.len() >= h w c`.
#[inline(always)]
fn check_row(
    src: &[i8],
    c: usize,
    zero_point: i32,
    table: &BilinearTable,
    out: &[i8],
) -> Result<()> {
    let g = table.geom();
    let ok = c != 0
        && (-128..=127).contains(&zero_point)
        && Some(out.len()) == g.out_w().checked_mul(c)
        && Some(src.len()) >= g.h.checked_mul(g.w).and_then(|n| n.checked_mul(c));
    if ok {
        Ok(())
    } else {
        Err(Error::BadGraph)
    }
}

/// One (row, tap) of a bilinear pool, decoded once for all output
/// columns ([`BilinearTable::span`]).
struct TapRows<'a> {
    /// Input rows `y0` and `y0 + 1` (`w c` values each); an outside row is
    /// the other one, at weight 0 (`y0` is in `-1 ..= h - 1`, so one of
    /// the two is inside).
    rows: [&'a [i8]; 2],
    /// Q15 weights of the neighbours `(x0, y0), (x0 + 1, y0), (x0, y0 +
    /// 1), (x0 + 1, y0 + 1)`: [`q15_weight_trunc`] of the `f32` product
    /// `wxs[dx] * wys[dy]` that [`BilinearTable::fill_row`] writes (`wx`
    /// is the same in every column), 0 for an outside row.
    weight: [i32; 4],
    /// `floor(p / 2^Q)` in output column 0.
    col: u32,
    /// `x0 = col - lag` (see [`crate::sphere::BilinearSpan`]).
    lag: u32,
    /// Column step `s mod w`.
    step: u32,
    /// Input width `w` (`0 < w < 32768`).
    w: u32,
}

impl<'a> TapRows<'a> {
    /// Decodes tap `t` of output row `ho`; `src` must hold `h w c` values
    /// (else [`Error::BadGraph`]).
    #[inline(always)]
    fn new(src: &'a [i8], c: usize, table: &BilinearTable, ho: usize, t: usize) -> Result<Self> {
        let g = table.geom();
        let span = table.span(ho, t)?;
        let row_len = g.w.checked_mul(c).ok_or(Error::BadGraph)?;
        let row = |y: usize| -> Result<&'a [i8]> {
            let start = y.checked_mul(row_len).ok_or(Error::BadGraph)?;
            src.get(start..start.checked_add(row_len).ok_or(Error::BadGraph)?)
                .ok_or(Error::BadGraph)
        };
        let wys = [1.0 - span.wy, span.wy];
        let wxs = [1.0 - span.wx, span.wx];
        let y1 = span.y0.wrapping_add(1) as u32 as usize;
        let inside = [span.y0 >= 0, y1 < g.h];
        let rows = match inside {
            [true, true] => [row(y1 - 1)?, row(y1)?],
            [true, false] => [row(y1 - 1)?; 2],
            [false, _] => [row(y1)?; 2],
        };
        let q = |n: usize| match inside[n >> 1] {
            true => q15_weight_trunc(wxs[n & 1] * wys[n >> 1]),
            false => 0,
        };
        Ok(TapRows {
            rows,
            weight: [q(0), q(1), q(2), q(3)],
            col: span.col,
            lag: span.lag,
            // The table checked 0 < w < 32768.
            step: (g.stride % g.w.max(1)) as u32,
            w: g.w as u32,
        })
    }

    /// The pixel columns `[x0, x0 + 1]` read at column position `col` and
    /// their weights: an outside column (`x0 = -1` or `x0 + 1 = w`) reads
    /// the inside one at weight 0.
    #[inline(always)]
    fn columns(&self, col: u32) -> ([u32; 2], [i32; 4]) {
        // `x0` in `-1 ..= w - 1` (-1 wraps to `u32::MAX`).
        let x = col.wrapping_sub(self.lag);
        let [w0, w1, w2, w3] = self.weight;
        if x < self.w - 1 {
            ([x, x + 1], self.weight)
        } else if x == u32::MAX {
            ([0, 0], [0, w1, 0, w3])
        } else {
            ([x, x], [w0, 0, w2, 0])
        }
    }

    /// [`Self::columns`] with the two columns always adjacent, `[xa, xa +
    /// 1]` for `w >= 2`: an outside column moves the pair one column
    /// inwards, and the weights with it (`x0 = -1`: column 0 has the
    /// weights of `x0 + 1`; `x0 + 1 = w`: column `w - 1` those of `x0`).
    #[inline(always)]
    fn pair(&self, col: u32, sets: &[TapWeights; 3]) -> (u32, TapWeights) {
        let x = col.wrapping_sub(self.lag);
        let [inside, left, right] = *sets;
        if x < self.w - 1 {
            (x, inside)
        } else if x == u32::MAX {
            (0, left)
        } else {
            (x.wrapping_sub(1), right)
        }
    }

    /// The weights of [`Self::pair`] for a pair inside, at column 0 (`x0
    /// = -1`) and at column `w - 2` (`x0 + 1 = w`), each with its offset
    /// for zero point `z` (worked out once per (row, tap)).
    #[inline(always)]
    fn pair_weights(&self, z: i32) -> [TapWeights; 3] {
        let [w0, w1, w2, w3] = self.weight;
        [[w0, w1, w2, w3], [w1, 0, w3, 0], [0, w0, 0, w2]].map(|w| TapWeights::new(w, z))
    }

    /// The column position of the next output column.
    #[inline(always)]
    fn next(&self, col: u32) -> u32 {
        // col < w and step < w < 2^15: no overflow.
        let n = col + self.step;
        if n >= self.w {
            n - self.w
        } else {
            n
        }
    }
}

/// Block `k` of 8 channels of pixel `a`, if inside.
#[inline(always)]
fn block<const C: usize>(a: &[i8; C], k: usize) -> Option<&[i8; 8]> {
    a.as_chunks::<8>().0.get(k)
}

/// Pixels `x` and `x + 1` of input row `row`, if inside.
#[inline(always)]
fn pixel_pair<const C: usize>(row: &[[i8; C]], x: u32) -> Option<&[[i8; C]; 2]> {
    row.get(x as usize..)?.first_chunk::<2>()
}

/// The `c` values of pixel `x` of input row `row`, or [`Error::BadGraph`].
#[inline(always)]
fn pixel_of(row: &[i8], x: u32, c: usize) -> Result<&[i8]> {
    // No overflow: `x < w` (the table's columns, `TapRows::columns`) and
    // `check_row` proved `h w c` fits `usize`, so `x c + c <= w c` does.
    let start = x as usize * c;
    row.get(start..start + c).ok_or(Error::BadGraph)
}

/// The four Q15 weights of a tap and its offset `2^14 - z sum_n w_n + z
/// 2^15` (the zero point joined as in [`tap_max_two_pass`]).
#[derive(Clone, Copy)]
struct TapWeights {
    /// The weights.
    weight: [i32; 4],
    /// The offset.
    offset: i32,
}

impl TapWeights {
    /// The offset of `weight` (`|w_n| <= 2^15`) for zero point `z` (`|z|
    /// <= 128`; no overflow).
    #[inline(always)]
    fn new(weight: [i32; 4], z: i32) -> Self {
        let [w0, w1, w2, w3] = weight;
        let offset = (1 << 14) - z * (w0 + w1 + w2 + w3) + (z << 15);
        TapWeights { weight, offset }
    }
}

/// [`tap_max`] for `C` channels in one pass (`C` small enough that the
/// compiler keeps the values in registers), with the weights' offset.
#[cfg_attr(not(target_arch = "arm"), allow(dead_code))]
#[inline(always)]
fn tap_max_fixed<const C: usize>(dst: &mut [i8; C], corner: [&[i8; C]; 4], tw: TapWeights) {
    let TapWeights { weight, offset } = tw;
    let [w0, w1, w2, w3] = weight;
    let [c0, c1, c2, c3] = corner;
    let value = |ch: usize| {
        let s = offset
            + w0 * i32::from(c0[ch])
            + w1 * i32::from(c1[ch])
            + w2 * i32::from(c2[ch])
            + w3 * i32::from(c3[ch]);
        (s >> 15).clamp(-128, 127)
    };
    if C.is_multiple_of(4) {
        // Four channels to a word, their max with `dst` in one step.
        for (k, d) in dst.as_chunks_mut::<4>().0.iter_mut().enumerate() {
            let v = (0..4).fold(0u32, |a, i| a | (value(4 * k + i) as u8 as u32) << (8 * i));
            let m = max_i8x4(u32::from_le_bytes(d.map(|b| b as u8)), v);
            *d = m.to_le_bytes().map(|b| b as i8);
        }
    } else {
        for (ch, d) in dst.iter_mut().enumerate() {
            // The max in `i32` (the clamp's result is already sign-extended).
            *d = i32::from(*d).max(value(ch)) as i8;
        }
    }
}

/// The signed max of each of the four bytes of `d` and `v`: on ARMv7E-M
/// `SSUB8` (a GE flag per byte where `d - v >= 0`) and `SEL` (those bytes
/// from `d`, the others from `v`); elsewhere its Rust model.
#[cfg_attr(not(target_arch = "arm"), allow(dead_code))]
#[inline(always)]
fn max_i8x4(d: u32, v: u32) -> u32 {
    #[cfg(panoloc_arm_dsp)]
    {
        let m: u32;
        // SAFETY: two register-only instructions (no memory, no stack);
        // they write `m`, the scratch `t` (not an input: `out`) and the GE
        // flags (the flags are not declared preserved).
        unsafe {
            core::arch::asm!(
                "ssub8 {t}, {d}, {v}",
                "sel {m}, {d}, {v}",
                d = in(reg) d,
                v = in(reg) v,
                t = out(reg) _,
                m = lateout(reg) m,
                options(pure, nomem, nostack),
            );
        }
        m
    }
    #[cfg(not(panoloc_arm_dsp))]
    {
        let (d, v) = (d.to_le_bytes(), v.to_le_bytes());
        let m: [u8; 4] = core::array::from_fn(|i| (d[i] as i8).max(v[i] as i8) as u8);
        u32::from_le_bytes(m)
    }
}

/// `dst[ch] = max(dst[ch], v[ch])` for the tap values `v[ch] = clamp(z +
/// floor((sum_n weight[n] * (corner[n][ch] - z) + 2^14) / 2^15), -128, 127)`,
/// computed as `sum_n weight[n] * corner[n][ch] - z * sum_n weight[n]`
/// (exact in `i32`: `|weight[n]| <= 2^15`, `|z| <= 128`); channels past the
/// shortest slice are left alone. One pass over the channels (LLVM
/// vectorises it on x86-64).
#[cfg_attr(target_arch = "arm", allow(dead_code))]
#[inline(always)]
fn tap_max(dst: &mut [i8], corner: [&[i8]; 4], weight: [i32; 4], z: i32) {
    let [w0, w1, w2, w3] = weight;
    // |w_n| <= 2^15, |z| <= 128: no overflow.
    let offset = (1 << 14) - z * (w0 + w1 + w2 + w3);
    let [c0, c1, c2, c3] = corner;
    let cells = dst.iter_mut().zip(c0).zip(c1).zip(c2).zip(c3);
    for ((((o, &q0), &q1), &q2), &q3) in cells {
        let s = w0 * i32::from(q0)
            + w1 * i32::from(q1)
            + w2 * i32::from(q2)
            + w3 * i32::from(q3)
            + offset;
        let v = (z + (s >> 15)).clamp(-128, 127) as i8;
        *o = (*o).max(v);
    }
}

/// [`tap_max`] in two passes of two corners over blocks of [`BLOCK`]
/// channels (the first pass's sums in `sums`): few enough live values for
/// the registers of a Cortex-M, where it is faster on the demo model's
/// pool (and slower than the one pass on x86-64). The zero point joins the
/// offset: `z + floor(s / 2^15) = floor((s + z 2^15) / 2^15)`.
#[cfg_attr(not(target_arch = "arm"), allow(dead_code))]
#[inline(always)]
fn tap_max_two_pass(
    dst: &mut [i8],
    corner: [&[i8]; 4],
    weight: [i32; 4],
    z: i32,
    sums: &mut [i32; BLOCK],
) {
    let [w0, w1, w2, w3] = weight;
    // |w_n| <= 2^15, |z| <= 128: no overflow.
    let offset = (1 << 14) - z * (w0 + w1 + w2 + w3) + (z << 15);
    let [c0, c1, c2, c3] = corner;
    let blocks = dst
        .chunks_mut(BLOCK)
        .zip(c0.chunks(BLOCK))
        .zip(c1.chunks(BLOCK));
    for (((d, q0), q1), (q2, q3)) in blocks.zip(c2.chunks(BLOCK).zip(c3.chunks(BLOCK))) {
        for ((s, &a), &b) in sums.iter_mut().zip(q0).zip(q1) {
            *s = offset + w0 * i32::from(a) + w1 * i32::from(b);
        }
        // The sums the first pass wrote.
        let first = sums.get(..q0.len().min(q1.len())).unwrap_or(&[]);
        for (((o, &s), &a), &b) in d.iter_mut().zip(first).zip(q2).zip(q3) {
            let v = ((s + w2 * i32::from(a) + w3 * i32::from(b)) >> 15).clamp(-128, 127);
            *o = (*o).max(v as i8);
        }
    }
}

/// [`q15_weight`] with `floorf` (a software routine on Cortex-M) only for
/// negative `x = w * 2^15 + 1/2` (never for bilinear weights, which lie in
/// `0 ..= 1`): for `x >= 0` `floor(x)` is the truncation, and `x as i32`
/// saturates like `floorf(x) as i32`; NaN gives 0 both ways. The clamp is
/// the same.
#[inline(always)]
fn q15_weight_trunc(w: f32) -> i32 {
    let x = w * 32768.0 + 0.5;
    let t = if x < 0.0 {
        libm::floorf(x) as i32
    } else {
        x as i32
    };
    t.clamp(-32768, 32768)
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::kernels::pool::bilinear_max_pool_row_i8;
    use crate::kernels::test_rng::Rng;
    use crate::sphere::{SphereGeom, SPHERE_Q};
    use std::vec;
    use std::vec::Vec;

    /// The truncating Q15 weight against `q15_weight` on a spread of every
    /// `f32` bit pattern (a stride coprime to 2^32), and the edges.
    #[test]
    fn q15_weight_trunc_equals_q15_weight() {
        let edges = [
            0.0f32,
            -0.0,
            1.0,
            -1.0,
            0.5,
            -0.5,
            1.0 / 65536.0,
            -1.0 / 65536.0,
            1.5 / 65536.0,
            -1.5 / 65536.0,
            65536.0,
            -65536.0,
            2.0e9,
            -2.0e9,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
        ];
        for w in edges {
            assert_eq!(q15_weight_trunc(w), q15_weight(w), "{w}");
        }
        let mut bits = 0u32;
        for _ in 0..(1u32 << 22) {
            let w = f32::from_bits(bits);
            assert_eq!(q15_weight_trunc(w), q15_weight(w), "{bits:#x}");
            bits = bits.wrapping_add(1021);
        }
        // Every weight near the range's ends and around the half-way
        // points.
        for i in -70_000i32..=70_000 {
            for d in [-1, 0, 1] {
                let w = f32::from_bits(((i as f32) / 32768.0).to_bits().wrapping_add(d as u32));
                assert_eq!(q15_weight_trunc(w), q15_weight(w), "{w}");
                let h = (i as f32 + 0.5) / 32768.0;
                assert_eq!(q15_weight_trunc(h), q15_weight(h), "{h}");
            }
        }
    }

    /// The two-pass tap (Cortex-M's) against the one pass: several
    /// blocks, short tails, extreme weights and zero points, corners of
    /// unequal length.
    #[test]
    fn two_pass_tap_equals_one_pass() {
        let mut rng = Rng(0x7a9_2a55);
        let mut sums = [0i32; BLOCK];
        for i in 0..600usize {
            let c = [1, 3, 4, 8, 16, 31, 32, 33, 64, 70, 100][i % 11];
            let corner: Vec<Vec<i8>> = (0..4)
                .map(|n| match (i + n) % 9 {
                    0 => vec![i8::MIN; c],
                    1 => vec![i8::MAX; c],
                    2 if i % 5 == 0 => rng.i8s(c / 2),
                    _ => rng.i8s(c),
                })
                .collect();
            let weight: [i32; 4] = core::array::from_fn(|n| match (i + 2 * n) % 7 {
                0 => 32768,
                1 => -32768,
                2 => 0,
                _ => rng.range(-32768, 32768),
            });
            let z = match i % 4 {
                0 => -128,
                1 => 127,
                _ => rng.range(-128, 127),
            };
            let start = rng.i8s(c);
            let corners = [&corner[0][..], &corner[1], &corner[2], &corner[3]];
            let (mut want, mut got) = (start.clone(), start.clone());
            tap_max(&mut want, corners, weight, z);
            tap_max_two_pass(&mut got, corners, weight, z, &mut sums);
            assert_eq!(got, want, "c {c} {weight:?} z {z}");
            // The fixed-channel taps (packed words for 4 and 8).
            if corners.iter().all(|q| q.len() >= 8) {
                fixed_tap_equals::<3>(corners, weight, z, &start, &want);
                fixed_tap_equals::<4>(corners, weight, z, &start, &want);
                fixed_tap_equals::<8>(corners, weight, z, &start, &want);
            }
        }
    }

    /// [`tap_max_fixed`] on the first `C` channels of `corner` from
    /// `start` gives the first `C` of `want`.
    fn fixed_tap_equals<const C: usize>(
        corner: [&[i8]; 4],
        weight: [i32; 4],
        z: i32,
        start: &[i8],
        want: &[i8],
    ) {
        let corner = corner.map(|q| q.first_chunk::<C>().unwrap());
        let mut got = *start.first_chunk::<C>().unwrap();
        tap_max_fixed(&mut got, corner, TapWeights::new(weight, z));
        assert_eq!(got[..], want[..C], "C {C} {weight:?} z {z}");
    }

    /// The bytewise signed max against `i8::max` on edge and random bytes.
    #[test]
    fn max_i8x4_is_bytewise_max() {
        let mut rng = Rng(0x3a3a_5c5c);
        let edges = [0x80u8, 0x7f, 0xff, 0x00, 0x01, 0x81];
        for i in 0..4000u32 {
            let word = |rng: &mut Rng| match i % 3 {
                0 => u32::from_le_bytes(core::array::from_fn(|_| edges[rng.below(6)])),
                _ => rng.next(),
            };
            let (d, v) = (word(&mut rng), word(&mut rng));
            let m = max_i8x4(d, v).to_le_bytes();
            for (k, (&a, &b)) in d.to_le_bytes().iter().zip(&v.to_le_bytes()).enumerate() {
                assert_eq!(m[k] as i8, (a as i8).max(b as i8), "{d:#x} {v:#x}");
            }
        }
    }

    /// A random valid bilinear table of `geom` (records `[y0, wy, off_q]`),
    /// biased towards the edge rows, zero weights, the seam and the half
    /// columns (`wx = 0`, Q15 weight 32768).
    fn random_table(rng: &mut Rng, geom: SphereGeom) -> Vec<u32> {
        let (h, w) = (geom.h as i32, geom.w as u32);
        let period = w << SPHERE_Q;
        let half = 1u32 << (SPHERE_Q - 1);
        let records = geom.out_h() * geom.taps();
        let mut rows = Vec::new();
        for _ in 0..records {
            let y0 = match rng.below(5) {
                0 => -1,
                1 => h - 1,
                _ => rng.range(-1, h - 1),
            };
            let wy = match rng.below(5) {
                0 => 0.0f32,
                1 => 1.0 - f32::EPSILON / 2.0,
                _ => rng.f32().abs().min(0.999),
            };
            let off_q = match rng.below(7) {
                0 => 0,
                1 => period - 1,
                2 => half,
                3 => half - 1,
                4 => (rng.below(w as usize) as u32) << SPHERE_Q | half,
                5 => (w - 1) << SPHERE_Q | rng.below(1 << SPHERE_Q) as u32,
                _ => rng.next() % period,
            };
            rows.extend([y0 as u32, wy.to_bits(), off_q]);
        }
        rows
    }

    /// Absurd channel counts (whose products with the map overflow
    /// `usize`) and rows are errors, never panics.
    #[test]
    fn table_pool_rejects_absurd_sizes() {
        let geom = SphereGeom {
            h: 4,
            w: 8,
            k: 3,
            stride: 2,
        };
        let mut rng = Rng(0xab5_0a11);
        let rows = random_table(&mut rng, geom);
        let table = BilinearTable::new(geom, &rows).unwrap();
        let src = rng.i8s(4 * 8 * 2);
        let mut out = vec![0i8; geom.out_w() * 2];
        let half = usize::MAX / 2 + 1;
        for c in [half, usize::MAX, 1 << 61, usize::MAX / 3 + 1, 0] {
            for n in [0, 1, out.len()] {
                assert_eq!(
                    bilinear_max_pool_table_row_i8(&src, c, 0, &table, 0, &mut out[..n]),
                    Err(Error::BadGraph),
                    "c {c}"
                );
            }
        }
        for ho in [geom.out_h(), usize::MAX, half] {
            assert_eq!(
                bilinear_max_pool_table_row_i8(&src, 2, 0, &table, ho, &mut out),
                Err(Error::BadTable)
            );
        }
        assert_eq!(
            bilinear_max_pool_table_row_i8(&src, 2, i32::MIN, &table, 0, &mut out),
            Err(Error::BadGraph)
        );
        assert!(bilinear_max_pool_table_row_i8(&src, 2, 0, &table, 1, &mut out).is_ok());
    }

    /// The pool straight from the table against the reference on the taps
    /// `fill_row` writes: geometries with odd and power-of-two widths,
    /// strides 1 to 3 and wider than the map, kernels 1 to 5, every row
    /// (both edge rows), zero points at the ends.
    #[test]
    fn table_bilinear_pool_equals_reference() {
        let mut rng = Rng(0x5eed_7ab1);
        let geoms = [
            (1, 1, 1, 1),
            (1, 2, 3, 1),
            (2, 3, 3, 2),
            (4, 8, 3, 2),
            (5, 7, 3, 2),
            (6, 9, 5, 3),
            (3, 4, 3, 5),
            (8, 16, 3, 1),
            (32, 64, 3, 2),
        ];
        for (i, &(h, w, k, stride)) in geoms.iter().cycle().take(3 * geoms.len()).enumerate() {
            let geom = SphereGeom { h, w, k, stride };
            let rows = random_table(&mut rng, geom);
            let table = BilinearTable::new(geom, &rows).unwrap();
            let (out_w, taps) = (geom.out_w(), geom.taps());
            let mut taps_row = vec![BilinearTap::default(); out_w * taps];
            for c in [1, 3, 8, 16, 33] {
                let src = rng.i8s(h * w * c);
                let z = [-128, 127, 0, rng.range(-128, 127)][(i + c) % 4];
                for ho in 0..geom.out_h() {
                    table.fill_row(ho, &mut taps_row).unwrap();
                    let mut want = vec![0i8; out_w * c];
                    let mut got = vec![0i8; out_w * c];
                    bilinear_max_pool_row_i8(&src, c, z, &taps_row, taps, &mut want).unwrap();
                    bilinear_max_pool_table_row_i8(&src, c, z, &table, ho, &mut got).unwrap();
                    assert_eq!(got, want, "{geom:?} c {c} z {z} ho {ho}");
                    // Cortex-M's fixed-channel form.
                    got.fill(0);
                    let fixed = match c {
                        1 => table_row_fixed::<1>,
                        3 => table_row_fixed::<3>,
                        8 => table_row_fixed::<8>,
                        16 => table_row_fixed::<16>,
                        _ => table_row_fixed::<33>,
                    };
                    fixed(&src, z, &table, ho, &mut got).unwrap();
                    assert_eq!(got, want, "fixed {geom:?} c {c} z {z} ho {ho}");
                }
                let mut out = vec![0i8; out_w * c];
                let ho = geom.out_h();
                let run = |src: &[i8], z, ho, out: &mut [i8]| {
                    bilinear_max_pool_table_row_i8(src, c, z, &table, ho, out)
                };
                assert_eq!(run(&src, z, ho, &mut out), Err(Error::BadTable));
                assert_eq!(run(&src, 128, 0, &mut out), Err(Error::BadGraph));
                assert_eq!(run(&src, z, 0, &mut out[1..]), Err(Error::BadGraph));
                let short = &src[..src.len() - 1];
                assert_eq!(run(short, z, 0, &mut out), Err(Error::BadGraph));
                if c == 8 {
                    let fixed = table_row_fixed::<8>;
                    assert_eq!(fixed(&src, z, &table, ho, &mut out), Err(Error::BadTable));
                    assert_eq!(fixed(short, z, &table, 0, &mut out), Err(Error::BadGraph));
                    assert_eq!(
                        fixed(&src, z, &table, 0, &mut out[1..]),
                        Err(Error::BadGraph)
                    );
                }
            }
        }
    }
}
