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
        n.max(panoloc::database::REFINE_SHORTLIST)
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

/// How the search of one evaluated query ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outcome {
    /// The nearest database entry.
    pub nearest: usize,
    /// Rank of the first entry within the radius among the searched depth
    /// (`None` if there is none there).
    pub first_positive: Option<usize>,
    /// Database entries within the radius.
    pub positives: usize,
}

/// Searches `queries` (`positions.len()` descriptors of `db.dim()` values,
/// concatenated) in `db` to the depth [`recall`] needs: per query, in
/// order, its [`Outcome`], or `None` for a query without a database entry
/// within `radius` (not evaluated).
pub fn outcomes(
    db: &Database<'_>,
    queries: &[f32],
    positions: &[[f32; 2]],
    radius: f32,
) -> Result<Vec<Option<Outcome>>> {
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
    let depth = RECALL_AT
        .iter()
        .copied()
        .max()
        .unwrap_or(1)
        .max(one_percent_n(db.len()));
    queries
        .chunks_exact(dim)
        .zip(positions)
        .map(|(q, &pos)| {
            let positives = db_pos.iter().filter(|&&p| near(p, pos)).count();
            if positives == 0 {
                return Ok(None);
            }
            let hits = nearest(db, q, depth)?;
            Ok(hits.first().map(|&(nearest, _)| Outcome {
                nearest,
                first_positive: hits.iter().position(|&(i, _)| near(db_pos[i], pos)),
                positives,
            }))
        })
        .collect()
}

/// Evaluates `queries` (`positions.len()` descriptors of `db.dim()` values,
/// concatenated) against `db` with positive `radius`.
pub fn recall(
    db: &Database<'_>,
    queries: &[f32],
    positions: &[[f32; 2]],
    radius: f32,
) -> Result<Recall> {
    Ok(summarize(
        &outcomes(db, queries, positions, radius)?,
        db.len(),
        radius,
    ))
}

/// The [`Recall`] of the [`outcomes`] of queries searched in a database of
/// `database` entries with positive `radius`.
pub fn summarize(outcomes: &[Option<Outcome>], database: usize, radius: f32) -> Recall {
    let evaluated: Vec<&Outcome> = outcomes.iter().flatten().collect();
    // the mean over evaluated queries of what sums to `sum`
    let mean = |sum: f64| {
        if evaluated.is_empty() {
            0.0
        } else {
            sum / evaluated.len() as f64
        }
    };
    let found = |n: usize| {
        let count = evaluated
            .iter()
            .filter(|o| o.first_positive.is_some_and(|r| r < n))
            .count();
        mean(count as f64)
    };
    let one_pct = one_percent_n(database);
    Recall {
        queries: outcomes.len(),
        evaluated: evaluated.len(),
        database,
        radius_m: radius,
        recall_at: RECALL_AT.iter().map(|&n| (n, found(n))).collect(),
        one_percent_n: one_pct,
        recall_one_percent: found(one_pct),
        chance: mean(
            evaluated
                .iter()
                .map(|o| o.positives as f64 / database as f64)
                .sum(),
        ),
    }
}

/// Two evaluations of the same queries against databases of the same
/// places (say int8 models against their f32 baseline), compared query by
/// query at recall@1.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Paired {
    /// Evaluated queries.
    pub queries: usize,
    /// Queries whose nearest entry differs between the two.
    pub nearest_differs: usize,
    /// Queries found at 1 by this evaluation and not by the baseline.
    pub found_only_here: usize,
    /// Queries found at 1 by the baseline and not by this evaluation.
    pub found_only_baseline: usize,
    /// Exact two-sided McNemar p-value of the recall@1 difference: the
    /// chance of a split of the discordant queries at least this uneven if
    /// neither evaluation were better.
    pub p_value: f64,
}

impl Paired {
    /// This evaluation's recall@1 minus the baseline's, in `[-1, 1]`.
    pub fn recall_at_1_change(&self) -> f64 {
        (self.found_only_here as f64 - self.found_only_baseline as f64) / self.queries.max(1) as f64
    }
}

/// Compares the [`outcomes`] of this evaluation with the baseline's, which
/// must have evaluated the same queries.
pub fn paired(here: &[Option<Outcome>], baseline: &[Option<Outcome>]) -> Result<Paired> {
    ensure!(
        here.len() == baseline.len()
            && here
                .iter()
                .zip(baseline)
                .all(|(a, b)| a.is_some() == b.is_some()),
        "the baseline evaluated other queries"
    );
    let found = |o: &Outcome| o.first_positive == Some(0);
    let pairs: Vec<(&Outcome, &Outcome)> = here
        .iter()
        .zip(baseline)
        .filter_map(|(a, b)| a.as_ref().zip(b.as_ref()))
        .collect();
    let count =
        |f: &dyn Fn(&Outcome, &Outcome) -> bool| pairs.iter().filter(|(a, b)| f(a, b)).count();
    let only_here = count(&|a, b| found(a) && !found(b));
    let only_baseline = count(&|a, b| !found(a) && found(b));
    Ok(Paired {
        queries: pairs.len(),
        nearest_differs: count(&|a, b| a.nearest != b.nearest),
        found_only_here: only_here,
        found_only_baseline: only_baseline,
        p_value: mcnemar_exact(only_here, only_baseline),
    })
}

/// Exact two-sided McNemar test of `b` against `c` discordant pairs:
/// `min(1, 2 P(X <= min(b, c)))` with `X ~ Binomial(b + c, 1/2)`, summed in
/// log space (1 when there are no discordant pairs).
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    let ln_half_n = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_choose = 0.0; // ln C(n, i)
    let mut tail = 0.0;
    for i in 0..=b.min(c) {
        if i > 0 {
            ln_choose += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::db::blob::{build_blob, DatabaseEntries};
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
    fn mcnemar_is_the_exact_binomial_tail() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        assert!((mcnemar_exact(0, 5) - 2.0 / 32.0).abs() < 1e-12);
        assert!((mcnemar_exact(4, 2) - 44.0 / 64.0).abs() < 1e-12);
        // Far into the tail, without overflow: 2 / 2^2000 underflows to 0.
        assert_eq!(mcnemar_exact(2000, 0), 0.0);
        assert!((mcnemar_exact(600, 400) - mcnemar_exact(400, 600)).abs() < 1e-15);
        assert!(mcnemar_exact(600, 400) < 1e-9);
    }

    #[test]
    fn paired_counts_the_discordant_queries() {
        let o = |nearest: usize, first: Option<usize>| {
            Some(Outcome {
                nearest,
                first_positive: first,
                positives: 1,
            })
        };
        let here = [
            o(0, Some(0)),
            o(1, Some(0)),
            o(2, Some(3)),
            None,
            o(4, None),
        ];
        let base = [o(0, Some(0)), o(2, None), o(5, Some(0)), None, o(4, None)];
        let p = paired(&here, &base).unwrap();
        assert_eq!(
            (
                p.queries,
                p.nearest_differs,
                p.found_only_here,
                p.found_only_baseline
            ),
            (4, 2, 1, 1)
        );
        assert_eq!(p.p_value, 1.0);
        assert!(paired(&here, &base[..4]).is_err());
        let other = [
            o(0, Some(0)),
            o(1, Some(0)),
            o(2, Some(3)),
            o(3, None),
            o(4, None),
        ];
        assert!(paired(&here, &other).is_err());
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
