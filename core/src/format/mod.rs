//! Blob formats: the generic [`container`] (magic, version, length, CRC,
//! section table), the [`model`] blob that `weights-tool convert` writes and
//! the [`database`] blob that `weights-tool db build` writes.
//!
//! The model blob's items are re-exported here (`panoloc::format::MAGIC`,
//! `panoloc::format::Blob`, ...).

pub mod container;
pub mod database;
pub mod model;

pub use container::{
    crc32, crc32_skipping, read_u32, DType, Section, SectionTable, ALIGN, MAX_SECTIONS,
    OP_RECORD_BYTES, SECTION_ENTRY_BYTES,
};
pub use model::{
    field, Blob, Branch, Header, Normalisation, Precision, ARENA_ALIGN, FLAG_ATTENTION,
    FLAG_SPHERICAL, FLAG_U8_INPUT, HEADER_BYTES, MAGIC, MIN_VERSION, NORMALISATION_VERSION,
    VERSION,
};
