//! Shared helpers of the golden tests: paths, golden file reading, error
//! metrics.

use std::path::{Path, PathBuf};

use anyhow::Result;

pub mod blob_edit;
pub mod firmware;

/// The conversion options of the golden checkpoints: 64 x 128 images, 512
/// points, the reference's normalisation.
pub const GOLDEN_OPTS: weights_tool::ImportOptions = weights_tool::ImportOptions {
    input_size: (64, 128),
    points: 512,
    no_attention: false,
    max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
    normalisation: weights_tool::io::inputs::REFERENCE_NORMALISATION,
};

/// The committed golden folder.
pub fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(name)
}

/// Reads an `.npy` file as f32 with its shape.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    weights_tool::io::inputs::read_npy(path)
}

/// Reads an `.npy` file of u8 with its shape.
pub fn read_u8(path: &Path) -> Result<(Vec<usize>, Vec<u8>)> {
    weights_tool::io::inputs::read_npy(path)
}

/// Euclidean distance.
pub fn distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// Euclidean norm.
pub fn norm(a: &[f32]) -> f32 {
    a.iter().map(|x| x * x).sum::<f32>().sqrt()
}

/// Agreement of computed descriptors with expected ones (both `[m][d]`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Agreement {
    /// Largest `||got - want|| / ||want||` over the inputs.
    pub max_rel_l2: f32,
    /// Largest `||got - want||` divided by the distance from `want` to the
    /// nearest other expected descriptor.
    pub max_rel_to_nearest: f32,
    /// Mean over inputs of the nearest-other distance divided by the norm
    /// (how distinct the inputs' descriptors are).
    pub separation: f32,
}

/// Compares `got` with `want`, both `m` descriptors of `d` floats.
pub fn agreement(got: &[f32], want: &[f32], d: usize) -> Agreement {
    let want: Vec<&[f32]> = want.chunks_exact(d).collect();
    let mut a = Agreement::default();
    for (i, (g, w)) in got.chunks_exact(d).zip(&want).enumerate() {
        let err = distance(g, w);
        let nearest = want
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, o)| distance(w, o))
            .fold(f32::INFINITY, f32::min);
        a.max_rel_l2 = a.max_rel_l2.max(err / norm(w));
        a.max_rel_to_nearest = a.max_rel_to_nearest.max(err / nearest);
        a.separation += nearest / norm(w) / want.len() as f32;
    }
    a
}

/// The folder of the on-demand paper-size set (`generate.py --paper --out
/// DIR`): `$PANOLOC_PAPER_DIR`, or `target/paper` in the workspace.
pub fn paper_dir() -> PathBuf {
    std::env::var_os("PANOLOC_PAPER_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/paper"))
}

/// Normalised image inputs `[3][h][w]` from a u8 `[m, h, w, 3]` `.npy` file.
pub fn image_inputs(path: &Path) -> Result<Vec<Vec<f32>>> {
    let (shape, rgb) = read_u8(path)?;
    let [m, h, w, 3] = shape[..] else {
        anyhow::bail!("{}: shape {shape:?} is not [m, h, w, 3]", path.display())
    };
    Ok((0..m)
        .map(|i| {
            weights_tool::io::inputs::normalize_rgb(
                &rgb[i * h * w * 3..(i + 1) * h * w * 3],
                h,
                w,
                &weights_tool::io::inputs::REFERENCE_NORMALISATION,
            )
        })
        .collect())
}

/// Point inputs `[n][3]` from an f32 `[m, n, 3]` `.npy` file.
pub fn point_inputs(path: &Path) -> Result<Vec<Vec<f32>>> {
    let (shape, data) = read_f32(path)?;
    let [_, n, 3] = shape[..] else {
        anyhow::bail!("{}: shape {shape:?} is not [m, n, 3]", path.display())
    };
    Ok(data.chunks_exact(n * 3).map(<[f32]>::to_vec).collect())
}
