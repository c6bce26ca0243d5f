//! `db build`: a database blob of the sub-maps of chosen `poses.csv` rows.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Result};
use panoloc::format::database::Storage;
use panoloc::Branch;

use super::shared::{entries_of, radius_for, Embedder};
use crate::db::blob::build_blob;
use crate::db::dataset;
use crate::io::atomic_output::Outputs;
use crate::AlignedBytes;

/// Options of `db build`.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// The point-cloud model blob.
    pub model: PathBuf,
    /// Directory of `<id>.bin` sub-maps.
    pub submaps: PathBuf,
    /// `poses.csv`.
    pub poses: PathBuf,
    /// Descriptor storage.
    pub storage: Storage,
    /// Traversal whose rows make the database.
    pub traversal: String,
    /// Split (`test`, `train` or `all`).
    pub split: String,
    /// Positive radius (else `world.json` beside `poses.csv`, else 20 m).
    pub radius: Option<f32>,
    /// Where to write the database.
    pub output: PathBuf,
}

/// `db build`: embeds the selected sub-maps and writes the database blob to
/// `opts.output` atomically (see [`crate::io::atomic_output`]), which must not be one
/// of the files read: the model, `poses.csv`, a sub-map or `world.json`.
/// Returns the blob.
pub fn build(opts: &BuildOptions) -> Result<AlignedBytes> {
    let model = Embedder::open(&opts.model)?;
    ensure!(
        model.branch == Branch::Points,
        "{}: db build embeds sub-maps and needs a point-cloud model blob",
        opts.model.display()
    );
    let poses = dataset::read_poses(&opts.poses)?;
    let rows = dataset::select(&poses, &opts.traversal, &opts.split);
    ensure!(
        !rows.is_empty(),
        "{}: no rows of traversal `{}` in split `{}`",
        opts.poses.display(),
        opts.traversal,
        opts.split
    );
    let paths: Vec<PathBuf> = rows
        .iter()
        .map(|p| dataset::submap_path(&opts.submaps, p.id))
        .collect();
    let world = opts
        .poses
        .parent()
        .map(dataset::world_path)
        .filter(|w| opts.radius.is_none() && w.exists());
    let mut read: Vec<&Path> = vec![&opts.model, &opts.poses];
    read.extend(world.as_deref());
    read.extend(paths.iter().map(PathBuf::as_path));
    let mut outputs = Outputs::new(&read);
    // Refused before the embedding, not after it.
    outputs.check(&opts.output)?;
    let desc = model.embed_paths(&paths, "embedding sub-maps")?;
    let radius = radius_for(opts.radius, opts.poses.parent())?;
    let blob = build_blob(&entries_of(&rows, desc, model.dim), opts.storage, radius)?;
    outputs.add(&opts.output, blob.bytes())?;
    outputs.commit()?;
    Ok(blob)
}
