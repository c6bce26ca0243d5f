//! Database blob format v2: the place database that `weights-tool db build`
//! writes and [`crate::database::Database::from_blob`] reads in place, in the
//! container layout ([`super::container`]).
//!
//! ```text
//! offset  size  field
//! 0       8     magic  b"PANODB\0\0"
//! 8       4     version (1, or 2 for int8-refine storage; the writer
//!               writes the oldest version that holds the storage)
//! 12      4     total_bytes: length of the whole blob
//! 16      4     crc32: CRC-32 (IEEE) of the whole blob with these 4 bytes read as zero
//! 20      4     section_count (5, or 6 for int8-refine storage)
//! 24      4     entries N (>= 1)
//! 28      4     dim D: descriptor length (1 ..= MAX_DIM)
//! 32      4     storage: 0 = f32, 1 = f16, 2 = int8 with one scale per entry,
//!               3 = int8-refine: int8 as 2 plus an int8 residual per value
//!               (version >= 2)
//! 36      4     flags: bit 0 headings present
//! 40      4     positive_radius: f32 metres (finite, > 0), the radius within
//!               which two entries count as the same place
//! 44      20    reserved (0)
//! 64      16*n  section table (n = section_count)
//! ...           sections (container rules: aligned, ordered, zero padding)
//! ```
//!
//! | section | dtype | elems | content |
//! | --- | --- | --- | --- |
//! | 0 | F32 / F16 / I8 (as storage) | N * D | descriptors, entry-major |
//! | 1 | F32 | N (int8, int8-refine) or 0 | per-entry scale: descriptor = scale * int8 values |
//! | 2 | U32 | N | place id of each entry |
//! | 3 | F32 | 2 N | position x, y of each entry, metres |
//! | 4 | F32 | N (flag bit 0) or 0 | heading of each entry, radians |
//! | 5 | I8 | N * D (int8-refine only) | residuals, entry-major |
//!
//! Descriptors are stored as the network outputs them (not normalised: the
//! reference searches raw vectors by Euclidean distance). Int8 storage keeps
//! one symmetric scale per entry, `scale = max |x| / 127` (a zero vector gets
//! scale 1), values `round(x / scale)` half away from zero.
//!
//! Int8-refine storage keeps the same int8 codes `c` and scales `s` (the
//! search scans them as it scans int8 storage) and, in section 5, one
//! residual `r = clamp(round((x / s - c) * 256), -128, 127)` per value (half
//! away from zero), so that `x ~ s * (c + r / 256)` to `s / 512` (to
//! `s / 256` for a value exactly half way below a code, whose residual
//! saturates): a 16-bit code of which the top 8 bits are the int8 one. The matcher re-ranks a
//! shortlist of the int8 scan by the exact distance to these refined values
//! ([`crate::database`]). Every residual byte is a valid residual.
//!
//! Loading checks, in order: the container prefix (length, magic, version,
//! declared length, CRC, alignment), every header field, the section table,
//! each section's dtype and element count against N, D and the storage, then every value:
//! scales finite, positive and at most [`MAX_VALUE`]` / 127`, int8 codes
//! in `-127..=127` (the writer's range), positions and headings finite,
//! float descriptors finite and at most [`MAX_VALUE`] in magnitude (one pass
//! over them). Any failure is an [`Error`].

use half::f16;

use super::container::{self, check_prefix, read_u32, read_usize, DType, Kind, SectionTable};
use crate::error::{Error, Result};
use crate::kernels::bytes::cast;

/// The first eight bytes of every database blob.
pub const MAGIC: [u8; 8] = *b"PANODB\0\0";
/// The newest database format version this library reads and writes
/// (version 2 added int8-refine storage).
pub const VERSION: u32 = 2;
/// The oldest database format version this library reads.
pub const MIN_VERSION: u32 = 1;
/// Size of the fixed header.
pub const HEADER_BYTES: usize = 64;
/// Number of sections of a database blob without refinement residuals
/// (f32, f16 and int8 storage).
pub const SECTION_COUNT: usize = 5;
/// Number of sections of an int8-refine database blob (the residuals last).
pub const REFINE_SECTION_COUNT: usize = 6;
/// Largest descriptor length: int8 sums of `D` products of two int8 values
/// stay below `2^31` (`65536 * 128 * 128 = 2^30`).
pub const MAX_DIM: usize = 65536;
/// Header flag: section 4 holds one heading per entry.
pub const FLAG_HEADINGS: u32 = 1;
/// The largest magnitude of a stored descriptor value (2^32; a NetVLAD
/// descriptor is unit-norm): any norm or distance of `MAX_DIM` such values
/// stays finite in f32.
pub const MAX_VALUE: f32 = 4_294_967_296.0;
/// Alignment of the sections the writer lays out (a cache line, a multiple
/// of the container's 16).
pub const SECTION_ALIGN: usize = 64;

/// Section indices.
pub mod section {
    /// Descriptors, `N * D` values.
    pub const DESCRIPTORS: usize = 0;
    /// Per-entry int8 scales.
    pub const SCALES: usize = 1;
    /// Place ids.
    pub const PLACE_IDS: usize = 2;
    /// Positions, `x, y` per entry.
    pub const POSITIONS: usize = 3;
    /// Headings.
    pub const HEADINGS: usize = 4;
    /// Int8-refine residuals, `N * D` values.
    pub const RESIDUALS: usize = 5;
}

/// Byte offsets of the header fields.
pub mod field {
    pub use crate::format::container::field::{CRC, TOTAL_BYTES, VERSION};
    /// `section_count`
    pub const SECTION_COUNT: usize = 20;
    /// `entries`
    pub const ENTRIES: usize = 24;
    /// `dim`
    pub const DIM: usize = 28;
    /// `storage`
    pub const STORAGE: usize = 32;
    /// `flags`
    pub const FLAGS: usize = 36;
    /// `positive_radius`
    pub const RADIUS: usize = 40;
    /// First reserved byte (20 of them, zero).
    pub const RESERVED: usize = 44;
}

/// The container kind of database blobs.
pub const KIND: Kind = Kind {
    magic: MAGIC,
    min_version: MIN_VERSION,
    version: VERSION,
    header_bytes: HEADER_BYTES,
};

/// How descriptors are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Storage {
    /// 32-bit floats, searched in f32.
    F32,
    /// IEEE half floats, widened to f32 for the search.
    F16,
    /// Int8 with one scale per entry, searched with int8 dot products.
    I8,
    /// Int8 as [`Storage::I8`] plus an int8 residual per value (16-bit
    /// effective precision): searched with int8 dot products, a shortlist
    /// re-ranked by the exact distance to the refined values.
    I8Refine,
}

impl Storage {
    /// The header code.
    pub const fn code(self) -> u32 {
        match self {
            Storage::F32 => 0,
            Storage::F16 => 1,
            Storage::I8 => 2,
            Storage::I8Refine => 3,
        }
    }
    /// From the header code.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(Storage::F32),
            1 => Some(Storage::F16),
            2 => Some(Storage::I8),
            3 => Some(Storage::I8Refine),
            _ => None,
        }
    }
    /// The dtype of the descriptor section.
    pub const fn dtype(self) -> DType {
        match self {
            Storage::F32 => DType::F32,
            Storage::F16 => DType::F16,
            Storage::I8 | Storage::I8Refine => DType::I8,
        }
    }
    /// Whether entries carry an int8 scale (section 1).
    pub const fn has_scales(self) -> bool {
        matches!(self, Storage::I8 | Storage::I8Refine)
    }
    /// Whether entries carry refinement residuals (section 5).
    pub const fn has_residuals(self) -> bool {
        matches!(self, Storage::I8Refine)
    }
    /// The number of sections of a blob with this storage.
    pub const fn section_count(self) -> usize {
        if self.has_residuals() {
            REFINE_SECTION_COUNT
        } else {
            SECTION_COUNT
        }
    }
    /// The oldest format version that holds this storage (the version the
    /// writer writes).
    pub const fn min_version(self) -> u32 {
        if self.has_residuals() {
            2
        } else {
            1
        }
    }
    /// Bytes of one entry in a blob: descriptor, scale, residuals, id,
    /// position and heading if present (section padding not counted).
    pub const fn bytes_per_entry(self, dim: usize, headings: bool) -> usize {
        let scale = if self.has_scales() { 4 } else { 0 };
        let residuals = if self.has_residuals() { dim } else { 0 };
        dim * self.dtype().size() + scale + residuals + 4 + 8 + if headings { 4 } else { 0 }
    }
}

/// The validated header fields.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Header {
    /// Format version.
    pub version: u32,
    /// Number of entries.
    pub entries: usize,
    /// Descriptor length.
    pub dim: usize,
    /// Descriptor storage.
    pub storage: Storage,
    /// Whether entries carry a heading.
    pub headings: bool,
    /// The positive radius in metres.
    pub radius: f32,
}

/// Descriptor values, by storage.
#[derive(Clone, Copy, Debug)]
pub enum Descriptors<'a> {
    /// `N * D` floats.
    F32(&'a [f32]),
    /// `N * D` halves.
    F16(&'a [f16]),
    /// `N * D` int8 values and `N` scales.
    I8 {
        /// The values, entry-major.
        values: &'a [i8],
        /// One scale per entry.
        scales: &'a [f32],
    },
    /// `N * D` int8 values, `N` scales and `N * D` residuals.
    I8Refine {
        /// The int8 codes, entry-major.
        values: &'a [i8],
        /// One scale per entry.
        scales: &'a [f32],
        /// One residual per value: value `s * (c + r / 256)`.
        residuals: &'a [i8],
    },
}

/// A database blob whose header, sections and values have been validated,
/// with zero-copy views of its sections.
#[derive(Clone, Copy, Debug)]
pub struct DatabaseBlob<'a> {
    /// The header fields.
    pub header: Header,
    /// The descriptors.
    pub descriptors: Descriptors<'a>,
    /// Place ids, one per entry.
    pub place_ids: &'a [u32],
    /// Positions, `x, y` per entry.
    pub positions: &'a [f32],
    /// Headings (empty unless the header says they are present).
    pub headings: &'a [f32],
}

impl<'a> DatabaseBlob<'a> {
    /// Validates `bytes` (which must start at a 16-byte aligned address).
    pub fn parse(bytes: &'a [u8]) -> Result<Self> {
        let version = check_prefix(bytes, &KIND)?;
        let header = parse_header(bytes, version)?;
        let table = SectionTable::parse(bytes, HEADER_BYTES, header.storage.section_count())?;
        let n = header.entries;
        let nd = n.checked_mul(header.dim).ok_or(Error::BadHeader)?;
        let scales_len = if header.storage.has_scales() { n } else { 0 };
        let headings_len = if header.headings { n } else { 0 };
        let view = |index: usize, dtype: DType, elems: usize| {
            let s = table.get(index)?;
            if s.dtype != dtype || s.elems != elems {
                return Err(Error::BadSection);
            }
            Ok(s.bytes)
        };
        let desc = view(section::DESCRIPTORS, header.storage.dtype(), nd)?;
        let scales: &[f32] = cast(view(section::SCALES, DType::F32, scales_len)?)?;
        let place_ids: &[u32] = cast(view(section::PLACE_IDS, DType::U32, n)?)?;
        let positions: &[f32] = cast(view(section::POSITIONS, DType::F32, 2 * n)?)?;
        let headings: &[f32] = cast(view(section::HEADINGS, DType::F32, headings_len)?)?;
        let in_range = |v: f32| v.abs() <= MAX_VALUE;
        if scales.iter().any(|&s| !(s > 0.0 && in_range(s * 127.0)))
            || positions.iter().chain(headings).any(|v| !v.is_finite())
            || (header.storage.has_scales() && desc.contains(&(i8::MIN as u8)))
        {
            return Err(Error::BadValue);
        }
        let descriptors = match header.storage {
            Storage::F32 => {
                let v: &[f32] = cast(desc)?;
                if !v.iter().all(|&x| in_range(x)) {
                    return Err(Error::BadValue);
                }
                Descriptors::F32(v)
            }
            Storage::F16 => {
                // Every finite f16 is far below MAX_VALUE.
                let v: &[f16] = cast(desc)?;
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(Error::BadValue);
                }
                Descriptors::F16(v)
            }
            Storage::I8 => Descriptors::I8 {
                values: cast(desc)?,
                scales,
            },
            Storage::I8Refine => Descriptors::I8Refine {
                values: cast(desc)?,
                scales,
                residuals: cast(view(section::RESIDUALS, DType::I8, nd)?)?,
            },
        };
        Ok(DatabaseBlob {
            header,
            descriptors,
            place_ids,
            positions,
            headings,
        })
    }
}

fn parse_header(bytes: &[u8], version: u32) -> Result<Header> {
    let entries = read_usize(bytes, field::ENTRIES)?;
    let dim = read_usize(bytes, field::DIM)?;
    let storage = Storage::from_code(read_u32(bytes, field::STORAGE)?).ok_or(Error::BadHeader)?;
    let flags = read_u32(bytes, field::FLAGS)?;
    let radius = f32::from_bits(read_u32(bytes, field::RADIUS)?);
    let reserved = bytes
        .get(field::RESERVED..HEADER_BYTES)
        .ok_or(Error::Truncated)?;
    if read_usize(bytes, field::SECTION_COUNT)? != storage.section_count()
        || version < storage.min_version()
        || entries == 0
        || !(1..=MAX_DIM).contains(&dim)
        || flags & !FLAG_HEADINGS != 0
        || !(radius.is_finite() && radius > 0.0)
        || reserved.iter().any(|&b| b != 0)
    {
        return Err(Error::BadHeader);
    }
    Ok(Header {
        version,
        entries,
        dim,
        storage,
        headings: flags & FLAG_HEADINGS != 0,
        radius,
    })
}

/// The entries a database blob is written from.
#[derive(Clone, Copy, Debug)]
pub struct Entries<'e> {
    /// Descriptor length `D`.
    pub dim: usize,
    /// `N * D` descriptor values, entry-major (finite).
    pub descriptors: &'e [f32],
    /// `N` place ids.
    pub place_ids: &'e [u32],
    /// `2 N` positions, `x, y` per entry (finite).
    pub positions: &'e [f32],
    /// `N` headings in radians, or `None`.
    pub headings: Option<&'e [f32]>,
    /// The positive radius in metres (finite, > 0).
    pub radius: f32,
}

impl Entries<'_> {
    /// Number of entries, or `BadValue` if the slices disagree on it.
    fn count(&self) -> Result<usize> {
        let n = self.place_ids.len();
        let consistent = self.dim > 0
            && self.dim <= MAX_DIM
            && n > 0
            && n.checked_mul(self.dim) == Some(self.descriptors.len())
            && n.checked_mul(2) == Some(self.positions.len())
            && self.headings.is_none_or(|h| h.len() == n);
        if consistent {
            Ok(n)
        } else {
            Err(Error::BadValue)
        }
    }

    /// `(dtype, elems)` of every section (the first
    /// [`Storage::section_count`] of them are written).
    fn sections(&self, storage: Storage) -> Result<[(DType, usize); REFINE_SECTION_COUNT]> {
        let n = self.count()?;
        let i8_n = if storage.has_scales() { n } else { 0 };
        let residuals = if storage.has_residuals() {
            n * self.dim
        } else {
            0
        };
        Ok([
            (storage.dtype(), n * self.dim),
            (DType::F32, i8_n),
            (DType::U32, n),
            (DType::F32, 2 * n),
            (DType::F32, self.headings.map_or(0, |_| n)),
            (DType::I8, residuals),
        ])
    }
}

/// `(offset, bytes)` of the first `count` sections in the writer's layout
/// (the others `(0, 0)`), and the total.
fn layout(
    sections: &[(DType, usize); REFINE_SECTION_COUNT],
    count: usize,
) -> Result<([(usize, usize); REFINE_SECTION_COUNT], usize)> {
    let mut cursor = HEADER_BYTES + count * container::SECTION_ENTRY_BYTES;
    let mut out = [(0, 0); REFINE_SECTION_COUNT];
    for (slot, &(dtype, elems)) in out.iter_mut().zip(sections).take(count) {
        let offset = cursor.div_ceil(SECTION_ALIGN) * SECTION_ALIGN;
        let bytes = elems.checked_mul(dtype.size()).ok_or(Error::BadValue)?;
        *slot = (offset, bytes);
        cursor = offset.checked_add(bytes).ok_or(Error::BadValue)?;
    }
    if u32::try_from(cursor).is_err() {
        return Err(Error::BadValue);
    }
    Ok((out, cursor))
}

/// Bytes of the blob [`write()`] makes of `entries` with `storage`.
pub fn blob_bytes(entries: &Entries<'_>, storage: Storage) -> Result<usize> {
    Ok(layout(&entries.sections(storage)?, storage.section_count())?.1)
}

/// Writes `entries` as a database blob with `storage` into the start of
/// `out` (at least [`blob_bytes`] long, else `BufferTooSmall`), quantizing
/// int8 descriptors with one scale per entry (and their residuals for
/// int8-refine). Returns the blob's length.
/// Non-finite values or inconsistent lengths are `BadValue`.
pub fn write(entries: &Entries<'_>, storage: Storage, out: &mut [u8]) -> Result<usize> {
    let sections = entries.sections(storage)?;
    let count = storage.section_count();
    let (places, total) = layout(&sections, count)?;
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    let valid = finite(entries.descriptors)
        && finite(entries.positions)
        && entries.headings.is_none_or(finite)
        && entries.radius.is_finite()
        && entries.radius > 0.0;
    if !valid {
        return Err(Error::BadValue);
    }
    let out = out.get_mut(..total).ok_or(Error::BufferTooSmall)?;
    out.fill(0);
    let put = |out: &mut [u8], at: usize, v: u32| {
        if let Some(b) = out.get_mut(at..at + 4) {
            b.copy_from_slice(&v.to_le_bytes());
        }
    };
    put(out, field::VERSION, storage.min_version());
    put(out, field::TOTAL_BYTES, total as u32);
    put(out, field::SECTION_COUNT, count as u32);
    put(out, field::ENTRIES, entries.place_ids.len() as u32);
    put(out, field::DIM, entries.dim as u32);
    put(out, field::STORAGE, storage.code());
    let flags = if entries.headings.is_some() {
        FLAG_HEADINGS
    } else {
        0
    };
    put(out, field::FLAGS, flags);
    put(out, field::RADIUS, entries.radius.to_bits());
    let table = sections.iter().zip(&places).take(count);
    for (i, (&(dtype, elems), &(offset, bytes))) in table.enumerate() {
        let at = HEADER_BYTES + i * container::SECTION_ENTRY_BYTES;
        put(out, at, dtype.code());
        put(out, at + 4, offset as u32);
        put(out, at + 8, bytes as u32);
        put(out, at + 12, elems as u32);
    }
    fn region(out: &mut [u8], place: (usize, usize)) -> Result<&mut [u8]> {
        out.get_mut(place.0..place.0 + place.1)
            .ok_or(Error::BufferTooSmall)
    }
    let put_f32s = |dst: &mut [u8], v: &[f32]| {
        for (d, x) in dst.chunks_exact_mut(4).zip(v) {
            d.copy_from_slice(&x.to_le_bytes());
        }
    };
    let dim = entries.dim;
    match storage {
        Storage::F32 => put_f32s(
            region(out, places[section::DESCRIPTORS])?,
            entries.descriptors,
        ),
        Storage::F16 => {
            let dst = region(out, places[section::DESCRIPTORS])?;
            for (d, &x) in dst.chunks_exact_mut(2).zip(entries.descriptors) {
                let h = f16::from_f32(x);
                if !h.is_finite() {
                    return Err(Error::BadValue);
                }
                d.copy_from_slice(&h.to_le_bytes());
            }
        }
        Storage::I8 | Storage::I8Refine => {
            let (scale_at, _) = places[section::SCALES];
            let (desc_at, _) = places[section::DESCRIPTORS];
            let (res_at, _) = places[section::RESIDUALS];
            for (e, x) in entries.descriptors.chunks_exact(dim).enumerate() {
                let scale = entry_scale(x);
                let dst = out
                    .get_mut(desc_at + e * dim..desc_at + (e + 1) * dim)
                    .ok_or(Error::BufferTooSmall)?;
                // `as u8` keeps the int8 bits.
                for (d, &v) in dst.iter_mut().zip(x) {
                    *d = quantize_value(v, scale) as u8;
                }
                if storage.has_residuals() {
                    let dst = out
                        .get_mut(res_at + e * dim..res_at + (e + 1) * dim)
                        .ok_or(Error::BufferTooSmall)?;
                    for (d, &v) in dst.iter_mut().zip(x) {
                        *d = quantize_residual(v, scale) as u8;
                    }
                }
                put(out, scale_at + 4 * e, scale.to_bits());
            }
        }
    }
    let ids = region(out, places[section::PLACE_IDS])?;
    for (d, id) in ids.chunks_exact_mut(4).zip(entries.place_ids) {
        d.copy_from_slice(&id.to_le_bytes());
    }
    put_f32s(region(out, places[section::POSITIONS])?, entries.positions);
    if let Some(h) = entries.headings {
        put_f32s(region(out, places[section::HEADINGS])?, h);
    }
    out[..8].copy_from_slice(&MAGIC);
    let crc = container::crc32_skipping(out, field::CRC);
    put(out, field::CRC, crc);
    Ok(total)
}

/// The symmetric int8 scale of one vector: `max |x| / 127`, or 1 for a zero
/// vector (finite, positive for finite input).
pub fn entry_scale(x: &[f32]) -> f32 {
    let max = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    if max > 0.0 && max.is_finite() {
        // max / 127 of a subnormal max can round to zero: keep it positive.
        (max / 127.0).max(f32::MIN_POSITIVE)
    } else {
        1.0
    }
}

/// `round(y)` half away from zero, saturating at the `i32` range.
fn round_half_away(y: f32) -> i32 {
    let t = y as i32;
    let frac = y - t as f32;
    t.saturating_add(i32::from(frac >= 0.5) - i32::from(frac <= -0.5))
}

/// `clamp(round(v / scale), -127, 127)`, half away from zero.
pub fn quantize_value(v: f32, scale: f32) -> i8 {
    round_half_away(v / scale).clamp(-127, 127) as i8
}

/// The int8-refine residual of `v` with `scale`:
/// `clamp(round((v / scale - c) * 256), -128, 127)` half away from zero,
/// where `c = quantize_value(v, scale)`.
pub fn quantize_residual(v: f32, scale: f32) -> i8 {
    let y = v / scale;
    let c = f32::from(quantize_value(v, scale));
    round_half_away((y - c) * 256.0).clamp(-128, 127) as i8
}

/// The value an int8-refine code stands for (defined beside the re-rank
/// kernel that computes it).
pub use crate::kernels::distance::refined_value;

/// Database blobs for the tests of this crate.
#[cfg(test)]
pub(crate) mod testing {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    /// A blob in 16-byte aligned memory.
    pub struct AlignedBlob {
        words: Vec<u128>,
        /// Length in bytes.
        pub len: usize,
    }

    impl AlignedBlob {
        /// A zeroed buffer of `len` bytes.
        pub fn zeroed(len: usize) -> Self {
            AlignedBlob {
                words: std::vec![0; len.div_ceil(16)],
                len,
            }
        }
        /// The bytes.
        pub fn bytes(&self) -> &[u8] {
            // SAFETY: `words` holds at least `len` initialised bytes; u8 has
            // alignment 1 and every bit pattern is valid.
            unsafe { core::slice::from_raw_parts(self.words.as_ptr().cast(), self.len) }
        }
        /// The bytes, mutable.
        pub fn bytes_mut(&mut self) -> &mut [u8] {
            // SAFETY: as in `bytes`, and the borrow is unique.
            unsafe { core::slice::from_raw_parts_mut(self.words.as_mut_ptr().cast(), self.len) }
        }
        /// Recomputes the CRC after a mutation.
        pub fn fix_crc(&mut self) {
            let crc = container::crc32_skipping(self.bytes(), field::CRC);
            self.bytes_mut()[field::CRC..field::CRC + 4].copy_from_slice(&crc.to_le_bytes());
        }
    }

    /// Writes `entries` with `storage` into an aligned buffer.
    pub fn build(entries: &Entries<'_>, storage: Storage) -> AlignedBlob {
        let mut blob = AlignedBlob::zeroed(blob_bytes(entries, storage).unwrap());
        let len = write(entries, storage, blob.bytes_mut()).unwrap();
        assert_eq!(len, blob.len);
        blob
    }
}

#[cfg(test)]
mod tests;
