//! Database blobs on the host: building one in memory from descriptors
//! (with `panoloc`'s writer, so the layout is defined once, in
//! `panoloc::format::database`) and describing one for `db inspect`.

use anyhow::{anyhow, ensure, Result};
use panoloc::format::database::{self, Entries, Storage};
use panoloc::Database;
use serde::Serialize;

use crate::AlignedBytes;

/// The entries of a database to build.
#[derive(Clone, Debug, Default)]
pub struct DatabaseEntries {
    /// Descriptor length.
    pub dim: usize,
    /// `N * dim` descriptor values, entry-major.
    pub descriptors: Vec<f32>,
    /// One place id per entry.
    pub place_ids: Vec<u32>,
    /// One position `[x, y]` (metres) per entry.
    pub positions: Vec<[f32; 2]>,
    /// One heading (radians) per entry, or none.
    pub headings: Option<Vec<f32>>,
}

/// Builds a database blob in (cache-line aligned) memory with `storage`
/// and positive `radius` (metres).
pub fn build_blob(
    entries: &DatabaseEntries,
    storage: Storage,
    radius: f32,
) -> Result<AlignedBytes> {
    ensure!(
        !entries.place_ids.is_empty(),
        "a database needs at least one entry"
    );
    let positions: Vec<f32> = entries.positions.iter().flatten().copied().collect();
    let e = Entries {
        dim: entries.dim,
        descriptors: &entries.descriptors,
        place_ids: &entries.place_ids,
        positions: &positions,
        headings: entries.headings.as_deref(),
        radius,
    };
    let err = |e: panoloc::Error| {
        anyhow!(
            "cannot write the database ({e}): {} entries of {} values, {} descriptor values, {} positions, radius {radius}",
            entries.place_ids.len(),
            entries.dim,
            entries.descriptors.len(),
            entries.positions.len()
        )
    };
    let len = database::blob_bytes(&e, storage).map_err(err)?;
    let mut blob = AlignedBytes::zeroed(len);
    let written = database::write(&e, storage, blob.bytes_mut()).map_err(err)?;
    ensure!(
        written == len,
        "database writer wrote {written} of {len} bytes"
    );
    Ok(blob)
}

/// What `db inspect` reports.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DatabaseReport {
    /// Format version.
    pub version: u32,
    /// Number of entries.
    pub entries: usize,
    /// Descriptor length.
    pub dim: usize,
    /// `f32`, `f16`, `int8` or `int8-refine`.
    pub precision: String,
    /// The shortlist `R` an int8-refine search re-ranks (`max(k, R)`
    /// entries), else none.
    pub refine_shortlist: Option<usize>,
    /// Whether entries carry headings.
    pub headings: bool,
    /// The positive radius (metres).
    pub radius_m: f32,
    /// Bytes per entry (descriptor, scale, id, position, heading).
    pub bytes_per_entry: usize,
    /// Bytes of the whole blob.
    pub total_bytes: usize,
    /// Smallest and largest place id.
    pub place_id_range: [u32; 2],
    /// Smallest and largest x (metres).
    pub x_range: [f32; 2],
    /// Smallest and largest y (metres).
    pub y_range: [f32; 2],
}

/// The name of a storage as the CLI spells it.
pub fn storage_name(storage: Storage) -> &'static str {
    match storage {
        Storage::F32 => "f32",
        Storage::F16 => "f16",
        Storage::I8 => "int8",
        Storage::I8Refine => "int8-refine",
    }
}

/// Validates a database blob and describes it.
pub fn inspect(bytes: &[u8]) -> Result<DatabaseReport> {
    let db = Database::from_blob(bytes).map_err(|e| anyhow!("invalid database: {e}"))?;
    let h = *db.header();
    let mut ids = [u32::MAX, 0];
    let mut xs = [f32::INFINITY, f32::NEG_INFINITY];
    let mut ys = xs;
    for i in 0..db.len() {
        let e = db.entry(i).map_err(|e| anyhow!("{e}"))?;
        ids = [ids[0].min(e.place_id), ids[1].max(e.place_id)];
        xs = [xs[0].min(e.position[0]), xs[1].max(e.position[0])];
        ys = [ys[0].min(e.position[1]), ys[1].max(e.position[1])];
    }
    Ok(DatabaseReport {
        version: h.version,
        entries: h.entries,
        dim: h.dim,
        precision: storage_name(h.storage).into(),
        refine_shortlist: h
            .storage
            .has_residuals()
            .then_some(panoloc::database::REFINE_SHORTLIST),
        headings: h.headings,
        radius_m: h.radius,
        bytes_per_entry: h.storage.bytes_per_entry(h.dim, h.headings),
        total_bytes: bytes.len(),
        place_id_range: ids,
        x_range: xs,
        y_range: ys,
    })
}

/// The text `db inspect` prints.
pub fn render(r: &DatabaseReport) -> String {
    let refine = r.refine_shortlist.map_or(String::new(), |n| {
        format!(
            "search: int8 scan, the nearest max(k, {n}) re-ranked by exact distance to the 16-bit values\n"
        )
    });
    refine
        + &format!(
            "database v{}: {} entries of {} values ({}{})\n\
         bytes per entry {}, total {} bytes\n\
         positive radius {} m\n\
         place ids {} ..= {}\n\
         x {} ..= {} m, y {} ..= {} m\n",
            r.version,
            r.entries,
            r.dim,
            r.precision,
            if r.headings { ", with headings" } else { "" },
            r.bytes_per_entry,
            r.total_bytes,
            r.radius_m,
            r.place_id_range[0],
            r.place_id_range[1],
            r.x_range[0],
            r.x_range[1],
            r.y_range[0],
            r.y_range[1]
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn build_and_inspect() {
        let entries = DatabaseEntries {
            dim: 3,
            descriptors: vec![1.0, 2.0, 3.0, -1.0, 0.5, 0.25],
            place_ids: vec![5, 2],
            positions: vec![[1.0, -2.0], [4.0, 8.0]],
            headings: None,
        };
        for (storage, bpe) in [
            (Storage::F32, 24),
            (Storage::F16, 18),
            (Storage::I8, 19),
            (Storage::I8Refine, 22),
        ] {
            let blob = build_blob(&entries, storage, 20.0).unwrap();
            let r = inspect(blob.bytes()).unwrap();
            assert_eq!(r.entries, 2);
            assert_eq!(r.dim, 3);
            assert_eq!(r.bytes_per_entry, bpe);
            assert_eq!(r.precision, storage_name(storage));
            assert_eq!(r.place_id_range, [2, 5]);
            assert_eq!(r.x_range, [1.0, 4.0]);
            assert_eq!(r.y_range, [-2.0, 8.0]);
            assert_eq!(r.radius_m, 20.0);
            assert_eq!(r.total_bytes, blob.bytes().len());
            let text = render(&r);
            assert!(text.contains(storage_name(storage)), "{text}");
            assert_eq!(r.refine_shortlist.is_some(), storage == Storage::I8Refine);
            assert_eq!(text.contains("re-ranked"), storage == Storage::I8Refine);
        }
        let bad = DatabaseEntries {
            positions: vec![[0.0, 0.0]],
            ..entries.clone()
        };
        assert!(build_blob(&bad, Storage::F32, 20.0).is_err());
        assert!(build_blob(&entries, Storage::F32, f32::NAN).is_err());
        assert!(build_blob(&DatabaseEntries::default(), Storage::F32, 20.0).is_err());
    }
}
