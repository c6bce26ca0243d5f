//! Model blob format v3 (and v2, v1): the flash image that `weights-tool convert`
//! writes and [`crate::Model::from_blob`] reads in place, in the
//! [`container`](super::container) layout.
//!
//! All integers are little-endian `u32` unless said otherwise.
//!
//! ```text
//! offset  size  field
//! 0       8     magic  b"PANOLOC\0"
//! 8       4     version (1, 2 or 3, see below)
//! 12      4     total_bytes: length of the whole blob
//! 16      4     crc32: CRC-32 (IEEE) of the whole blob with these 4 bytes read as zero
//! 20      4     branch: 1 = image, 2 = point cloud
//! 24      4     flags: bit 0 spherical backbone, bit 1 attention, bit 2 u8 RGB input,
//!               bits 8..15 precision
//! 28      4     section_count
//! 32      4     arena_bytes: size of the activation arena the plan needs
//! 36      4     input_offset: arena byte offset of the input tensor
//! 40      12    input_dims: image [3, H, W]; points [N, 3, 0]
//! 52      4     output_offset: arena byte offset of the descriptor
//! 56      4     descriptor_len (number of f32)
//! 60      4     norm_section: index of the image normalisation section
//!               (version 3 image blobs; 0, none, in point blobs and before version 3)
//! 64      16*n  section table: n entries of {dtype, offset, bytes, elems}
//! ...           sections, each starting at a multiple of 16, in ascending order,
//!               not overlapping, the last one ending exactly at total_bytes
//!               (padding between sections is zero)
//! ```
//!
//! Section 0 holds the op list ([`DType::Ops`]: records of [`OP_RECORD_BYTES`]
//! bytes, see [`crate::graph`]); the others hold weights and spherical tables
//! that ops refer to by section index, and (image blobs of version 3) the
//! image normalisation: an [`DType::F32`] section of 6 elements, the
//! per-channel mean (R, G, B) then standard deviation of
//! `(pixel / 255 - mean) / std`, with which the network was trained (all
//! finite, std > 0, else [`Error::BadValue`]). Every section is aligned to 16 bytes
//! relative to the blob start (the writer aligns them to 64), and
//! [`crate::Model::from_blob`] takes the blob at a [`crate::aligned::ALIGN`]
//! (64) byte aligned address, so weights are read in place (zero copy) from flash.
//!
//! # Versions
//!
//! The version names the set of op codes a blob may use; the header, the
//! section table and the op record layout are the same in every version. A
//! reader accepts every version from [`MIN_VERSION`] to [`VERSION`] and
//! rejects an op newer than its blob's version ([`crate::graph::opcode::since`])
//! as `BadGraph`; the writer stamps the lowest version that has every op of
//! the blob, so a blob that an older reader can run still says so.
//!
//! | version | adds |
//! | --- | --- |
//! | 1 | the float ops and the int8 backbone (op codes 1 to 15) |
//! | 2 | the int8 point tail: `SQUEEZE_EXCITE_I8`, `NETVLAD_I8` (16, 17) |
//! | 3 | `norm_section` (formerly reserved, 0): every image blob stores its normalisation |
//!
//! Image blobs of versions 1 and 2 do not record their normalisation
//! ([`Blob::normalisation`] is `None`); they still load, and `weights-tool`
//! assumes the reference's values for them, saying so.
//!
//! A change to the header, the section table, the record layout or the
//! meaning of an existing op code needs a new version that older blobs do
//! not carry, and a reader that keeps reading them.
//!
//! Loading checks, in order: length >= header, magic, version, declared length,
//! CRC, then every header field and section entry; op records are checked by
//! [`crate::graph`]. Any failure is an [`Error`], never a panic.

use super::container::{check_prefix, read_u32, read_usize, Kind, SectionTable};
use crate::error::{Error, Result};

pub use super::container::{
    crc32, crc32_skipping, DType, Section, ALIGN, MAX_SECTIONS, OP_RECORD_BYTES,
    SECTION_ENTRY_BYTES,
};

/// The first eight bytes of every model blob.
pub const MAGIC: [u8; 8] = *b"PANOLOC\0";
/// The newest format version this library reads and writes.
pub const VERSION: u32 = 3;
/// The first format version that stores the image normalisation.
pub const NORMALISATION_VERSION: u32 = 3;
/// The oldest format version this library reads.
pub const MIN_VERSION: u32 = 1;
/// Size of the fixed header.
pub const HEADER_BYTES: usize = 64;

/// Alignment the arena start is given (a cache line: the planner places
/// every buffer on a multiple of it, so SIMD loads never split a line).
pub const ARENA_ALIGN: usize = 64;

/// The container kind of model blobs.
pub const KIND: Kind = Kind {
    magic: MAGIC,
    min_version: MIN_VERSION,
    version: VERSION,
    header_bytes: HEADER_BYTES,
};

/// Byte offsets of the header fields (used by the writer and by tests).
pub mod field {
    pub use crate::format::container::field::{CRC, TOTAL_BYTES, VERSION};
    /// `branch`
    pub const BRANCH: usize = 20;
    /// `flags`
    pub const FLAGS: usize = 24;
    /// `section_count`
    pub const SECTION_COUNT: usize = 28;
    /// `arena_bytes`
    pub const ARENA_BYTES: usize = 32;
    /// `input_offset`
    pub const INPUT_OFFSET: usize = 36;
    /// `input_dims`
    pub const INPUT_DIMS: usize = 40;
    /// `output_offset`
    pub const OUTPUT_OFFSET: usize = 52;
    /// `descriptor_len`
    pub const DESCRIPTOR_LEN: usize = 56;
    /// `norm_section` (reserved, 0, before version 3)
    pub const NORM_SECTION: usize = 60;
}

/// Header flag: the image backbone uses spherical convolutions.
pub const FLAG_SPHERICAL: u32 = 1;
/// Header flag: the model applies squeeze-and-excitation attention.
pub const FLAG_ATTENTION: u32 = 2;
/// Header flag: the image input is raw u8 RGB, HWC (`H * W * 3` bytes), the
/// reference's normalisation folded into the first layer (int8 blobs).
pub const FLAG_U8_INPUT: u32 = 4;

/// The image normalisation a network was trained with: the input tensor is
/// `(pixel / 255 - mean[c]) / std[c]` per RGB channel `c`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalisation {
    /// Per-channel mean (R, G, B), of pixels scaled to `[0, 1]`.
    pub mean: [f32; 3],
    /// Per-channel standard deviation (R, G, B), > 0.
    pub std: [f32; 3],
}

impl Normalisation {
    /// Whether every value is finite and every std positive.
    pub fn is_valid(&self) -> bool {
        self.mean.iter().all(|m| m.is_finite())
            && self.std.iter().all(|s| s.is_finite() && *s > 0.0)
    }

    /// The normalised value of u8 channel value `v` of channel `c` (0..3;
    /// others use channel 2).
    pub fn apply(&self, v: u8, c: usize) -> f32 {
        let c = c.min(2);
        (f32::from(v) / 255.0 - self.mean[c]) / self.std[c]
    }

    /// The six values as stored: mean then std.
    pub fn to_array(&self) -> [f32; 6] {
        let (m, s) = (self.mean, self.std);
        [m[0], m[1], m[2], s[0], s[1], s[2]]
    }

    /// From a section: 6 `f32`, validated (`BadHeader` if the section is not
    /// 6 floats, `BadValue` if a value is not finite or a std not > 0).
    fn from_section(section: &Section<'_>) -> Result<Self> {
        if section.dtype != DType::F32 || section.elems != 6 || section.bytes.len() != 24 {
            return Err(Error::BadHeader);
        }
        let mut v = [0.0f32; 6];
        for (i, x) in v.iter_mut().enumerate() {
            *x = f32::from_bits(read_u32(section.bytes, 4 * i)?);
        }
        let n = Normalisation {
            mean: [v[0], v[1], v[2]],
            std: [v[3], v[4], v[5]],
        };
        if !n.is_valid() {
            return Err(Error::BadValue);
        }
        Ok(n)
    }
}

/// Which network a blob holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Branch {
    /// The 360-image branch (input 3 x H x W).
    Image,
    /// The point-cloud branch (input N x 3).
    Points,
}

impl Branch {
    /// The header code.
    pub const fn code(self) -> u32 {
        match self {
            Branch::Image => 1,
            Branch::Points => 2,
        }
    }
    /// From the header code.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Branch::Image),
            2 => Some(Branch::Points),
            _ => None,
        }
    }
}

/// Storage precision of the weights (flags bits 8..15).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// 32-bit float weights.
    F32,
    /// 16-bit float weights, computed in f32.
    F16,
    /// Int8 weights and activations, integer arithmetic in the backbone.
    Int8,
}

impl Precision {
    /// The code stored in flags bits 8..15.
    pub const fn code(self) -> u32 {
        match self {
            Precision::F32 => 0,
            Precision::F16 => 1,
            Precision::Int8 => 2,
        }
    }
    /// From the flags code.
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(Precision::F32),
            1 => Some(Precision::F16),
            2 => Some(Precision::Int8),
            _ => None,
        }
    }
}

/// The validated header fields.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Format version (`MIN_VERSION ..= VERSION`).
    pub version: u32,
    /// Which network.
    pub branch: Branch,
    /// Weight precision.
    pub precision: Precision,
    /// Spherical backbone (image branch).
    pub spherical: bool,
    /// Squeeze-and-excitation applied.
    pub attention: bool,
    /// The image input is u8 RGB HWC (else normalised f32 CHW).
    pub u8_input: bool,
    /// Number of sections.
    pub section_count: usize,
    /// Arena bytes the plan needs.
    pub arena_bytes: usize,
    /// Arena offset of the input tensor.
    pub input_offset: usize,
    /// Input dims: image `[3, H, W]`, points `[N, 3, 0]`.
    pub input_dims: [usize; 3],
    /// Arena offset of the descriptor.
    pub output_offset: usize,
    /// Descriptor length.
    pub descriptor_len: usize,
    /// Index of the image normalisation section (0: none).
    pub norm_section: usize,
}

impl Header {
    /// Bytes of the input tensor in the arena (saturating: a parsed
    /// header's input fits its arena).
    pub fn input_bytes(&self) -> usize {
        let [a, b, c] = self.input_dims;
        a.saturating_mul(b)
            .saturating_mul(c.max(1))
            .saturating_mul(if self.u8_input { 1 } else { 4 })
    }
}

/// A blob whose header, checksum and section table have been validated.
#[derive(Clone, Copy, Debug)]
pub struct Blob<'a> {
    bytes: &'a [u8],
    header: Header,
    sections: SectionTable<'a>,
    normalisation: Option<Normalisation>,
}

impl<'a> Blob<'a> {
    /// Validates `bytes` as a blob of a version this library reads. Does not
    /// look inside sections.
    pub fn parse(bytes: &'a [u8]) -> Result<Self> {
        check_prefix(bytes, &KIND)?;
        let header = parse_header(bytes)?;
        let sections = SectionTable::parse(bytes, HEADER_BYTES, header.section_count)?;
        // Section 0, and only section 0, holds the op records.
        for index in 0..sections.len() {
            if (sections.get(index)?.dtype == DType::Ops) != (index == 0) {
                return Err(Error::BadSection);
            }
        }
        let normalisation = match header.norm_section {
            0 => None,
            i => Some(Normalisation::from_section(
                &sections.get(i).map_err(|_| Error::BadHeader)?,
            )?),
        };
        Ok(Blob {
            bytes,
            header,
            sections,
            normalisation,
        })
    }

    /// The image normalisation the blob records (image blobs from version
    /// 3; `None` for point blobs and older image blobs).
    pub fn normalisation(&self) -> Option<Normalisation> {
        self.normalisation
    }

    /// The header fields.
    pub fn header(&self) -> &Header {
        &self.header
    }

    /// The whole blob.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Section `index`, or `BadGraph` if there is none.
    pub fn section(&self, index: usize) -> Result<Section<'a>> {
        self.sections.get(index).map_err(|_| Error::BadGraph)
    }
}

fn parse_header(bytes: &[u8]) -> Result<Header> {
    let branch = Branch::from_code(read_u32(bytes, field::BRANCH)?).ok_or(Error::BadHeader)?;
    let flags = read_u32(bytes, field::FLAGS)?;
    if flags & !(0xFF00 | FLAG_SPHERICAL | FLAG_ATTENTION | FLAG_U8_INPUT) != 0 {
        return Err(Error::BadHeader);
    }
    let precision = Precision::from_code((flags >> 8) & 0xFF).ok_or(Error::BadHeader)?;
    let section_count = read_usize(bytes, field::SECTION_COUNT)?;
    if section_count == 0 || section_count > MAX_SECTIONS {
        return Err(Error::BadHeader);
    }
    let dims = [
        read_usize(bytes, field::INPUT_DIMS)?,
        read_usize(bytes, field::INPUT_DIMS + 4)?,
        read_usize(bytes, field::INPUT_DIMS + 8)?,
    ];
    let dims_ok = match branch {
        Branch::Image => dims[0] == 3 && dims[1] > 0 && dims[2] > 0,
        Branch::Points => dims[0] > 0 && dims[1] == 3 && dims[2] == 0,
    };
    let header = Header {
        version: read_u32(bytes, field::VERSION)?,
        branch,
        precision,
        spherical: flags & FLAG_SPHERICAL != 0,
        attention: flags & FLAG_ATTENTION != 0,
        u8_input: flags & FLAG_U8_INPUT != 0,
        section_count,
        arena_bytes: read_usize(bytes, field::ARENA_BYTES)?,
        input_offset: read_usize(bytes, field::INPUT_OFFSET)?,
        input_dims: dims,
        output_offset: read_usize(bytes, field::OUTPUT_OFFSET)?,
        descriptor_len: read_usize(bytes, field::DESCRIPTOR_LEN)?,
        norm_section: read_usize(bytes, field::NORM_SECTION)?,
    };
    // From version 3 an image blob names its normalisation section (never
    // section 0, the ops; the index is checked against the section table by
    // `Blob::parse`); point blobs and older blobs hold 0 there.
    let norm_ok = (header.norm_section != 0)
        == (header.version >= NORMALISATION_VERSION && branch == Branch::Image);
    let input_len = dims[0]
        .checked_mul(dims[1])
        .and_then(|v| v.checked_mul(dims[2].max(1)));
    let elem_bytes = if header.u8_input { 1 } else { 4 };
    let fits = |offset: usize, elems: Option<usize>, size: usize| {
        elems
            .and_then(|e| e.checked_mul(size))
            .and_then(|b| b.checked_add(offset))
            .is_some_and(|end| end <= header.arena_bytes && offset.is_multiple_of(ALIGN))
    };
    // No slice is longer than `isize::MAX` bytes, so no arena could hold more
    // (this also keeps `Model::arena_bytes`, which adds `ALIGN - 1`, in range).
    if !dims_ok
        || header.arena_bytes > isize::MAX as usize - ALIGN
        || header.descriptor_len == 0
        || !norm_ok
        || !fits(header.input_offset, input_len, elem_bytes)
        || !fits(header.output_offset, Some(header.descriptor_len), 4)
        || (header.u8_input && (branch != Branch::Image || precision != Precision::Int8))
    {
        return Err(Error::BadHeader);
    }
    Ok(header)
}
