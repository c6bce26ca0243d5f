//! Reading the inputs `embed` accepts: normalised `.npy` tensors, PNG/JPEG
//! images, `.npy` point arrays and KITTI `.bin` scans.

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use rand::seq::index::sample;
use rand::SeedableRng;

use panoloc::format::Normalisation;

use crate::io::limited_read::{read_limited, MAX_ARRAY_BYTES, MAX_IMAGE_BYTES, MAX_SUBMAP_BYTES};

/// The reference's image normalisation (its `mean_std.txt`, computed from its
/// training images): the default of `convert --mean/--std`, and what blobs
/// older than format version 3, which do not record theirs, are taken to use.
pub const REFERENCE_NORMALISATION: Normalisation = Normalisation {
    mean: [0.396197, 0.452953, 0.490031],
    std: [0.315778, 0.343629, 0.369563],
};

/// The normalisation with which to prepare the images of `model`: the one it
/// records, or for an image blob older than format version 3 (which records
/// none) the reference's, with a warning.
pub fn blob_normalisation(model: &panoloc::Model) -> Normalisation {
    match model.normalisation() {
        Some(n) => n,
        None => {
            if model.header().branch == panoloc::Branch::Image {
                eprintln!(
                    "warning: this format v{} image blob does not record its normalisation; \
                     using the reference's (reconvert it to store the one it was trained with)",
                    model.header().version
                );
            }
            REFERENCE_NORMALISATION
        }
    }
}

/// Reads an `.npy` file of `T` values (e.g. `f32`, `u8`) with its shape, in
/// row-major (C) order: a Fortran-order file is transposed on reading. The
/// file may have at most [`MAX_ARRAY_BYTES`] bytes.
pub fn read_npy<T: npyz::Deserialize + Copy>(path: &Path) -> Result<(Vec<usize>, Vec<T>)> {
    let bytes = read_limited(path, MAX_ARRAY_BYTES)?;
    npy_from_bytes(&bytes).with_context(|| format!("{}", path.display()))
}

/// [`read_npy`] of bytes in memory.
pub fn npy_from_bytes<T: npyz::Deserialize + Copy>(bytes: &[u8]) -> Result<(Vec<usize>, Vec<T>)> {
    let npy = npyz::NpyFile::new(bytes).context("not an .npy file")?;
    let shape = npy
        .shape()
        .iter()
        .map(|&d| usize::try_from(d))
        .collect::<Result<Vec<usize>, _>>()
        .context("an .npy dimension exceeds the address space")?;
    let numel = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .with_context(|| format!("shape {shape:?} overflows"))?;
    let fortran = npy.order() == npyz::Order::Fortran;
    let dtype = npy.dtype();
    let data = npy.into_vec::<T>().with_context(|| {
        format!(
            "expected {} data, found {}",
            std::any::type_name::<T>(),
            dtype.descr()
        )
    })?;
    ensure!(
        data.len() == numel,
        "{} values for shape {shape:?}",
        data.len()
    );
    Ok(if fortran {
        (shape.clone(), fortran_to_c(&data, &shape))
    } else {
        (shape, data)
    })
}

/// Reorders `data` laid out in Fortran order (first index fastest) of
/// `shape` into C order (last index fastest).
fn fortran_to_c<T: Copy>(data: &[T], shape: &[usize]) -> Vec<T> {
    if shape.len() < 2 || data.is_empty() {
        return data.to_vec();
    }
    // Fortran strides in elements: stride[0] = 1, stride[i] = stride[i-1] * shape[i-1].
    let mut stride = vec![1usize; shape.len()];
    for i in 1..shape.len() {
        stride[i] = stride[i - 1] * shape[i - 1];
    }
    let mut idx = vec![0usize; shape.len()];
    let mut out = Vec::with_capacity(data.len());
    for _ in 0..data.len() {
        out.push(data[idx.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>()]);
        // Advance the C-order index: the last dimension fastest.
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            if idx[d] < shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

/// Reads an `.npy` file of f32 values with its shape.
pub fn read_npy_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    read_npy(path)
}

/// `rows x cols` f32 values as the bytes of an `.npy` file.
pub fn npy_f32_bytes(rows: usize, cols: usize, data: &[f32]) -> Result<Vec<u8>> {
    use npyz::WriterBuilder;
    let mut bytes = Vec::new();
    let mut writer = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(&[rows as u64, cols as u64])
        .writer(std::io::Cursor::new(&mut bytes))
        .begin_nd()?;
    writer.extend(data.iter().copied())?;
    writer.finish()?;
    Ok(bytes)
}

/// Writes `rows x cols` f32 values as an `.npy` file (atomically: see
/// [`crate::io::atomic_output`]).
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> Result<()> {
    let mut out = crate::io::atomic_output::Outputs::new(&[]);
    out.add(path, npy_f32_bytes(rows, cols, data)?)?;
    out.commit()
}

/// Fails naming `path` and the first element that is NaN or infinite.
pub fn ensure_finite(path: &Path, data: &[f32]) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        bail!(
            "{}: element {i} is {} (inputs must be finite)",
            path.display(),
            data[i]
        );
    }
    Ok(())
}

fn has_ext(path: &Path, exts: &[&str]) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| exts.iter().any(|x| e.eq_ignore_ascii_case(x)))
}

/// What an image blob accepts, for error messages.
pub const IMAGE_INPUTS: &str = "this is an image blob; it takes .npy float32 [3, H, W] or \
    [B, 3, H, W] (normalised), .npy u8 [H, W, 3] or [B, H, W, 3] (RGB), or PNG/JPEG files";
/// What a point blob accepts, for error messages.
pub const POINT_INPUTS: &str = "this is a point blob; it takes .npy float32 [N, 3] or \
    [B, N, 3] (metres), or KITTI .bin scans";

/// The reference's preprocessing of u8 RGB pixels (HWC) into the normalised
/// CHW float tensor: `(v / 255 - mean) / std` per channel with `norm`, in
/// f32 (as `panoloc` does for a float blob given u8 pixels).
pub fn normalize_rgb(rgb: &[u8], h: usize, w: usize, norm: &Normalisation) -> Vec<f32> {
    let mut out = vec![0.0; 3 * h * w];
    for (p, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * h * w + p] = norm.apply(px[c], c);
        }
    }
    out
}

/// The inverse of [`normalize_rgb`] with `norm`: CHW normalised floats back
/// to u8 RGB, HWC (exact for tensors made from u8 pixels with `norm`).
pub fn denormalize_rgb(chw: &[f32], norm: &Normalisation) -> Vec<u8> {
    let plane = chw.len() / 3;
    let mut out = vec![0u8; chw.len()];
    for (p, px) in out.chunks_exact_mut(3).enumerate() {
        for c in 0..3 {
            px[c] = ((chw[c * plane + p] * norm.std[c] + norm.mean[c]) * 255.0)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// The images of `path` as network inputs `[3][h][w]`: an `.npy` float32
/// tensor `[3, h, w]` or batch `[B, 3, h, w]` already normalised, an `.npy`
/// u8 RGB image `[h, w, 3]` or batch `[B, h, w, 3]`, or a PNG/JPEG file
/// (decoded strictly, resized to `h x w` with a warning if needed, bilinear).
/// u8 pixels are normalised with `norm` (`.npy` float tensors are taken as
/// normalised already). Files are limited to [`MAX_ARRAY_BYTES`] (`.npy`)
/// and [`MAX_IMAGE_BYTES`] (PNG/JPEG).
pub fn load_images(path: &Path, h: usize, w: usize, norm: &Normalisation) -> Result<Vec<Vec<f32>>> {
    if has_ext(path, &["npy"]) {
        let bytes = read_limited(path, MAX_ARRAY_BYTES)?;
        let is_u8 = npyz::NpyFile::new(&bytes[..])
            .with_context(|| format!("{}: not an .npy file", path.display()))?
            .dtype()
            .descr()
            .contains("u1");
        if is_u8 {
            let (shape, data) =
                npy_from_bytes::<u8>(&bytes).with_context(|| format!("{}", path.display()))?;
            let batch = match shape.as_slice() {
                [a, b, 3] if [*a, *b] == [h, w] => 1,
                [n, a, b, 3] if [*a, *b] == [h, w] => *n,
                _ => bail!(
                    "{}: expected u8 RGB of shape [{h}, {w}, 3] or [B, {h}, {w}, 3], found \
                     {shape:?} ({IMAGE_INPUTS})",
                    path.display()
                ),
            };
            let per = 3 * h * w;
            return Ok((0..batch)
                .map(|i| normalize_rgb(&data[i * per..(i + 1) * per], h, w, norm))
                .collect());
        }
        let (shape, data) =
            npy_from_bytes::<f32>(&bytes).with_context(|| format!("{}", path.display()))?;
        let batch = match shape.as_slice() {
            [3, a, b] if [*a, *b] == [h, w] => 1,
            [n, 3, a, b] if [*a, *b] == [h, w] => *n,
            _ => bail!(
                "{}: expected a float32 tensor of shape [3, {h}, {w}] or [B, 3, {h}, {w}], \
                 found {shape:?} ({IMAGE_INPUTS})",
                path.display()
            ),
        };
        ensure_finite(path, &data)?;
        let per = 3 * h * w;
        return Ok(data
            .chunks_exact(per)
            .take(batch)
            .map(<[f32]>::to_vec)
            .collect());
    }
    ensure!(
        has_ext(path, &["png", "jpg", "jpeg"]),
        "{}: unknown input type ({IMAGE_INPUTS})",
        path.display()
    );
    let bytes = read_limited(path, MAX_IMAGE_BYTES)?;
    let img =
        decode_strict(&bytes).with_context(|| format!("decoding image {}", path.display()))?;
    let img = if img.dimensions() != (w as u32, h as u32) {
        eprintln!(
            "warning: resizing {} from {}x{} to {w}x{h} (bilinear): the blob was converted \
             for {h}x{w} inputs (HxW)",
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
    Ok(vec![normalize_rgb(img.as_raw(), h, w, norm)])
}

/// Decodes a PNG or JPEG, failing on truncated or corrupt data instead of
/// returning a partly decoded picture: JPEGs are first checked by a strict
/// decoder (missing markers, bad entropy data and early ends are errors), PNG
/// chunk CRCs and the zlib stream are checked by the `png` decoder.
pub fn decode_strict(bytes: &[u8]) -> Result<image::RgbImage> {
    let format = image::guess_format(bytes).context("unknown image format")?;
    if format == image::ImageFormat::Jpeg {
        let options = zune_core::options::DecoderOptions::default().set_strict_mode(true);
        let mut strict = zune_jpeg::JpegDecoder::new_with_options(
            zune_core::bytestream::ZCursor::new(bytes),
            options,
        );
        strict
            .decode()
            .map_err(|e| anyhow::anyhow!("corrupt or truncated JPEG: {e:?}"))?;
        check_jpeg_segments(bytes)?;
    }
    Ok(image::load_from_memory_with_format(bytes, format)?.to_rgb8())
}

/// Walks the marker segments of a JPEG: every segment must fit the file and
/// the file must end with the end-of-image marker right after the last scan
/// (a truncated file has none; a damaged one has it too early, with data
/// after it). JPEG has no checksum: damage inside entropy-coded data that
/// keeps the stream decodable cannot be detected.
fn check_jpeg_segments(b: &[u8]) -> Result<()> {
    ensure!(
        b.starts_with(&[0xFF, 0xD8]),
        "not a JPEG (no start-of-image marker)"
    );
    let mut i = 2;
    loop {
        ensure!(
            i + 1 < b.len(),
            "truncated JPEG: the file ends at byte {} without an end-of-image marker",
            b.len()
        );
        ensure!(b[i] == 0xFF, "corrupt JPEG: no marker at byte {i}");
        let marker = b[i + 1];
        match marker {
            0xFF => i += 1,
            0xD9 => {
                let rest = &b[i + 2..];
                ensure!(
                    rest.iter().all(|&x| x == 0),
                    "corrupt JPEG: {} bytes after the end-of-image marker at byte {i} (a \
                     damaged scan, or data appended to the image)",
                    rest.len()
                );
                return Ok(());
            }
            0x01 | 0xD0..=0xD7 => i += 2,
            _ => {
                ensure!(i + 3 < b.len(), "truncated JPEG at byte {i}");
                let len = usize::from(u16::from_be_bytes([b[i + 2], b[i + 3]]));
                ensure!(len >= 2, "corrupt JPEG: segment length {len} at byte {i}");
                i += 2 + len;
                ensure!(i <= b.len(), "truncated JPEG: a segment runs past the end");
                if marker == 0xDA {
                    // Entropy-coded data: up to the next marker other than a
                    // stuffed 0xFF00 or a restart marker.
                    while i + 1 < b.len()
                        && (b[i] != 0xFF || matches!(b[i + 1], 0x00 | 0xD0..=0xD7))
                    {
                        i += 1;
                    }
                }
            }
        }
    }
}

/// One image as the network's input `[3][h][w]` (see [`load_images`]; the
/// file must hold exactly one).
pub fn load_image(path: &Path, h: usize, w: usize, norm: &Normalisation) -> Result<Vec<f32>> {
    let mut images = load_images(path, h, w, norm)?;
    ensure!(
        images.len() == 1,
        "{}: holds {} images, expected one",
        path.display(),
        images.len()
    );
    Ok(images.remove(0))
}

/// The point clouds of `path`, each of exactly `n` points `[n][3]`: an `.npy`
/// float32 `[n, 3]` array or batch `[B, n, 3]`, or a KITTI `.bin` of float32
/// (x, y, z, intensity) records from which a random subset of `n` is drawn
/// without replacement with `seed` (intensity dropped), as the reference's
/// loader does. Other extensions are refused: any file whose length is a
/// multiple of 16 would otherwise pass for a scan. Files are limited to
/// [`MAX_ARRAY_BYTES`] (`.npy`) and [`MAX_SUBMAP_BYTES`] (`.bin`).
pub fn load_clouds(path: &Path, n: usize, seed: u64) -> Result<Vec<Vec<f32>>> {
    if has_ext(path, &["npy"]) {
        let (shape, data) =
            read_npy_f32(path).map_err(|e| anyhow::anyhow!("{e:#} ({POINT_INPUTS})"))?;
        let batch = match shape.as_slice() {
            [a, 3] if *a == n => 1,
            [b, a, 3] if *a == n => *b,
            _ => bail!(
                "{}: expected a float32 array of shape [{n}, 3] or [B, {n}, 3], found {shape:?} \
                 ({POINT_INPUTS})",
                path.display()
            ),
        };
        ensure_finite(path, &data)?;
        return Ok(data
            .chunks_exact(3 * n)
            .take(batch)
            .map(<[f32]>::to_vec)
            .collect());
    }
    ensure!(
        has_ext(path, &["bin"]),
        "{}: unknown input type ({POINT_INPUTS})",
        path.display()
    );
    let bytes = read_limited(path, MAX_SUBMAP_BYTES)?;
    let (cloud, total) = kitti_from_bytes(path, &bytes, n, seed)?;
    if total > n {
        eprintln!(
            "{}: random subset of {n} of {total} points, seed {seed}",
            path.display()
        );
    }
    Ok(vec![cloud])
}

/// A KITTI scan in memory (see [`load_clouds`]): float32 (x, y, z, intensity)
/// records, a random subset of `n` of them drawn with `seed`; `path` names
/// the file in messages. Returns the cloud `[n][3]` and the scan's number
/// of points.
pub fn kitti_from_bytes(
    path: &Path,
    bytes: &[u8],
    n: usize,
    seed: u64,
) -> Result<(Vec<f32>, usize)> {
    ensure!(
        bytes.len().is_multiple_of(16),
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
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        sample(&mut rng, records.len(), n).into_vec()
    };
    let cloud: Vec<f32> = chosen.iter().flat_map(|&i| records[i]).collect();
    ensure_finite(path, &cloud)?;
    Ok((cloud, records.len()))
}

/// One point cloud of exactly `n` points (see [`load_clouds`]; the file must
/// hold exactly one).
pub fn load_points(path: &Path, n: usize, seed: u64) -> Result<Vec<f32>> {
    let mut clouds = load_clouds(path, n, seed)?;
    ensure!(
        clouds.len() == 1,
        "{}: holds {} clouds, expected one",
        path.display(),
        clouds.len()
    );
    Ok(clouds.remove(0))
}
