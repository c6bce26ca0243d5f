//! Retrieval evaluation as the reference does it: recall@N with the
//! positive-radius rule.
//!
//! A query counts as found at N if any of its N nearest database entries
//! (squared Euclidean distance, ties to the lower entry index, as the core
//! matcher orders them) lies within the radius of the query's position.
//! Queries with no database entry within the radius are left out (as the
//! reference's evaluation skips queries without true neighbours) and
//! counted. recall@1% uses `N = max(1, round(N_db / 100))`, rounding half to
//! even as Python's `round`. The chance level is the mean, over evaluated
//! queries, of the fraction of database entries within the radius.

use anyhow::{anyhow, ensure, Result};
use panoloc::Database;
use serde::Serialize;

/// The N of the reported recall@N.
pub const RECALL_AT: [usize; 4] = [1, 5, 10, 20];

/// Recall of one retrieval task.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Recall {
    /// Number of queries given.
    pub queries: usize,
    /// Queries with at least one database entry within the radius.
    pub evaluated: usize,
    /// Database entries.
    pub database: usize,
    /// The positive radius, metres.
    pub radius_m: f32,
    /// `(N, recall@N)` in `[0, 1]`, for [`RECALL_AT`].
    pub recall_at: Vec<(usize, f64)>,
    /// The N of recall@1%.
    pub one_percent_n: usize,
    /// recall@1%.
    pub recall_one_percent: f64,
    /// Mean fraction of database entries within the radius of a query.
    pub chance: f64,
}

impl Recall {
    /// recall@`n`, if it was computed.
    pub fn at(&self, n: usize) -> Option<f64> {
        self.recall_at
            .iter()
            .find(|(k, _)| *k == n)
            .map(|&(_, r)| r)
    }
}

/// `max(1, round_half_even(n_db / 100))`.
pub fn one_percent_n(n_db: usize) -> usize {
    ((n_db as f64 / 100.0).round_ties_even() as usize).max(1)
}

/// Indices of the database entries nearest to `query`, nearest first (ties
/// to the lower index), at most `n` of them, as `Database::top_k` with
/// `K = n` finds them: for int8-refine storage, the nearest
/// `max(n, REFINE_SHORTLIST)` of the int8 scan re-ranked by exact distance.
pub fn nearest(db: &Database<'_>, query: &[f32], n: usize) -> Result<Vec<(usize, f32)>> {
    nearest_refined(db, query, n, candidates(db, n))
}

/// How many entries `Database::top_k` with `K = n` ranks by their final
/// distance: `max(n, REFINE_SHORTLIST)` for int8-refine storage (its
/// re-ranked shortlist, which its confidences see), else `n`.
pub fn candidates(db: &Database<'_>, n: usize) -> usize {
    if db.storage().has_residuals() {
        n.max(panoloc::matcher::REFINE_SHORTLIST)
    } else {
        n
    }
}

/// [`nearest`] with an int8-refine shortlist of `shortlist` entries (at
/// least `n`; ignored by other storages).
pub fn nearest_refined(
    db: &Database<'_>,
    query: &[f32],
    n: usize,
    shortlist: usize,
) -> Result<Vec<(usize, f32)>> {
    let mut scratch = vec![0i8; db.scratch_bytes()];
    let mut all = Vec::with_capacity(db.len());
    db.for_each_distance(query, &mut scratch, |i, d| all.push((i, d)))
        .map_err(|e| anyhow!("search failed: {e}"))?;
    let order = |a: &(usize, f32), b: &(usize, f32)| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0));
    let keep = if db.storage().has_residuals() {
        shortlist.max(n)
    } else {
        n
    }
    .min(all.len());
    if keep > 0 && keep < all.len() {
        all.select_nth_unstable_by(keep - 1, order);
    }
    all.truncate(keep);
    if db.storage().has_residuals() {
        // `Database::rerank`'s distances and order, sorted in O(n log n)
        // here (the core's insertion sort is for short lists).
        for c in all.iter_mut() {
            c.1 = db
                .exact_distance(query, c.0)
                .map_err(|e| anyhow!("re-rank failed: {e}"))?;
        }
    }
    all.sort_by(order);
    all.truncate(n);
    Ok(all)
}

/// Evaluates `queries` (`positions.len()` descriptors of `db.dim()` values,
/// concatenated) against `db` with positive `radius`.
pub fn recall(
    db: &Database<'_>,
    queries: &[f32],
    positions: &[[f32; 2]],
    radius: f32,
) -> Result<Recall> {
    let dim = db.dim();
    ensure!(
        queries.len() == positions.len() * dim,
        "{} query values for {} positions of dimension {dim}",
        queries.len(),
        positions.len()
    );
    ensure!(
        radius.is_finite() && radius > 0.0,
        "the radius must be positive"
    );
    let db_pos: Vec<[f32; 2]> = (0..db.len())
        .map(|i| db.entry(i).map(|e| e.position))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow!("{e}"))?;
    let r2 = f64::from(radius) * f64::from(radius);
    let near = |a: [f32; 2], b: [f32; 2]| {
        let (dx, dy) = (f64::from(a[0] - b[0]), f64::from(a[1] - b[1]));
        dx * dx + dy * dy <= r2
    };
    let one_pct = one_percent_n(db.len());
    let depth = RECALL_AT.iter().copied().max().unwrap_or(1).max(one_pct);
    let mut found = [0usize; RECALL_AT.len()];
    let (mut found_pct, mut evaluated, mut chance) = (0usize, 0usize, 0.0f64);
    for (q, &pos) in queries.chunks_exact(dim).zip(positions) {
        let positives = db_pos.iter().filter(|&&p| near(p, pos)).count();
        if positives == 0 {
            continue;
        }
        evaluated += 1;
        chance += positives as f64 / db.len() as f64;
        let hits = nearest(db, q, depth)?;
        // Rank of the first entry within the radius.
        let first = hits.iter().position(|&(i, _)| near(db_pos[i], pos));
        for (f, &n) in found.iter_mut().zip(&RECALL_AT) {
            *f += usize::from(first.is_some_and(|r| r < n));
        }
        found_pct += usize::from(first.is_some_and(|r| r < one_pct));
    }
    let frac = |k: usize| {
        if evaluated == 0 {
            0.0
        } else {
            k as f64 / evaluated as f64
        }
    };
    Ok(Recall {
        queries: positions.len(),
        evaluated,
        database: db.len(),
        radius_m: radius,
        recall_at: RECALL_AT
            .iter()
            .zip(found)
            .map(|(&n, f)| (n, frac(f)))
            .collect(),
        one_percent_n: one_pct,
        recall_one_percent: frac(found_pct),
        chance: if evaluated == 0 {
            0.0
        } else {
            chance / evaluated as f64
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::database::{build_blob, DatabaseEntries};
    use panoloc::format::database::Storage;

    #[test]
    fn one_percent_rounds_half_to_even() {
        assert_eq!(one_percent_n(1), 1);
        assert_eq!(one_percent_n(149), 1);
        assert_eq!(one_percent_n(150), 2);
        assert_eq!(one_percent_n(250), 2);
        assert_eq!(one_percent_n(251), 3);
        assert_eq!(one_percent_n(10_000), 100);
    }

    #[test]
    fn recall_counts_the_rank_of_the_first_positive() {
        // 1-D descriptors equal to the entry index; entries 10 m apart.
        let n = 30;
        let entries = DatabaseEntries {
            dim: 1,
            descriptors: (0..n).map(|i| i as f32).collect(),
            place_ids: (0..n as u32).collect(),
            positions: (0..n).map(|i| [10.0 * i as f32, 0.0]).collect(),
            headings: None,
        };
        let blob = build_blob(&entries, Storage::F32, 4.0).unwrap();
        let db = Database::from_blob(blob.bytes()).unwrap();
        // Query A at entry 5's position with descriptor 5: rank 0.
        // Query B at entry 0's position with descriptor 7.2: nearest are
        // 7, 8, 6, 9, 5, 10, 4, 11, 3, 12, 2, 13, 1, 14, 0 -> rank 14.
        // Query C far from every entry: not evaluated.
        let q = [5.0, 7.2, 0.0];
        let pos = [[50.0, 1.0], [0.0, 0.0], [1000.0, 0.0]];
        let r = recall(&db, &q, &pos, 4.0).unwrap();
        assert_eq!((r.queries, r.evaluated, r.database), (3, 2, 30));
        assert_eq!(r.recall_at, vec![(1, 0.5), (5, 0.5), (10, 0.5), (20, 1.0)]);
        assert_eq!(r.one_percent_n, 1);
        assert_eq!(r.recall_one_percent, 0.5);
        assert!((r.chance - 1.0 / 30.0).abs() < 1e-12);
        // A radius of 15 m makes entries 0 and 1 positives of B: rank 12.
        let r = recall(&db, &q, &pos, 15.0).unwrap();
        assert_eq!(r.at(10), Some(0.5));
        assert_eq!(r.at(20), Some(1.0));
        assert!(recall(&db, &q[..2], &pos, 4.0).is_err());
        assert_eq!(
            nearest(&db, &[7.2], 3)
                .unwrap()
                .iter()
                .map(|h| h.0)
                .collect::<Vec<_>>(),
            [7, 8, 6]
        );
    }

    #[test]
    fn nearest_is_the_core_search_for_every_storage() {
        // 200 entries of 16 pseudo-random values, queries between entries.
        let (n, dim) = (200usize, 16usize);
        let mut state = 0x9e37_79b9u32;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 8) as f32 / (1u32 << 23) as f32 - 1.0
        };
        let descriptors: Vec<f32> = (0..n * dim).map(|_| next()).collect();
        let entries = DatabaseEntries {
            dim,
            descriptors: descriptors.clone(),
            place_ids: (0..n as u32).collect(),
            positions: (0..n).map(|i| [10.0 * i as f32, 0.0]).collect(),
            headings: None,
        };
        for storage in [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine] {
            let blob = build_blob(&entries, storage, 4.0).unwrap();
            let db = Database::from_blob(blob.bytes()).unwrap();
            let mut scratch = vec![0i8; db.scratch_bytes()];
            for t in 0..20 {
                let (a, b) = (t * 7 % n, t * 13 % n + 1);
                let q: Vec<f32> = (0..dim)
                    .map(|j| 0.5 * (descriptors[a * dim + j] + descriptors[b * dim + j]))
                    .collect();
                let want = db.top_k::<10>(&q, &mut scratch).unwrap();
                let got = nearest(&db, &q, 10).unwrap();
                let want: Vec<(usize, f32)> = want.iter().map(|m| (m.index, m.distance)).collect();
                assert_eq!(got, want, "{storage:?} {t}");
                let want = db
                    .top_k_refined_within::<3, 8>(&q, &mut scratch, 4.0)
                    .unwrap();
                let want: Vec<(usize, f32)> = want.iter().map(|m| (m.index, m.distance)).collect();
                assert_eq!(nearest_refined(&db, &q, 3, 8).unwrap(), want);
            }
        }
    }
}
