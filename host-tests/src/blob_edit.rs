//! Reading and editing a model blob's words in tests: header fields, the
//! section table, op records, and the CRC recomputed after a change so that
//! it reaches the checks behind it.

use panoloc::format::{crc32_skipping, field, HEADER_BYTES, OP_RECORD_BYTES, SECTION_ENTRY_BYTES};

/// The little-endian word at byte `at`.
pub fn get(blob: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(blob[at..at + 4].try_into().unwrap())
}

/// Writes the little-endian word `value` at byte `at`.
pub fn put(blob: &mut [u8], at: usize, value: u32) {
    blob[at..at + 4].copy_from_slice(&value.to_le_bytes());
}

/// Recomputes the CRC stored at byte `crc` (a model's or a database's).
pub fn fix_crc(blob: &mut [u8], crc: usize) {
    let sum = crc32_skipping(blob, crc);
    put(blob, crc, sum);
}

/// `blob` with its model CRC recomputed.
pub fn with_crc(mut blob: Vec<u8>) -> Vec<u8> {
    fix_crc(&mut blob, field::CRC);
    blob
}

/// A copy of `blob` changed by `f`, with the CRC recomputed.
pub fn edit(blob: &[u8], f: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut b = blob.to_vec();
    f(&mut b);
    with_crc(b)
}

/// One section-table entry.
#[derive(Clone, Copy, Debug)]
pub struct Entry {
    /// The dtype code.
    pub dtype: u32,
    /// Byte offset of the section.
    pub offset: usize,
    /// Its length in bytes.
    pub bytes: usize,
    /// Its element count.
    pub elems: usize,
}

impl Entry {
    /// The byte after the section.
    pub fn end(&self) -> usize {
        self.offset + self.bytes
    }
}

/// Byte offset of section-table entry `index`.
pub fn entry_at(index: usize) -> usize {
    HEADER_BYTES + index * SECTION_ENTRY_BYTES
}

/// The section table of `blob`.
pub fn sections(blob: &[u8]) -> Vec<Entry> {
    (0..get(blob, field::SECTION_COUNT) as usize)
        .map(|i| {
            let at = entry_at(i);
            Entry {
                dtype: get(blob, at),
                offset: get(blob, at + 4) as usize,
                bytes: get(blob, at + 8) as usize,
                elems: get(blob, at + 12) as usize,
            }
        })
        .collect()
}

/// Number of op records.
pub fn op_count(blob: &[u8]) -> usize {
    sections(blob)[0].elems
}

/// Byte offset of word `word` of op record `op`.
pub fn op_word(blob: &[u8], op: usize, word: usize) -> usize {
    sections(blob)[0].offset + op * OP_RECORD_BYTES + word * 4
}

/// The 16 words of op record `op`.
pub fn op(blob: &[u8], op: usize) -> [u32; 16] {
    core::array::from_fn(|w| get(blob, op_word(blob, op, w)))
}

/// Index of the first op for which `pred` holds.
pub fn find_op(blob: &[u8], pred: impl Fn(&[u32; 16]) -> bool) -> usize {
    (0..op_count(blob))
        .find(|&i| pred(&op(blob, i)))
        .expect("no op matches")
}
