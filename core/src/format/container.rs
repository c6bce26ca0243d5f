//! The container both blob kinds share: magic, version, length, CRC-32 and a
//! section table of typed, aligned byte ranges.
//!
//! ```text
//! offset        size  field
//! 0             8     magic (one per blob kind)
//! 8             4     version (one sequence per blob kind)
//! 12            4     total_bytes: length of the whole blob
//! 16            4     crc32: CRC-32 (IEEE) of the whole blob with these 4 bytes read as zero
//! 20            ..    the kind's own header fields, up to its header size
//! header        16*n  section table: n entries of {dtype, offset, bytes, elems}
//! ...                 sections, each starting at a multiple of ALIGN, in ascending
//!                     order, not overlapping, the last one ending exactly at
//!                     total_bytes (padding between sections is zero)
//! ```
//!
//! All integers are little-endian `u32`. The blob itself must sit at an
//! [`ALIGN`]-aligned address, so that sections are read in place (zero copy).
//! Where the section count lives is the kind's business (it is a header
//! field); [`check_prefix`] and [`SectionTable::parse`] are called in that
//! order, with the kind's header checks between them.

use crate::error::{Error, Result};

/// Size of one section-table entry.
pub const SECTION_ENTRY_BYTES: usize = 16;
/// Alignment of every section (and of the blob in memory).
pub const ALIGN: usize = crate::kernels::align::ALIGN;
/// Upper bound on sections, so that a corrupt count cannot make validation slow.
pub const MAX_SECTIONS: usize = 4096;
/// Size of one op record (the element of a [`DType::Ops`] section).
pub const OP_RECORD_BYTES: usize = 64;
/// Bytes of the prefix every blob kind starts with (magic to CRC).
pub const PREFIX_BYTES: usize = 20;

/// Byte offsets of the prefix fields every blob kind shares.
pub mod field {
    /// `version`
    pub const VERSION: usize = 8;
    /// `total_bytes`
    pub const TOTAL_BYTES: usize = 12;
    /// `crc32`
    pub const CRC: usize = 16;
}

/// What distinguishes one blob kind at the container level.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Kind {
    /// The first eight bytes.
    pub magic: [u8; 8],
    /// The oldest version a reader accepts.
    pub min_version: u32,
    /// The newest version a reader accepts.
    pub version: u32,
    /// Size of the fixed header; the section table follows it.
    pub header_bytes: usize,
}

/// Element type of a section.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// Op records (section 0 of a model blob only).
    Ops,
    /// `f32`
    F32,
    /// `f16` (IEEE half)
    F16,
    /// `u32`
    U32,
    /// `u16`
    U16,
    /// `i8`
    I8,
    /// `i32`
    I32,
}

impl DType {
    /// The section-table code.
    pub const fn code(self) -> u32 {
        match self {
            DType::Ops => 1,
            DType::F32 => 2,
            DType::F16 => 3,
            DType::U32 => 4,
            DType::U16 => 5,
            DType::I8 => 6,
            DType::I32 => 7,
        }
    }
    /// From the section-table code.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(DType::Ops),
            2 => Some(DType::F32),
            3 => Some(DType::F16),
            4 => Some(DType::U32),
            5 => Some(DType::U16),
            6 => Some(DType::I8),
            7 => Some(DType::I32),
            _ => None,
        }
    }
    /// Bytes per element (an op record for [`DType::Ops`]).
    pub const fn size(self) -> usize {
        match self {
            DType::Ops => OP_RECORD_BYTES,
            DType::F32 | DType::U32 | DType::I32 => 4,
            DType::F16 | DType::U16 => 2,
            DType::I8 => 1,
        }
    }
}

/// One validated section: a typed, aligned byte range of the blob.
#[derive(Clone, Copy, Debug)]
pub struct Section<'a> {
    /// Element type.
    pub dtype: DType,
    /// Number of elements.
    pub elems: usize,
    /// The bytes (`elems * dtype.size()` of them, 16-byte aligned in memory).
    pub bytes: &'a [u8],
}

/// Reads a little-endian `u32` at `at`, or `Truncated`.
pub fn read_u32(bytes: &[u8], at: usize) -> Result<u32> {
    let end = at.checked_add(4).ok_or(Error::Truncated)?;
    let b = bytes.get(at..end).ok_or(Error::Truncated)?;
    Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// Reads a little-endian `u32` at `at` as `usize`, or `Truncated`.
pub fn read_usize(bytes: &[u8], at: usize) -> Result<usize> {
    read_u32(bytes, at).map(|v| v as usize)
}

/// CRC-32 (IEEE 802.3, reflected, as zlib) of `bytes`, with the four bytes at
/// `skip..skip + 4` read as zero (the header's own CRC field).
pub fn crc32_skipping(bytes: &[u8], skip: usize) -> u32 {
    let (head, rest) = bytes.split_at(skip.min(bytes.len()));
    let tail = rest.get(4..).unwrap_or(&[]);
    let zeros = &[0u8; 4][..rest.len().min(4)];
    !crc_update(crc_update(crc_update(!0, head), zeros), tail)
}

/// CRC-32 (IEEE) of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    !crc_update(!0, bytes)
}

fn crc_update(mut crc: u32, bytes: &[u8]) -> u32 {
    for &b in bytes {
        crc = CRC_TABLE[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    crc
}

const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// Checks, in order: length >= header, magic, version, declared length, CRC,
/// the blob's alignment in memory and the host's endianness. Returns the
/// version. Looks at neither the kind's header fields nor the sections.
pub fn check_prefix(bytes: &[u8], kind: &Kind) -> Result<u32> {
    if bytes.len() < kind.header_bytes.max(PREFIX_BYTES) {
        return Err(Error::Truncated);
    }
    if bytes.get(..8) != Some(&kind.magic[..]) {
        return Err(Error::BadMagic);
    }
    let version = read_u32(bytes, field::VERSION)?;
    if !(kind.min_version..=kind.version).contains(&version) {
        return Err(Error::UnsupportedVersion);
    }
    let total = read_usize(bytes, field::TOTAL_BYTES)?;
    if bytes.len() < total || total < kind.header_bytes {
        return Err(Error::Truncated);
    }
    if bytes.len() > total {
        return Err(Error::LengthMismatch);
    }
    if crc32_skipping(bytes, field::CRC) != read_u32(bytes, field::CRC)? {
        return Err(Error::BadChecksum);
    }
    if !(bytes.as_ptr() as usize).is_multiple_of(ALIGN) {
        return Err(Error::Misaligned);
    }
    if cfg!(target_endian = "big") {
        return Err(Error::Unsupported);
    }
    Ok(version)
}

/// A validated section table: every entry has a known dtype, a length equal
/// to `elems * dtype.size()`, an [`ALIGN`]-aligned offset after the previous
/// section, zero padding before it, and the last section ends the blob.
#[derive(Clone, Copy, Debug)]
pub struct SectionTable<'a> {
    bytes: &'a [u8],
    table_at: usize,
    count: usize,
}

impl<'a> SectionTable<'a> {
    /// Validates the `count` entries starting at `table_at` of `bytes` (the
    /// whole blob) and the sections they describe. `count` is capped by
    /// [`MAX_SECTIONS`]; any failure is `BadSection`.
    pub fn parse(bytes: &'a [u8], table_at: usize, count: usize) -> Result<Self> {
        if count > MAX_SECTIONS {
            return Err(Error::BadSection);
        }
        let table = SectionTable {
            bytes,
            table_at,
            count,
        };
        let table_end = count
            .checked_mul(SECTION_ENTRY_BYTES)
            .and_then(|b| b.checked_add(table_at))
            .ok_or(Error::BadSection)?;
        if table_end > bytes.len() {
            return Err(Error::BadSection);
        }
        let mut cursor = table_end;
        for index in 0..count {
            let (dtype, offset, len, elems) = table.raw_entry(index)?;
            let expected = elems.checked_mul(dtype.size()).ok_or(Error::BadSection)?;
            let end = offset.checked_add(len).ok_or(Error::BadSection)?;
            if len != expected || offset % ALIGN != 0 || offset < cursor || end > bytes.len() {
                return Err(Error::BadSection);
            }
            let padding = bytes.get(cursor..offset).ok_or(Error::BadSection)?;
            if padding.iter().any(|&b| b != 0) {
                return Err(Error::BadSection);
            }
            cursor = end;
        }
        if cursor != bytes.len() {
            return Err(Error::BadSection);
        }
        Ok(table)
    }

    /// Number of sections.
    pub fn len(&self) -> usize {
        self.count
    }

    /// True if there are no sections.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Section `index`, or `BadSection` if there is none.
    pub fn get(&self, index: usize) -> Result<Section<'a>> {
        if index >= self.count {
            return Err(Error::BadSection);
        }
        let (dtype, start, len, elems) = self.raw_entry(index)?;
        let end = start.checked_add(len).ok_or(Error::BadSection)?;
        let bytes = self.bytes.get(start..end).ok_or(Error::BadSection)?;
        Ok(Section {
            dtype,
            elems,
            bytes,
        })
    }

    fn raw_entry(&self, index: usize) -> Result<(DType, usize, usize, usize)> {
        let at = self.table_at + index * SECTION_ENTRY_BYTES;
        let dtype = DType::from_code(read_u32(self.bytes, at)?).ok_or(Error::BadSection)?;
        let offset = read_usize(self.bytes, at + 4)?;
        let len = read_usize(self.bytes, at + 8)?;
        let elems = read_usize(self.bytes, at + 12)?;
        Ok((dtype, offset, len, elems))
    }
}
