//! Reading the inputs `embed` accepts: normalised `.npy` tensors, PNG/JPEG
//! images, `.npy` point arrays and KITTI `.bin` scans.

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use rand::seq::index::sample;
use rand::SeedableRng;

/// Per-channel mean of the reference's image normalisation (RGB).
pub const MEAN: [f32; 3] = [0.396197, 0.452953, 0.490031];
/// Per-channel standard deviation of the reference's image normalisation (RGB).
pub const STD: [f32; 3] = [0.315778, 0.343629, 0.369563];

/// Reads an `.npy` file of `T` values (e.g. `f32`, `u8`) with its shape.
pub fn read_npy<T: npyz::Deserialize>(path: &Path) -> Result<(Vec<usize>, Vec<T>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{}: not an .npy file", path.display()))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let data = npy.into_vec::<T>().with_context(|| {
        format!(
            "{}: expected {} data",
            path.display(),
            std::any::type_name::<T>()
        )
    })?;
    Ok((shape, data))
}

/// Reads an `.npy` file of f32 values with its shape.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    read_npy(path)
}

/// Writes `rows x cols` f32 values as an `.npy` file.
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    use npyz::WriterBuilder;
    let mut writer = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(&[rows as u64, cols as u64])
        .writer(std::io::BufWriter::new(file))
        .begin_nd()?;
    writer.extend(data.iter().copied())?;
    writer.finish()?;
    Ok(())
}

/// The reference's preprocessing of u8 RGB pixels (HWC) into the normalised
/// CHW float tensor: `(v / 255 - mean) / std` per channel, in f32.
pub fn normalize_rgb(rgb: &[u8], h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0.0; 3 * h * w];
    for (p, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * h * w + p] = (px[c] as f32 / 255.0 - MEAN[c]) / STD[c];
        }
    }
    out
}

/// The inverse of [`normalize_rgb`]: CHW normalised floats back to u8 RGB,
/// HWC (exact for tensors made from u8 pixels).
pub fn denormalize_rgb(chw: &[f32]) -> Vec<u8> {
    let plane = chw.len() / 3;
    let mut out = vec![0u8; chw.len()];
    for (p, px) in out.chunks_exact_mut(3).enumerate() {
        for c in 0..3 {
            px[c] = ((chw[c * plane + p] * STD[c] + MEAN[c]) * 255.0)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// One image as the network's input `[3][h][w]`: an `.npy` float32 tensor
/// already normalised, or a PNG/JPEG decoded, resized to `h x w` if needed
/// (bilinear) and normalised as the reference does.
pub fn load_image(path: &Path, h: usize, w: usize) -> Result<Vec<f32>> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"))
    {
        let (shape, data) = read_npy_f32(path)?;
        ensure!(
            shape == [3, h, w],
            "{}: expected a float32 tensor of shape [3, {h}, {w}], found {shape:?}",
            path.display()
        );
        return Ok(data);
    }
    let img = image::open(path)
        .with_context(|| format!("decoding image {}", path.display()))?
        .to_rgb8();
    let img = if img.dimensions() != (w as u32, h as u32) {
        eprintln!(
            "note: resizing {} from {}x{} to {w}x{h} (bilinear)",
            path.display(),
            img.width(),
            img.height()
        );
        image::imageops::resize(
            &img,
            w as u32,
            h as u32,
            image::imageops::FilterType::Triangle,
        )
    } else {
        img
    };
    Ok(normalize_rgb(img.as_raw(), h, w))
}

/// One point cloud of exactly `n` points `[n][3]`: an `.npy` float32 `[n, 3]`
/// array, or a KITTI `.bin` of float32 (x, y, z, intensity) records from which
/// a random subset of `n` is drawn without replacement with `seed` (intensity
/// dropped), as the reference's loader does.
pub fn load_points(path: &Path, n: usize, seed: u64) -> Result<Vec<f32>> {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"))
    {
        let (shape, data) = read_npy_f32(path)?;
        ensure!(
            shape == [n, 3],
            "{}: expected a float32 array of shape [{n}, 3], found {shape:?}",
            path.display()
        );
        return Ok(data);
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    ensure!(
        bytes.len() % 16 == 0,
        "{}: not a KITTI scan (length {} is not a multiple of 16 bytes)",
        path.display(),
        bytes.len()
    );
    let records: Vec<[f32; 3]> = bytes
        .chunks_exact(16)
        .map(|r| {
            std::array::from_fn(|i| {
                f32::from_le_bytes(r[4 * i..4 * i + 4].try_into().expect("4 bytes"))
            })
        })
        .collect();
    if records.len() < n {
        bail!(
            "{}: {} points, fewer than the model's {n}",
            path.display(),
            records.len()
        );
    }
    let chosen: Vec<usize> = if records.len() == n {
        (0..n).collect()
    } else {
        eprintln!(
            "{}: random subset of {n} of {} points, seed {seed}",
            path.display(),
            records.len()
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        sample(&mut rng, records.len(), n).into_vec()
    };
    Ok(chosen.iter().flat_map(|&i| records[i]).collect())
}
