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
                        let (x, y) = (x0 + (n & 1) as i64, i64::from(span.y0) + (n >> 1) as i64);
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
