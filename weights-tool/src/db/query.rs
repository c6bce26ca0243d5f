//! `db query`: the nearest database entries of each input.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Result};
use panoloc::Database;
use serde::Serialize;

use super::shared::Embedder;
use crate::db::recall;
use crate::AlignedBytes;

/// One result of `db query`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct QueryHit {
    /// Rank, 0 = nearest.
    pub rank: usize,
    /// Entry index.
    pub index: usize,
    /// Place id.
    pub place_id: u32,
    /// Position `[x, y]`, metres.
    pub position: [f32; 2],
    /// Squared Euclidean distance.
    pub distance: f32,
    /// Confidence in `[0, 1]` (see `panoloc::database`).
    pub confidence: f32,
}

/// The results of one input of `db query`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct QueryResult {
    /// The input file.
    pub input: String,
    /// Nearest first.
    pub hits: Vec<QueryHit>,
}

/// `db query`: the `k` nearest entries of `db_blob` for each input, with
/// confidences for the database's radius computed from these `k` candidates
/// (from the whole re-ranked shortlist of `max(k, REFINE_SHORTLIST)` for
/// int8-refine storage), as `Database::top_k` with `K = k` does on a device.
pub fn query(
    model: &Path,
    db_blob: &AlignedBytes,
    paths: &[PathBuf],
    k: usize,
) -> Result<Vec<QueryResult>> {
    let model = Embedder::open(model)?;
    let db = Database::from_blob(db_blob.bytes()).map_err(|e| anyhow!("invalid database: {e}"))?;
    ensure!(
        model.dim == db.dim(),
        "the model's descriptors have {} values, the database's {}",
        model.dim,
        db.dim()
    );
    let desc = model.embed_paths(paths, "embedding queries")?;
    let mut results = Vec::new();
    for (path, q) in paths.iter().zip(desc.chunks_exact(model.dim)) {
        let best = recall::nearest(&db, q, recall::candidates(&db, k))?;
        let exhaustive = best.len() == db.len();
        let hits = best
            .iter()
            .take(k)
            .enumerate()
            .map(|(rank, &(index, distance))| {
                let e = db.entry(index).map_err(|e| anyhow!("{e}"))?;
                Ok(QueryHit {
                    rank,
                    index,
                    place_id: e.place_id,
                    position: e.position,
                    distance,
                    confidence: db.confidence(&best, rank, db.radius(), exhaustive),
                })
            })
            .collect::<Result<_>>()?;
        results.push(QueryResult {
            input: path.display().to_string(),
            hits,
        });
    }
    Ok(results)
}

/// The text `db query` prints.
pub fn render_query(results: &[QueryResult]) -> String {
    let mut s = String::new();
    for r in results {
        s += &format!("{}\n", r.input);
        s += &format!(
            "  {:>4} {:>8} {:>8} {:>10} {:>10} {:>12} {:>10}\n",
            "rank", "entry", "place", "x", "y", "distance", "confidence"
        );
        for h in &r.hits {
            s += &format!(
                "  {:>4} {:>8} {:>8} {:>10.2} {:>10.2} {:>12.6} {:>10.4}\n",
                h.rank, h.index, h.place_id, h.position[0], h.position[1], h.distance, h.confidence
            );
        }
    }
    s
}
