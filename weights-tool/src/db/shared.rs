//! What the `db` commands share: a model blob loaded for embedding data-set
//! inputs, the positive radius, database entries of pose rows, and the query
//! rows a database shares.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Result};
use indicatif::{ProgressBar, ProgressStyle};
use panoloc::Branch;

use crate::db::blob::DatabaseEntries;
use crate::db::dataset::{self, Pose};
use crate::io::inputs;
use crate::{embed_all, AlignedBytes, EmbedOptions};

/// Inputs embedded per batch (bounds the memory of loaded inputs).
const BATCH: usize = 128;

/// The default positive radius when neither `--radius` nor `world.json`
/// gives one (the reference's 20 m).
pub const DEFAULT_RADIUS_M: f32 = 20.0;

/// A model blob loaded for embedding.
pub struct Embedder {
    blob: AlignedBytes,
    /// Branch of the model.
    pub branch: Branch,
    /// Image `[H, W]` or point count in `[N, 0]`.
    pub size: [usize; 2],
    /// Descriptor length.
    pub dim: usize,
    /// The normalisation images are prepared with (the blob's).
    pub normalisation: panoloc::format::Normalisation,
}

impl Embedder {
    /// Reads and validates the model blob at `path`.
    pub fn open(path: &Path) -> Result<Self> {
        let blob = AlignedBytes::read(path)?;
        let model = blob
            .model()
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        let h = *model.header();
        let size = match h.branch {
            Branch::Image => [h.input_dims[1], h.input_dims[2]],
            Branch::Points => [h.input_dims[0], 0],
        };
        let dim = model.descriptor_len();
        let normalisation = inputs::blob_normalisation(&model);
        Ok(Embedder {
            branch: h.branch,
            size,
            dim,
            normalisation,
            blob,
        })
    }

    fn load(&self, path: &Path) -> Result<Vec<f32>> {
        match self.branch {
            Branch::Image => {
                inputs::load_image(path, self.size[0], self.size[1], &self.normalisation)
            }
            Branch::Points => inputs::load_points(path, self.size[0], 0),
        }
    }

    /// Embeds the inputs at `paths`, in batches, with a progress bar
    /// labelled `what`; returns `paths.len() * dim` values.
    pub fn embed_paths(&self, paths: &[PathBuf], what: &str) -> Result<Vec<f32>> {
        let bar = ProgressBar::new(paths.len() as u64).with_style(
            ProgressStyle::with_template(&format!("{what} {{bar:30}} {{pos}}/{{len}} ({{eta}})"))
                .expect("valid template"),
        );
        let mut out = Vec::with_capacity(paths.len() * self.dim);
        for batch in paths.chunks(BATCH) {
            let tensors = batch
                .iter()
                .map(|p| self.load(p))
                .collect::<Result<Vec<_>>>()?;
            out.extend(embed_all(&self.blob, &tensors, &EmbedOptions::default())?);
            bar.inc(batch.len() as u64);
        }
        bar.finish_and_clear();
        Ok(out)
    }
}

/// The radius: `--radius`, else `world.json` in `dir`, else 20 m.
pub fn radius_for(explicit: Option<f32>, dir: Option<&Path>) -> Result<f32> {
    if let Some(r) = explicit {
        ensure!(r.is_finite() && r > 0.0, "--radius must be positive");
        return Ok(r);
    }
    if let Some(dir) = dir {
        if let Some(r) = dataset::world_radius(dir)? {
            return Ok(r);
        }
    }
    Ok(DEFAULT_RADIUS_M)
}

/// The database entries of `rows` with `descriptors` (`rows.len() * dim`).
pub fn entries_of(rows: &[&Pose], descriptors: Vec<f32>, dim: usize) -> DatabaseEntries {
    DatabaseEntries {
        dim,
        descriptors,
        place_ids: rows.iter().map(|p| p.id).collect(),
        positions: rows.iter().map(|p| [p.x, p.y]).collect(),
        headings: Some(rows.iter().map(|p| p.heading).collect()),
    }
}

/// Query rows that are database rows too (the same id; ids are unique in
/// `poses.csv`), described for a warning; `None` if there are none.
pub fn shared_rows(queries: &[&Pose], map: &[&Pose]) -> Option<String> {
    let in_map: std::collections::HashSet<u32> = map.iter().map(|p| p.id).collect();
    let shared: Vec<u32> = queries
        .iter()
        .map(|q| q.id)
        .filter(|id| in_map.contains(id))
        .collect();
    match shared.len() {
        0 => None,
        n if n == queries.len() => Some("every query row is also a database row".into()),
        n => {
            let ids: Vec<String> = shared.iter().take(5).map(u32::to_string).collect();
            let more = if n > 5 { ", ..." } else { "" };
            Some(format!(
                "{n} of {} query rows are also database rows (ids {}{more})",
                queries.len(),
                ids.join(", ")
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(id: u32, traversal: &str, split: &str) -> Pose {
        Pose {
            id,
            x: id as f32,
            y: 0.0,
            heading: 0.0,
            traversal: traversal.into(),
            split: split.into(),
            odometry_m: None,
        }
    }

    #[test]
    fn shared_rows_are_query_ids_in_the_database() {
        let poses: Vec<Pose> = (0..4)
            .map(|i| pose(i, "map", "test"))
            .chain((10..17).map(|i| pose(i, "query", "test")))
            .chain([pose(20, "map", "train")])
            .collect();
        let sel = |t, s| dataset::select(&poses, t, s);
        assert_eq!(
            shared_rows(&sel("query", "test"), &sel("map", "test")),
            None
        );
        assert_eq!(shared_rows(&sel("map", "test"), &sel("map", "train")), None);
        let every = Some("every query row is also a database row".to_string());
        assert_eq!(shared_rows(&sel("map", "test"), &sel("map", "test")), every);
        assert_eq!(shared_rows(&sel("map", "test"), &sel("map", "all")), every);
        assert_eq!(shared_rows(&sel("query", "all"), &sel("q*", "test")), every);
        assert_eq!(
            shared_rows(&sel("map", "all"), &sel("map", "train")).as_deref(),
            Some("1 of 5 query rows are also database rows (ids 20)")
        );
        assert_eq!(
            shared_rows(&sel("query,map", "test"), &sel("*", "test")),
            every
        );
        assert_eq!(
            shared_rows(&sel("*", "all"), &sel("query", "test")).as_deref(),
            Some("7 of 12 query rows are also database rows (ids 10, 11, 12, 13, 14, ...)")
        );
    }
}
