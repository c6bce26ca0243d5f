//! The main job on the bundled data, end to end: convert the bundled reference
//! checkpoints (an AE-Spherical image model and an AE-PointNetVLAD point model,
//! small widths, 64 x 128 images, 512 points) into blobs, load them with the
//! no_std `panoloc` core, embed the bundled 360 images and point clouds, and
//! print the descriptors.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Result};
use panoloc::format::Precision;
use weights_tool::{convert, AlignedBytes, ImportOptions};

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../host-tests/golden")
        .join(name)
}

fn embed_and_print(checkpoint: &str, inputs: &[Vec<f32>], what: &str) -> Result<()> {
    let opts = ImportOptions {
        input_size: (64, 128),
        points: 512,
        no_attention: false,
        max_memory: weights_tool::import::DEFAULT_MAX_MEMORY,
    };
    let (blob, stats, variant) = convert(&golden(checkpoint), &opts, Precision::F32)?;
    let blob = AlignedBytes::new(&blob);
    let model = panoloc::Model::from_blob(blob.bytes()).map_err(|e| anyhow!("{e}"))?;
    println!(
        "{checkpoint}: {} -> blob of {} bytes, arena {} bytes, descriptor {} floats",
        variant.name(),
        stats.blob_bytes,
        model.arena_bytes(),
        model.descriptor_len()
    );
    let mut arena = vec![0u8; model.arena_bytes()];
    let mut desc = vec![0.0; model.descriptor_len()];
    for (i, input) in inputs.iter().enumerate() {
        match model.header().branch {
            panoloc::Branch::Image => model.embed_image(input, &mut arena, &mut desc),
            panoloc::Branch::Points => model.embed_points(input, &mut arena, &mut desc),
        }
        .map_err(|e| anyhow!("{e}"))?;
        let norm = desc.iter().map(|v| v * v).sum::<f32>().sqrt();
        let head: Vec<String> = desc.iter().take(6).map(|v| format!("{v:+.4}")).collect();
        println!("  {what} {i:2}: norm {norm:.4}  [{}, ...]", head.join(", "));
    }
    Ok(())
}

fn main() -> Result<()> {
    let images = host_inputs::images()?;
    let clouds = host_inputs::clouds()?;
    embed_and_print("image_ae_spherical.pth.tar", &images, "image")?;
    embed_and_print("point_ae.ckpt", &clouds, "cloud")?;
    Ok(())
}

/// Reading the bundled inputs.
mod host_inputs {
    use super::*;
    use weights_tool::inputs::{normalize_rgb, read_npy};

    /// The bundled 360 images (`images.npy`, u8 RGB `[m, h, w, 3]`),
    /// normalised as the reference does.
    pub fn images() -> Result<Vec<Vec<f32>>> {
        let (shape, rgb) = read_npy::<u8>(&golden("images.npy"))?;
        let (h, w) = (shape[1], shape[2]);
        Ok(rgb
            .chunks_exact(h * w * 3)
            .map(|px| normalize_rgb(px, h, w))
            .collect())
    }

    /// The bundled point clouds (`points.npy`, f32 `[m, n, 3]`).
    pub fn clouds() -> Result<Vec<Vec<f32>>> {
        let (shape, data) = read_npy::<f32>(&golden("points.npy"))?;
        Ok(data
            .chunks_exact(shape[1] * 3)
            .map(<[f32]>::to_vec)
            .collect())
    }
}
