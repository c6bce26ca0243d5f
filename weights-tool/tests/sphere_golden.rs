//! Spherical sampling tables against the exact host emulation and against the
//! torch goldens of `host-tests/reference/sphere_indices.py`.

use std::path::PathBuf;

use panoloc::sphere::{BilinearTap, OUTSIDE};
use weights_tool::emit::sphere_grid::{
    bilinear_difference, build_bilinear, build_nearest, decode_bilinear, decode_nearest,
    reference_bilinear, reference_grid, reference_nearest,
};

const SIZES: [(usize, usize, usize, usize); 8] = [
    (8, 16, 1, 2),
    (16, 32, 3, 1),
    (32, 64, 3, 2),
    (64, 128, 7, 2),
    (64, 128, 3, 2),
    (96, 192, 7, 2),
    (32, 64, 3, 1),
    (17, 40, 3, 2),
];

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../host-tests/golden/sphere")
}

fn load<T: npyz::Deserialize>(name: &str) -> Option<(Vec<u64>, Vec<T>)> {
    let path = golden_dir().join(name);
    let bytes = std::fs::read(&path).ok()?;
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let shape = npy.shape().to_vec();
    Some((shape, npy.into_vec::<T>().unwrap()))
}

fn name(h: usize, w: usize, k: usize, s: usize) -> String {
    format!("{h}x{w}_k{k}_s{s}")
}

#[test]
fn sphere_nearest_tables_build_and_decode() {
    for &(h, w, k, s) in &SIZES {
        let t = build_nearest(h, w, k, s).unwrap_or_else(|e| panic!("{}: {e:#}", name(h, w, k, s)));
        let reference = reference_nearest(h, w, k, s);
        let decoded = decode_nearest(h, w, k, s, &t).unwrap();
        let want: Vec<u32> = reference
            .iter()
            .map(|r| r.map_or(OUTSIDE, |(iy, ix)| iy * w as u32 + ix))
            .collect();
        assert_eq!(decoded, want);
        let outside = reference.iter().filter(|r| r.is_none()).count();
        println!(
            "nearest {}: {} samples, {} exceptions, {} outside",
            name(h, w, k, s),
            reference.len(),
            t.exception_count(),
            outside
        );
    }
}

#[test]
fn sphere_downsample_quirk_8x16() {
    let r = reference_nearest(8, 16, 1, 2);
    let cols: Vec<u32> = r[..8].iter().map(|x| x.unwrap().1).collect();
    assert_eq!(cols, [0, 2, 4, 6, 8, 9, 11, 13]);
    let rows: Vec<u32> = (0..4).map(|ho| r[ho * 8].unwrap().0).collect();
    assert_eq!(rows, [0, 2, 4, 5]);
}

#[test]
fn sphere_bilinear_tables_match_exact_emulation() {
    for &(h, w, k, s) in &SIZES {
        let rows =
            build_bilinear(h, w, k, s).unwrap_or_else(|e| panic!("{}: {e:#}", name(h, w, k, s)));
        let decoded = decode_bilinear(h, w, k, s, &rows).unwrap();
        let exact = reference_bilinear(h, w, k, s);
        let grid = reference_grid(h, w, k, s);
        assert_eq!(decoded.len(), exact.len());
        let mut max_diff = 0.0f32;
        let mut near_integer = 0usize;
        for (n, (d, e)) in decoded.iter().zip(&exact).enumerate() {
            let diff = bilinear_difference(d, e);
            max_diff = max_diff.max(diff);
            assert!(
                diff < 1e-4,
                "{} sample {n}: {d:?} vs {e:?}",
                name(h, w, k, s)
            );
            // Indices exactly, except where the x fraction is within 1e-4 of 0 or 1
            // (then a neighbour may carry a ~0 weight on either side).
            let ix = ((grid[n][0] + 1.0) * w as f32 - 1.0) / 2.0;
            let frac = ix - ix.floor();
            if !(1e-4..=1.0 - 1e-4).contains(&frac) {
                near_integer += 1;
            } else {
                assert_eq!(d.idx, e.idx, "{} sample {n}", name(h, w, k, s));
            }
        }
        println!(
            "bilinear {}: {} samples, max weight difference {max_diff:e}, {near_integer} near-integer x",
            name(h, w, k, s),
            exact.len()
        );
    }
}

#[test]
fn sphere_grid_matches_numpy_bitwise() {
    let mut checked = 0;
    for &(h, w, k, s) in SIZES.iter().chain(&[(32, 64, 1, 2)]) {
        let Some((shape, golden)) = load::<f32>(&format!("grid_{}.npy", name(h, w, k, s))) else {
            continue;
        };
        let grid = reference_grid(h, w, k, s);
        assert_eq!(shape.iter().product::<u64>() as usize, grid.len() * 2);
        let differ = grid
            .iter()
            .flatten()
            .zip(&golden)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        println!(
            "grid {}: {differ} of {} f32 values differ from numpy",
            name(h, w, k, s),
            golden.len()
        );
        assert_eq!(differ, 0, "{}", name(h, w, k, s));
        checked += 1;
    }
    assert!(
        checked >= 4,
        "grid goldens missing in {}",
        golden_dir().display()
    );
}

#[test]
fn sphere_nearest_matches_torch() {
    let sizes = [
        (8, 16, 1, 2),
        (64, 128, 7, 2),
        (32, 64, 3, 2),
        (16, 32, 3, 1),
        (32, 64, 1, 2),
        (96, 192, 7, 2),
    ];
    for &(h, w, k, s) in &sizes {
        let (shape, golden) = load::<i32>(&format!("nearest_{}.npy", name(h, w, k, s)))
            .expect("run host-tests/reference/sphere_indices.py");
        let reference = reference_nearest(h, w, k, s);
        assert_eq!(shape.iter().product::<u64>() as usize, reference.len());
        let tables = build_nearest(h, w, k, s).unwrap();
        let decoded = decode_nearest(h, w, k, s, &tables).unwrap();
        let mut differ_ref = 0;
        let mut differ_table = 0;
        for ((r, d), &g) in reference.iter().zip(&decoded).zip(&golden) {
            let r = r.map_or(-1i64, |(iy, ix)| i64::from(iy * w as u32 + ix));
            let d = if *d == OUTSIDE { -1 } else { i64::from(*d) };
            differ_ref += usize::from(r != i64::from(g));
            differ_table += usize::from(d != i64::from(g));
        }
        println!(
            "torch nearest {}: {differ_ref} reference / {differ_table} table indices differ of {}, {} exceptions",
            name(h, w, k, s),
            golden.len(),
            tables.exception_count()
        );
        assert_eq!((differ_ref, differ_table), (0, 0), "{}", name(h, w, k, s));
    }
}

fn sample(img: &[f32], tap: &BilinearTap) -> f32 {
    (0..4)
        .filter(|&n| tap.idx[n] != OUTSIDE)
        .map(|n| img[tap.idx[n] as usize] * tap.weight[n])
        .sum()
}

#[test]
fn sphere_bilinear_matches_torch() {
    let sizes = [
        (8, 16, 1, 2),
        (32, 64, 3, 2),
        (16, 32, 3, 1),
        (64, 128, 3, 2),
        (17, 40, 3, 2),
    ];
    for &(h, w, k, s) in &sizes {
        let n = name(h, w, k, s);
        let (_, img) = load::<f32>(&format!("bilinear_{n}_img.npy"))
            .expect("run host-tests/reference/sphere_indices.py");
        let (_, golden) = load::<f32>(&format!("bilinear_{n}.npy")).unwrap();
        let rows = build_bilinear(h, w, k, s).unwrap();
        let decoded = decode_bilinear(h, w, k, s, &rows).unwrap();
        let exact = reference_bilinear(h, w, k, s);
        let per_image = decoded.len();
        assert_eq!(golden.len(), 2 * per_image);
        let (mut max_abs, mut max_abs_exact, mut max_val) = (0.0f32, 0.0f32, 0.0f32);
        let (mut err2, mut norm2) = (0.0f64, 0.0f64);
        for c in 0..2 {
            let im = &img[c * h * w..(c + 1) * h * w];
            for i in 0..per_image {
                let g = golden[c * per_image + i];
                let v = sample(im, &decoded[i]);
                let e = sample(im, &exact[i]);
                max_abs = max_abs.max((v - g).abs());
                max_abs_exact = max_abs_exact.max((e - g).abs());
                max_val = max_val.max(g.abs());
                err2 += f64::from(v - g).powi(2);
                norm2 += f64::from(g).powi(2);
            }
        }
        let rel = (err2 / norm2).sqrt();
        println!(
            "torch bilinear {n}: table max |diff| {max_abs:e} (exact emulation {max_abs_exact:e}), max |value| {max_val}, \
             relative L2 {rel:e}, max |diff| / max |value| {:e}",
            max_abs / max_val
        );
        // The exact f32 emulation is within a few ulps of torch. The table's
        // Q16 column offsets move x by up to 2^-17 px (plus the f32 grid's own
        // quantisation), so single values may differ by ~1.5e-5 of the value
        // range; over the whole output the relative (L2) error stays below 1e-5.
        assert!(
            max_abs_exact <= 1e-5 * max_val,
            "{n}: exact emulation max |diff| {max_abs_exact}"
        );
        assert!(rel < 1e-5, "{n}: relative L2 error {rel}");
        assert!(
            max_abs <= 5e-5 * max_val,
            "{n}: max |diff| {max_abs} vs max |value| {max_val}"
        );
    }
}
