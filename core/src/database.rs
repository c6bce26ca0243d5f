//! The place database and its search: a validated view of a database blob
//! ([`crate::format::database`]), brute-force top-k by squared Euclidean
//! distance (as faiss `IndexFlatL2`), and a confidence per match.
//!
//! # Search
//!
//! One pass over the entries; the `K` best are kept in a sorted
//! `heapless::Vec` (insertion `O(K)`, no heap). Distances are squared
//! Euclidean, on the raw (not normalised) descriptors. Ties keep the lower
//! entry index first, so results are deterministic.
//!
//! Int8 databases: the query is quantized once with its own symmetric scale
//! `s_q = max |q| / 127` into a caller-provided scratch of [`Database::dim`]
//! bytes, and each entry `x = s_x * x_q` is scored as
//! `|q|^2 - 2 s_q s_x <q_q, x_q> + s_x^2 <x_q, x_q>`, the two sums exact in
//! `i32` ([`crate::kernels::distance::dot_norm_i8`]), rescaled in f32.
//!
//! Int8-refine databases (as faiss `IndexRefine`): the same int8 scan keeps
//! a shortlist of the `max(K, R)` nearest entries by int8 distance
//! ([`REFINE_SHORTLIST`] is `R` for [`Database::top_k`];
//! [`Database::top_k_refined_within`] takes another), which
//! [`Database::rerank`] re-orders by the exact f32 distance from the
//! unquantized query to the entries' refined 16-bit values
//! ([`crate::kernels::distance::squared_l2_i8_refined`]). The `K` first of
//! the re-ranked shortlist are returned, with those exact distances (ties to
//! the lower index). [`Database::for_each_distance`] (and so the sequence
//! filter) gives the int8 scan's distances.
//!
//! # Confidence
//!
//! A match's confidence is `1 - sqrt(d / d_else)`, clamped to `[0, 1]`, where
//! `d` is its squared distance and `d_else` the squared distance of the best
//! entry lying farther than the positive radius from the match's position
//! (the "second place elsewhere"): 1 means no other place comes close, 0
//! means another place matches as well or better (so for any match but the
//! first whose place differs from a better one, 0). `d_else` is looked up in
//! the `K` candidates of the search: exact when one of them lies elsewhere;
//! when none does and the database has more than `K` entries, the `K`-th
//! distance is used, a lower bound of `d_else`, so the confidence is a lower
//! bound too (never over-confident). With all entries among the candidates
//! and none elsewhere, the confidence is 1. For int8-refine the candidates
//! are the whole re-ranked shortlist (the bound then holds up to the int8
//! scan's rounding of the entries left out).

use heapless::Vec;

use crate::error::{Error, Result};
use crate::format::database::{DatabaseBlob, Descriptors, Header, Storage};
use crate::kernels::distance::{
    dot_norm_i8, refined_value, squared_l2, squared_l2_f16, squared_l2_i8_refined,
};
use crate::kernels::isa::Kernels;

/// Shortlist length `R` of int8-refine search in [`Database::top_k`]: the
/// int8 scan keeps the `max(K, R)` nearest entries for the exact re-rank.
pub const REFINE_SHORTLIST: usize = 16;

/// One entry's stored descriptor, a view of the database's sections.
#[derive(Clone, Copy)]
enum Stored<'a> {
    /// `D` floats.
    F32(&'a [f32]),
    /// `D` halves.
    F16(&'a [half::f16]),
    /// `D` int8 values and their scale.
    I8 { values: &'a [i8], scale: f32 },
    /// `D` int8 codes, their residuals and their scale.
    I8Refine {
        values: &'a [i8],
        residuals: &'a [i8],
        scale: f32,
    },
}

/// A validated database, borrowing its blob (typically `&'static` flash).
/// The [crate example](crate#example) builds, searches and filters one.
#[derive(Clone, Copy, Debug)]
pub struct Database<'a> {
    blob: DatabaseBlob<'a>,
    /// The distance kernels' variant (detected when the blob is opened).
    kernels: Kernels,
}

/// One database entry's metadata.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Entry {
    /// Place id.
    pub place_id: u32,
    /// Position `x, y` in metres.
    pub position: [f32; 2],
    /// Heading in radians, if the database stores headings.
    pub heading: Option<f32>,
}

/// One search result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    /// Entry index in the database.
    pub index: usize,
    /// The entry's place id, position and heading.
    pub entry: Entry,
    /// Squared Euclidean distance to the query (as faiss `IndexFlatL2`).
    pub distance: f32,
    /// Confidence in `[0, 1]` (see the [module docs](self)).
    pub confidence: f32,
}

/// A query ready to be scored against every entry.
#[derive(Clone, Copy, Debug)]
enum Prepared<'q> {
    Float(&'q [f32]),
    Int8 { q: &'q [i8], scale: f32, norm: f32 },
}

impl<'a> Database<'a> {
    /// Validates `bytes` (header, checksum, sections, every value). `bytes`
    /// must start at a 16-byte aligned address.
    ///
    /// # Errors
    /// `Truncated`, `BadMagic`, `UnsupportedVersion`, `LengthMismatch`,
    /// `BadChecksum`, `Misaligned` for the container; `BadHeader`,
    /// `BadSection` for a field or section that does not fit; `BadValue`
    /// for a stored value out of range ([`crate::format::database`]).
    pub fn from_blob(bytes: &'a [u8]) -> Result<Self> {
        Ok(Database {
            blob: DatabaseBlob::parse(bytes)?,
            kernels: Kernels::detect(),
        })
    }

    /// The header fields.
    pub fn header(&self) -> &Header {
        &self.blob.header
    }

    /// Number of entries (at least 1).
    pub fn len(&self) -> usize {
        self.blob.header.entries
    }

    /// Always false: a database blob has at least one entry.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Descriptor length.
    pub fn dim(&self) -> usize {
        self.blob.header.dim
    }

    /// Descriptor storage.
    pub fn storage(&self) -> Storage {
        self.blob.header.storage
    }

    /// The positive radius in metres the database was built with.
    pub fn radius(&self) -> f32 {
        self.blob.header.radius
    }

    /// Bytes of query scratch [`Database::top_k`] needs: the dimension for
    /// int8 and int8-refine storage, else 0.
    pub fn scratch_bytes(&self) -> usize {
        match self.storage() {
            Storage::I8 | Storage::I8Refine => self.dim(),
            Storage::F32 | Storage::F16 => 0,
        }
    }

    /// Entry `index`'s metadata.
    ///
    /// # Errors
    /// `InvalidArgument` past the end.
    pub fn entry(&self, index: usize) -> Result<Entry> {
        let place_id = *self
            .blob
            .place_ids
            .get(index)
            .ok_or(Error::InvalidArgument)?;
        let p = self
            .blob
            .positions
            .get(2 * index..2 * index + 2)
            .ok_or(Error::InvalidArgument)?;
        Ok(Entry {
            place_id,
            position: [p[0], p[1]],
            heading: self.blob.headings.get(index).copied(),
        })
    }

    /// Entry `index`'s position (`[0, 0]` past the end; callers pass valid
    /// indices).
    /// Entry `index`'s position (`None` past the end).
    fn position(&self, index: usize) -> Option<[f32; 2]> {
        let start = index.checked_mul(2)?;
        match self.blob.positions.get(start..start.checked_add(2)?) {
            Some(&[x, y]) => Some([x, y]),
            _ => None,
        }
    }

    /// Entry `index`'s stored descriptor (`InvalidArgument` past the end).
    fn stored(&self, index: usize) -> Result<Stored<'a>> {
        let d = self.dim();
        let range = index
            .checked_mul(d)
            .and_then(|s| Some(s..s.checked_add(d)?))
            .ok_or(Error::InvalidArgument)?;
        let scale = |scales: &[f32]| scales.get(index).copied().ok_or(Error::InvalidArgument);
        let part = |v: &'a [i8]| v.get(range.clone()).ok_or(Error::InvalidArgument);
        Ok(match self.blob.descriptors {
            Descriptors::F32(v) => Stored::F32(v.get(range).ok_or(Error::InvalidArgument)?),
            Descriptors::F16(v) => Stored::F16(v.get(range).ok_or(Error::InvalidArgument)?),
            Descriptors::I8 { values, scales } => Stored::I8 {
                values: part(values)?,
                scale: scale(scales)?,
            },
            Descriptors::I8Refine {
                values,
                scales,
                residuals,
            } => Stored::I8Refine {
                values: part(values)?,
                residuals: part(residuals)?,
                scale: scale(scales)?,
            },
        })
    }

    /// Writes entry `index`'s descriptor, as stored (int8 values times their
    /// scale; int8-refine values refined by their residuals), into `out`
    /// (`dim` floats).
    ///
    /// # Errors
    /// `WrongOutputSize` if `out` is not `dim` long, `InvalidArgument` past
    /// the end.
    pub fn descriptor(&self, index: usize, out: &mut [f32]) -> Result<()> {
        if out.len() != self.dim() {
            return Err(Error::WrongOutputSize);
        }
        match self.stored(index)? {
            Stored::F32(v) => out.copy_from_slice(v),
            Stored::F16(v) => out.iter_mut().zip(v).for_each(|(o, x)| *o = x.to_f32()),
            Stored::I8 { values, scale } => out
                .iter_mut()
                .zip(values)
                .for_each(|(o, &x)| *o = scale * f32::from(x)),
            Stored::I8Refine {
                values,
                residuals,
                scale,
            } => {
                for (o, (&c, &r)) in out.iter_mut().zip(values.iter().zip(residuals)) {
                    *o = refined_value(scale, c, r);
                }
            }
        }
        Ok(())
    }

    /// The squared distance from `query` (f32, not quantized) to entry
    /// `index` at the precision it is stored with: the f32, f16 or refined
    /// int8-refine values, or int8 values times their scale. The re-rank
    /// distance of int8-refine search (the query's values are not checked:
    /// [`Database::top_k`] checks them once).
    ///
    /// # Errors
    /// `WrongInputSize` if `query` is not `dim` long, `InvalidArgument` past
    /// the end.
    pub fn exact_distance(&self, query: &[f32], index: usize) -> Result<f32> {
        if query.len() != self.dim() {
            return Err(Error::WrongInputSize);
        }
        let dist = match self.stored(index)? {
            Stored::F32(v) => squared_l2(query, v),
            Stored::F16(v) => squared_l2_f16(query, v),
            Stored::I8 { values, scale } => {
                let mut acc = [0.0f32; 8];
                for (i, (&q, &x)) in query.iter().zip(values).enumerate() {
                    let e = q - scale * f32::from(x);
                    if let Some(a) = acc.get_mut(i % 8) {
                        *a += e * e;
                    }
                }
                acc.iter().sum()
            }
            Stored::I8Refine {
                values,
                residuals,
                scale,
            } => squared_l2_i8_refined(query, values, residuals, scale),
        };
        // Huge finite values can overflow to infinity, never to NaN (a sum
        // of squares); keep the search's order total anyway.
        Ok(if dist.is_nan() { f32::INFINITY } else { dist })
    }

    /// Replaces the distance of every `(index, distance)` candidate by
    /// [`Database::exact_distance`] and sorts them nearest first, ties to
    /// the lower index (the re-rank stage of int8-refine search; in place,
    /// no allocation, no panic path: an insertion sort, quadratic, for
    /// shortlists).
    ///
    /// # Errors
    /// As [`Database::exact_distance`], and `NonFiniteInput` for a
    /// non-finite query value.
    pub fn rerank(&self, query: &[f32], candidates: &mut [(usize, f32)]) -> Result<()> {
        if query.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFiniteInput);
        }
        for c in candidates.iter_mut() {
            c.1 = self.exact_distance(query, c.0)?;
        }
        let before = |a: &(usize, f32), b: &(usize, f32)| {
            a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)) == core::cmp::Ordering::Less
        };
        for end in 2..=candidates.len() {
            // Moves the last element of candidates[..end] down into the
            // sorted prefix (slice patterns: no bounds checks).
            let mut len = end;
            while let Some([.., a, b]) = candidates.get_mut(..len) {
                if !before(b, a) {
                    break;
                }
                core::mem::swap(a, b);
                len -= 1;
            }
        }
        Ok(())
    }

    /// Checks `query` and, for int8 storage, quantizes it into `scratch`.
    fn prepare<'q>(&self, query: &'q [f32], scratch: &'q mut [i8]) -> Result<Prepared<'q>> {
        if query.len() != self.dim() {
            return Err(Error::WrongInputSize);
        }
        if query.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFiniteInput);
        }
        match self.storage() {
            Storage::F32 | Storage::F16 => Ok(Prepared::Float(query)),
            Storage::I8 | Storage::I8Refine => {
                let q = scratch
                    .get_mut(..query.len())
                    .ok_or(Error::BufferTooSmall)?;
                let scale = crate::format::database::entry_scale(query);
                for (o, &v) in q.iter_mut().zip(query) {
                    *o = crate::format::database::quantize_value(v, scale);
                }
                let norm = query.iter().map(|v| v * v).sum();
                Ok(Prepared::Int8 { q, scale, norm })
            }
        }
    }

    /// Calls `f(index, squared distance)` for every entry in index order:
    /// the one pass that [`Database::top_k`] and sequence localization make
    /// (for int8-refine storage, the int8 scan's distances, before any
    /// re-rank). `scratch` must hold [`Database::scratch_bytes`] bytes.
    ///
    /// # Errors
    /// `WrongInputSize` if `query` is not `dim` long, `NonFiniteInput` for
    /// a non-finite query value, `BufferTooSmall` for a short `scratch`.
    pub fn for_each_distance(
        &self,
        query: &[f32],
        scratch: &mut [i8],
        mut f: impl FnMut(usize, f32),
    ) -> Result<()> {
        let d = self.dim();
        if d == 0 {
            // Never: the header is validated (dim >= 1). Checked here so
            // that `chunks_exact(d)` has no panic path left.
            return Err(Error::BadHeader);
        }
        match (self.prepare(query, scratch)?, self.blob.descriptors) {
            (Prepared::Float(q), Descriptors::F32(v)) => {
                for (i, x) in v.chunks_exact(d).enumerate() {
                    f(i, squared_l2(q, x));
                }
            }
            (Prepared::Float(q), Descriptors::F16(v)) => {
                for (i, x) in v.chunks_exact(d).enumerate() {
                    f(i, squared_l2_f16(q, x));
                }
            }
            (
                Prepared::Int8 { q, scale, norm },
                Descriptors::I8 { values, scales } | Descriptors::I8Refine { values, scales, .. },
            ) => {
                for (i, (x, &s)) in values.chunks_exact(d).zip(scales).enumerate() {
                    let (dot, xx) = dot_norm_i8(self.kernels, q, x);
                    let dist = norm + s * (s * xx as f32 - 2.0 * scale * dot as f32);
                    f(i, clean(dist));
                }
            }
            _ => return Err(Error::BadHeader),
        }
        Ok(())
    }

    /// The `K` entries nearest to `query` (fewer if the database is
    /// smaller), nearest first, with confidences for the database's positive
    /// radius (int8-refine: a shortlist of `max(K, REFINE_SHORTLIST)`
    /// re-ranked, see the [module docs](self)). `scratch` must hold
    /// [`Database::scratch_bytes`] bytes.
    ///
    /// # Errors
    /// As [`Database::for_each_distance`].
    pub fn top_k<const K: usize>(
        &self,
        query: &[f32],
        scratch: &mut [i8],
    ) -> Result<Vec<Match, K>> {
        self.top_k_within(query, scratch, self.radius())
    }

    /// [`Database::top_k`] with confidences for another positive `radius`
    /// (metres).
    ///
    /// # Errors
    /// As [`Database::top_k`], and `InvalidArgument` unless `radius` is
    /// finite and positive.
    pub fn top_k_within<const K: usize>(
        &self,
        query: &[f32],
        scratch: &mut [i8],
        radius: f32,
    ) -> Result<Vec<Match, K>> {
        self.top_k_refined_within::<K, REFINE_SHORTLIST>(query, scratch, radius)
    }

    /// [`Database::top_k_within`] with an int8-refine shortlist of
    /// `max(K, R)` entries instead of `max(K, REFINE_SHORTLIST)` (`R` has no
    /// effect on other storages).
    ///
    /// # Errors
    /// As [`Database::top_k_within`].
    pub fn top_k_refined_within<const K: usize, const R: usize>(
        &self,
        query: &[f32],
        scratch: &mut [i8],
        radius: f32,
    ) -> Result<Vec<Match, K>> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(Error::InvalidArgument);
        }
        match self.storage() {
            Storage::I8Refine if R > K => self.search::<K, R>(query, scratch, radius, true),
            Storage::I8Refine => self.search::<K, K>(query, scratch, radius, true),
            _ => self.search::<K, K>(query, scratch, radius, false),
        }
    }

    /// The scan keeping the `C` nearest, the re-rank if `refine`, and the
    /// first `K` as matches (confidences from all `C` candidates).
    fn search<const K: usize, const C: usize>(
        &self,
        query: &[f32],
        scratch: &mut [i8],
        radius: f32,
        refine: bool,
    ) -> Result<Vec<Match, K>> {
        let mut best: Vec<(usize, f32), C> = Vec::new();
        self.for_each_distance(query, scratch, |i, d| insert(&mut best, i, d))?;
        if refine {
            self.rerank(query, &mut best)?;
        }
        let exhaustive = best.len() == self.len();
        let mut out = Vec::new();
        for (rank, &(index, distance)) in best.iter().enumerate().take(K) {
            let confidence = self.confidence(&best, rank, radius, exhaustive);
            let m = Match {
                index,
                entry: self.entry(index)?,
                distance,
                confidence,
            };
            // Cannot fail: at most `K` are pushed.
            out.push(m).map_err(|_| Error::BufferTooSmall)?;
        }
        Ok(out)
    }

    /// The confidence of candidate `rank` of `candidates` (index, squared
    /// distance, nearest first), as the module docs define it: `exhaustive`
    /// says whether the candidates are every entry of the database. A rank
    /// past the candidates or an index past the database gives 0; other
    /// candidates past the database are ignored.
    pub fn confidence(
        &self,
        candidates: &[(usize, f32)],
        rank: usize,
        radius: f32,
        exhaustive: bool,
    ) -> f32 {
        let Some(&(index, distance)) = candidates.get(rank) else {
            return 0.0;
        };
        let Some(here) = self.position(index) else {
            return 0.0;
        };
        let r2 = radius * radius;
        let elsewhere = candidates.iter().find(|(j, _)| {
            self.position(*j).is_some_and(|p| {
                let (dx, dy) = (p[0] - here[0], p[1] - here[1]);
                dx * dx + dy * dy > r2
            })
        });
        let d_else = match (elsewhere, candidates.last()) {
            (Some(&(_, d)), _) => d,
            (None, _) if exhaustive => return 1.0,
            (None, Some(&(_, worst))) => worst,
            (None, None) => return 0.0,
        };
        ratio_confidence(distance, d_else)
    }
}

/// `1 - sqrt(d / d_else)` clamped to `[0, 1]`; 0 if `d_else` is 0.
pub fn ratio_confidence(d: f32, d_else: f32) -> f32 {
    if d_else.is_nan() || d_else <= 0.0 {
        return 0.0;
    }
    let r = libm::sqrtf(d / d_else);
    if r.is_nan() {
        0.0
    } else {
        (1.0 - r).clamp(0.0, 1.0)
    }
}

/// A rescaled int8 distance: negative rounding residue to 0, NaN (from
/// overflowing huge values) to infinity.
fn clean(d: f32) -> f32 {
    if d >= 0.0 {
        d
    } else if d < 0.0 {
        0.0
    } else {
        f32::INFINITY
    }
}

/// Inserts `(index, d)` into the sorted `best` if it is among the `K`
/// nearest; entries come in index order, so an equal distance goes after
/// the ones already there (the lower index wins a tie).
fn insert<const K: usize>(best: &mut Vec<(usize, f32), K>, index: usize, d: f32) {
    if best.is_full() {
        match best.last() {
            Some(&(_, worst)) if d < worst => {
                best.pop();
            }
            _ => return,
        }
    }
    let at = best.iter().position(|&(_, e)| e > d).unwrap_or(best.len());
    // Cannot fail: there is room after the check above.
    let _ = best.insert(at, (index, d));
}

#[cfg(test)]
mod tests;
