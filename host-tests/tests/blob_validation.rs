//! Blob validation on real blobs: every truncation, corruption and structural
//! inconsistency must be reported as the right [`Error`], never as a panic.
//!
//! The blobs are produced once per test binary by the real weights-tool
//! conversion of the committed golden checkpoints (64 x 128 spherical image
//! autoencoder in f32 and f16, point autoencoder in f32; for the int8 point
//! tail of format version 2, both point models in int8). Structural mutations
//! recompute the CRC so that they reach the checks behind it.

use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use host_tests::blob_edit::{
    edit, entry_at, find_op, get, op, op_count, op_word, put, sections, with_crc, Entry,
};
use panoloc::format::{
    field, DType, Precision, ARENA_ALIGN, HEADER_BYTES, MAX_SECTIONS, OP_RECORD_BYTES,
};
use panoloc::graph::{flag, opcode, MAX_DIM, NONE, QPARAM_HEAD};
use panoloc::kernels::vlad::int8::{SE_MAX_ROWS, VLAD_MAX_POINTS};
use panoloc::sphere::{EXCEPTION_OUTSIDE, OUTSIDE, SPHERE_Q};
use panoloc::{Branch, Error, Model};
use weights_tool::{convert, AlignedBytes, ConvertOptions, ImportOptions};

/// A 16-byte aligned offset far beyond any blob or arena.
const FAR: u32 = !15;

const OPTS: ImportOptions = host_tests::GOLDEN_OPTS;

// ---------------------------------------------------------------------------
// Blobs and helpers
// ---------------------------------------------------------------------------

struct Blobs {
    image: Vec<u8>,
    image_f16: Vec<u8>,
    points: Vec<u8>,
    points_i8: Vec<u8>,
    points_plain_i8: Vec<u8>,
}

fn blobs() -> &'static Blobs {
    static BLOBS: OnceLock<Blobs> = OnceLock::new();
    BLOBS.get_or_init(|| {
        let conv = |name: &str, precision| {
            convert(
                &host_tests::golden(name),
                &ConvertOptions::float(OPTS, precision),
            )
            .unwrap_or_else(|e| panic!("converting {name}: {e:#}"))
            .0
        };
        let calib = host_tests::point_inputs(&host_tests::golden("extra_points.npy"))
            .expect("golden calibration points");
        let int8 = |name: &str| {
            convert(
                &host_tests::golden(name),
                &ConvertOptions::int8(OPTS, &calib[..8]),
            )
            .unwrap_or_else(|e| panic!("converting {name} to int8: {e:#}"))
            .0
        };
        Blobs {
            image: conv("image_ae_spherical.pth.tar", Precision::F32),
            image_f16: conv("image_ae_spherical.pth.tar", Precision::F16),
            points: conv("point_ae.ckpt", Precision::F32),
            points_i8: int8("point_ae.ckpt"),
            points_plain_i8: int8("point_plain.ckpt"),
        }
    })
}

/// The f32 spherical image blob.
fn image() -> &'static [u8] {
    &blobs().image
}

/// The f16 spherical image blob.
fn image_f16() -> &'static [u8] {
    &blobs().image_f16
}

/// The f32 point-cloud blob.
fn points() -> &'static [u8] {
    &blobs().points
}

/// The int8 point blobs (format version 2): with squeeze-and-excitation
/// (SQUEEZE_EXCITE_I8 then a gated NETVLAD_I8) and without (NETVLAD_I8 alone).
fn int8_point_blobs() -> [(&'static str, &'static [u8]); 2] {
    [
        ("points ae int8", &blobs().points_i8),
        ("points plain int8", &blobs().points_plain_i8),
    ]
}

/// All three blobs with a name for messages.
fn all_blobs() -> [(&'static str, &'static [u8]); 3] {
    [
        ("image f32", image()),
        ("image f16", image_f16()),
        ("points f32", points()),
    ]
}

/// A copy of `blob` with the byte at `at` inverted (CRC left stale).
fn flipped(blob: &[u8], at: usize) -> Vec<u8> {
    let mut b = blob.to_vec();
    b[at] ^= 0xFF;
    b
}

/// Validates `bytes` at a 16-byte aligned address.
fn load(bytes: &[u8]) -> Result<(), Error> {
    let aligned = AlignedBytes::new(bytes);
    Model::from_blob(aligned.bytes()).map(|_| ())
}

/// Asserts that loading `bytes` fails with exactly `want`.
#[track_caller]
fn expect(bytes: &[u8], want: Error, what: &str) {
    assert_eq!(load(bytes), Err(want), "{what}");
}

fn geometry(r: &[u32; 16]) -> (usize, usize, usize, usize, usize, usize, usize) {
    let (h, w) = (r[6] as usize, r[7] as usize);
    let (k, s) = ((r[10] & 0xFF) as usize, ((r[10] >> 8) & 0xFF) as usize);
    (h, w, k, s, h.div_ceil(s), w.div_ceil(s), k * k)
}

// ---------------------------------------------------------------------------
// Sanity
// ---------------------------------------------------------------------------

/// The unmodified blobs load, and recomputing their CRC changes nothing.
#[test]
fn real_blobs_load_and_crc_round_trips() {
    for (name, blob) in all_blobs() {
        assert_eq!(load(blob), Ok(()), "{name}");
        assert_eq!(with_crc(blob.to_vec()), blob, "{name}: CRC recomputed");
    }
}

// ---------------------------------------------------------------------------
// 1. Truncation and length
// ---------------------------------------------------------------------------

/// A blob cut at 0, 1, 63, 64, the end of the section table, every section
/// start and end, and len - 1 is `Truncated`.
#[test]
fn truncation_at_every_boundary_is_truncated() {
    for (name, blob) in all_blobs() {
        let secs = sections(blob);
        let mut cuts = vec![0, 1, 63, 64, entry_at(secs.len()), blob.len() - 1];
        for s in &secs {
            cuts.extend([s.offset, s.end()]);
        }
        cuts.retain(|&c| c < blob.len());
        cuts.sort_unstable();
        cuts.dedup();
        for cut in cuts {
            expect(
                &blob[..cut],
                Error::Truncated,
                &format!("{name} cut at {cut}"),
            );
        }
    }
}

/// One byte appended is `LengthMismatch`.
#[test]
fn appended_byte_is_length_mismatch() {
    for (name, blob) in all_blobs() {
        for extra in [0u8, 0xFF] {
            let mut longer = blob.to_vec();
            longer.push(extra);
            expect(&longer, Error::LengthMismatch, name);
        }
    }
}

// ---------------------------------------------------------------------------
// 2. Single-byte corruption (CRC left stale)
// ---------------------------------------------------------------------------

/// Any byte of the magic flipped is `BadMagic`.
#[test]
fn magic_flip_is_bad_magic() {
    for (name, blob) in all_blobs() {
        for at in 0..8 {
            expect(
                &flipped(blob, at),
                Error::BadMagic,
                &format!("{name} byte {at}"),
            );
        }
    }
}

/// Any byte of the version flipped is `UnsupportedVersion`.
#[test]
fn version_flip_is_unsupported_version() {
    for (name, blob) in all_blobs() {
        for at in field::VERSION..field::VERSION + 4 {
            let what = format!("{name} byte {at}");
            expect(&flipped(blob, at), Error::UnsupportedVersion, &what);
        }
    }
}

/// A changed `total_bytes` is `Truncated` when it claims more than the buffer
/// (or less than a header) and `LengthMismatch` when it claims less.
#[test]
fn total_bytes_flip_is_truncated_or_length_mismatch() {
    for (name, blob) in all_blobs() {
        let (mut longer, mut shorter) = (0, 0);
        for at in field::TOTAL_BYTES..field::TOTAL_BYTES + 4 {
            for mask in [0x01u8, 0x10, 0x80, 0xFF] {
                let mut b = blob.to_vec();
                b[at] ^= mask;
                let total = get(&b, field::TOTAL_BYTES) as usize;
                let want = if total > blob.len() || total < HEADER_BYTES {
                    longer += 1;
                    Error::Truncated
                } else {
                    shorter += 1;
                    Error::LengthMismatch
                };
                expect(
                    &b,
                    want,
                    &format!("{name} byte {at} ^ {mask:#x} -> {total}"),
                );
            }
        }
        assert!(longer > 0 && shorter > 0, "{name}: both directions tested");
    }
}

/// Any byte of the CRC flipped is `BadChecksum`.
#[test]
fn crc_flip_is_bad_checksum() {
    for (name, blob) in all_blobs() {
        for at in field::CRC..field::CRC + 4 {
            expect(
                &flipped(blob, at),
                Error::BadChecksum,
                &format!("{name} byte {at}"),
            );
        }
    }
}

/// Any byte of every other header field (including the reserved word) flipped
/// is `BadChecksum`: the CRC covers the whole header.
#[test]
fn header_field_flip_is_bad_checksum() {
    let fields = [
        ("branch", field::BRANCH, 4),
        ("flags", field::FLAGS, 4),
        ("section_count", field::SECTION_COUNT, 4),
        ("arena_bytes", field::ARENA_BYTES, 4),
        ("input_offset", field::INPUT_OFFSET, 4),
        ("input_dims", field::INPUT_DIMS, 12),
        ("output_offset", field::OUTPUT_OFFSET, 4),
        ("descriptor_len", field::DESCRIPTOR_LEN, 4),
        ("norm_section", field::NORM_SECTION, 4),
    ];
    for (name, blob) in all_blobs() {
        for (field_name, start, len) in fields {
            for at in start..start + len {
                let what = format!("{name} {field_name} byte {at}");
                expect(&flipped(blob, at), Error::BadChecksum, &what);
            }
        }
    }
}

/// Any byte of every section-table entry flipped is `BadChecksum`.
#[test]
fn section_table_flip_is_bad_checksum() {
    for (name, blob) in all_blobs() {
        for at in HEADER_BYTES..entry_at(sections(blob).len()) {
            expect(
                &flipped(blob, at),
                Error::BadChecksum,
                &format!("{name} byte {at}"),
            );
        }
    }
}

/// The first, middle and last byte of every non-empty section flipped is
/// `BadChecksum`.
#[test]
fn payload_flip_is_bad_checksum() {
    for (name, blob) in all_blobs() {
        for (i, s) in sections(blob)
            .iter()
            .enumerate()
            .filter(|(_, s)| s.bytes > 0)
        {
            for at in [s.offset, s.offset + s.bytes / 2, s.end() - 1] {
                let what = format!("{name} section {i} byte {at}");
                expect(&flipped(blob, at), Error::BadChecksum, &what);
            }
        }
    }
}

// ---------------------------------------------------------------------------
// 3. Structural checks behind the CRC
// ---------------------------------------------------------------------------

/// Unknown branch, unknown flag bits and unknown precision are `BadHeader`.
#[test]
fn bad_branch_flags_precision_are_bad_header() {
    for (name, blob) in all_blobs() {
        for branch in [0, 3, 7, u32::MAX] {
            let b = edit(blob, |b| put(b, field::BRANCH, branch));
            expect(&b, Error::BadHeader, &format!("{name} branch {branch}"));
        }
        let flags = get(blob, field::FLAGS);
        for bit in (2..8).chain(16..32) {
            let b = edit(blob, |b| put(b, field::FLAGS, flags | 1 << bit));
            expect(&b, Error::BadHeader, &format!("{name} flag bit {bit}"));
        }
        for code in [3, 9, 0xFF] {
            let b = edit(blob, |b| {
                put(b, field::FLAGS, (flags & !0xFF00) | code << 8)
            });
            expect(&b, Error::BadHeader, &format!("{name} precision {code}"));
        }
    }
}

/// `section_count` 0 or above `MAX_SECTIONS` is `BadHeader`; a count larger
/// than the real table (or than the blob) or smaller is `BadSection`.
#[test]
fn bad_section_count() {
    for (name, blob) in all_blobs() {
        let count = get(blob, field::SECTION_COUNT);
        for bad in [0, MAX_SECTIONS as u32 + 1, u32::MAX] {
            let b = edit(blob, |b| put(b, field::SECTION_COUNT, bad));
            expect(&b, Error::BadHeader, &format!("{name} count {bad}"));
        }
        for bad in [count + 1, count - 1, MAX_SECTIONS as u32] {
            let b = edit(blob, |b| put(b, field::SECTION_COUNT, bad));
            expect(&b, Error::BadSection, &format!("{name} count {bad}"));
        }
        // A blob cut right after its table, declaring MAX_SECTIONS: the table
        // itself runs past the end.
        let table_end = entry_at(count as usize);
        let short = edit(&blob[..table_end], |b| {
            put(b, field::TOTAL_BYTES, table_end as u32);
            put(b, field::SECTION_COUNT, MAX_SECTIONS as u32);
        });
        expect(
            &short,
            Error::BadSection,
            &format!("{name} table past the end"),
        );
    }
}

/// Input and output offsets misaligned or beyond the arena, a zero descriptor,
/// wrong input dims, a too small arena and a nonzero reserved word are
/// `BadHeader`.
#[test]
fn bad_offsets_dims_descriptor_reserved_are_bad_header() {
    for (name, blob) in all_blobs() {
        let arena = get(blob, field::ARENA_BYTES);
        let input = get(blob, field::INPUT_OFFSET);
        let output = get(blob, field::OUTPUT_OFFSET);
        let dims: [u32; 3] = core::array::from_fn(|i| get(blob, field::INPUT_DIMS + 4 * i));
        let mut cases: Vec<(String, usize, u32)> = vec![
            ("input misaligned".into(), field::INPUT_OFFSET, input + 4),
            ("input at arena end".into(), field::INPUT_OFFSET, arena),
            ("input far".into(), field::INPUT_OFFSET, FAR),
            ("output misaligned".into(), field::OUTPUT_OFFSET, output + 8),
            ("output at arena end".into(), field::OUTPUT_OFFSET, arena),
            ("output far".into(), field::OUTPUT_OFFSET, FAR),
            ("descriptor 0".into(), field::DESCRIPTOR_LEN, 0),
            (
                "descriptor past arena".into(),
                field::DESCRIPTOR_LEN,
                arena / 4 + 1,
            ),
            ("descriptor huge".into(), field::DESCRIPTOR_LEN, u32::MAX),
            ("arena 0".into(), field::ARENA_BYTES, 0),
            ("arena 64".into(), field::ARENA_BYTES, 64),
            ("norm_section 1".into(), field::NORM_SECTION, 1),
            ("norm_section max".into(), field::NORM_SECTION, u32::MAX),
        ];
        for (i, &d) in dims.iter().enumerate() {
            let at = field::INPUT_DIMS + 4 * i;
            cases.push((format!("dim {i} max"), at, u32::MAX));
            if d != 0 {
                cases.push((format!("dim {i} zero"), at, 0));
            }
        }
        // The fixed dims: 3 channels of an image, 3 coordinates and a zero
        // third dim of a point cloud.
        if dims[0] == 3 {
            cases.push(("4 channels".into(), field::INPUT_DIMS, 4));
        } else {
            cases.push(("4 coordinates".into(), field::INPUT_DIMS + 4, 4));
            cases.push(("third dim 1".into(), field::INPUT_DIMS + 8, 1));
        }
        for (what, at, value) in cases {
            let b = edit(blob, |b| put(b, at, value));
            expect(&b, Error::BadHeader, &format!("{name} {what} = {value}"));
        }
    }
}

/// The largest arena the header can declare loads where a slice can be that
/// long (64-bit) and is `BadHeader` where it cannot (32-bit); either way
/// `Model::arena_bytes` does not overflow.
#[test]
fn largest_arena_loads_or_is_bad_header_and_never_overflows() {
    for (name, blob) in all_blobs() {
        let b = edit(blob, |b| put(b, field::ARENA_BYTES, u32::MAX));
        let aligned = AlignedBytes::new(&b);
        match panoloc::Model::from_blob(aligned.bytes()) {
            Ok(model) => assert!(model.arena_bytes() >= u32::MAX as usize, "{name}"),
            Err(e) => assert_eq!(e, Error::BadHeader, "{name}"),
        }
    }
}

/// KNOWN CORE GAP: the header's input dims, input offset, output offset and
/// descriptor length are only checked against the arena size, not against the
/// op graph, so a blob whose header disagrees with its ops loads and runs,
/// silently computing a wrong descriptor. These should be `BadHeader`.
#[test]
fn header_inconsistent_with_graph_is_bad_header() {
    let mut wrong = Vec::new();
    for (name, blob) in all_blobs() {
        let dims: [u32; 3] = core::array::from_fn(|i| get(blob, field::INPUT_DIMS + 4 * i));
        let desc = get(blob, field::DESCRIPTOR_LEN);
        let mut cases = vec![
            ("descriptor - 1", field::DESCRIPTOR_LEN, desc - 1),
            ("descriptor + 4", field::DESCRIPTOR_LEN, desc + 4),
            (
                "output + 16",
                field::OUTPUT_OFFSET,
                get(blob, field::OUTPUT_OFFSET) + 16,
            ),
            (
                "input + 16",
                field::INPUT_OFFSET,
                get(blob, field::INPUT_OFFSET) + 16,
            ),
        ];
        if dims[0] == 3 {
            cases.push(("height + 1", field::INPUT_DIMS + 4, dims[1] + 1));
            cases.push(("height / 2", field::INPUT_DIMS + 4, dims[1] / 2));
            cases.push(("width / 2", field::INPUT_DIMS + 8, dims[2] / 2));
        } else {
            cases.push(("points + 1", field::INPUT_DIMS, dims[0] + 1));
            cases.push(("points / 2", field::INPUT_DIMS, dims[0] / 2));
        }
        for (what, at, value) in cases {
            let got = load(&edit(blob, |b| put(b, at, value)));
            if got != Err(Error::BadHeader) {
                wrong.push(format!("{name} {what} = {value}: {got:?}"));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "accepted inconsistent headers:\n{}",
        wrong.join("\n")
    );
}

/// An arena that holds the input and output but not the plan is `BadGraph`;
/// one larger than planned is `BadHeader` (the header states the plan's).
#[test]
fn arena_smaller_than_plan_is_bad_graph() {
    for (name, blob) in all_blobs() {
        let dims: [usize; 3] =
            core::array::from_fn(|i| get(blob, field::INPUT_DIMS + 4 * i) as usize);
        let input_end = get(blob, field::INPUT_OFFSET) as usize
            + dims.iter().map(|&d| d.max(1)).product::<usize>() * 4;
        let output_end =
            (get(blob, field::OUTPUT_OFFSET) + 4 * get(blob, field::DESCRIPTOR_LEN)) as usize;
        let arena = get(blob, field::ARENA_BYTES) as usize;
        let minimal = input_end.max(output_end).next_multiple_of(16);
        assert!(minimal < arena, "{name}: plan uses more than in/out");
        let b = edit(blob, |b| put(b, field::ARENA_BYTES, minimal as u32));
        expect(&b, Error::BadGraph, &format!("{name} arena {minimal}"));
        let b = edit(blob, |b| put(b, field::ARENA_BYTES, arena as u32 + 16));
        expect(&b, Error::BadHeader, &format!("{name} arena {arena} + 16"));
    }
}

/// Every kind of bad section-table entry, for every section of the f32 image
/// and point blobs (the f16 image has the same layout): unknown dtype,
/// Ops outside section 0 (or not at 0), misaligned offset, offset past the end,
/// bytes != elems * size, overlap with the previous section, nonzero padding.
#[test]
fn bad_section_entries_are_bad_section() {
    for (name, blob) in [("image f32", image()), ("points f32", points())] {
        let secs = sections(blob);
        let len = blob.len() as u32;
        for (i, s) in secs.iter().enumerate() {
            let at = entry_at(i);
            let mut cases: Vec<(&str, usize, u32)> = vec![
                ("dtype 0", at, 0),
                ("dtype 8", at, 8),
                ("dtype max", at, u32::MAX),
                ("offset + 8", at + 4, s.offset as u32 + 8),
                ("offset + 4", at + 4, s.offset as u32 + 4),
                ("offset past end", at + 4, len + 16),
                ("offset far", at + 4, FAR),
                ("bytes + 4", at + 8, s.bytes as u32 + 4),
                ("bytes max", at + 8, u32::MAX),
                ("elems + 1", at + 12, s.elems as u32 + 1),
                ("elems max", at + 12, u32::MAX),
            ];
            if i == 0 {
                cases.push(("ops as f32", at, DType::F32.code()));
            } else {
                cases.push(("ops outside 0", at, DType::Ops.code()));
                let prev = secs[i - 1];
                if prev.bytes > 0 && s.offset >= 16 && s.offset - 16 < prev.end() {
                    cases.push(("overlap previous", at + 4, s.offset as u32 - 16));
                }
            }
            for (what, field_at, value) in cases {
                let b = edit(blob, |b| put(b, field_at, value));
                expect(&b, Error::BadSection, &format!("{name} section {i} {what}"));
            }
            // Shrink the section by 16 bytes (one record for Ops): the freed
            // bytes become padding, which must be zero.
            let dt = DType::from_code(s.dtype).unwrap();
            let step = if dt == DType::Ops {
                OP_RECORD_BYTES
            } else {
                16
            };
            if s.bytes >= step {
                let b = edit(blob, |b| {
                    put(b, at + 8, (s.bytes - step) as u32);
                    put(b, at + 12, ((s.bytes - step) / dt.size()) as u32);
                    b[s.end() - 1] = 0xA5;
                });
                expect(
                    &b,
                    Error::BadSection,
                    &format!("{name} section {i} nonzero padding"),
                );
            }
        }
    }
}

/// Zero padding is accepted by the section table; a weight section shrunk that
/// way then no longer matches its op: `BadGraph`.
#[test]
fn zero_padded_shrunk_weight_is_bad_graph() {
    for (name, blob) in all_blobs() {
        let r = op(blob, 0);
        let w = r[11] as usize;
        let s = sections(blob)[w];
        let size = DType::from_code(s.dtype).unwrap().size();
        let b = edit(blob, |b| {
            put(b, entry_at(w) + 8, (s.bytes - 16) as u32);
            put(b, entry_at(w) + 12, ((s.bytes - 16) / size) as u32);
            b[s.end() - 16..s.end()].fill(0);
        });
        expect(&b, Error::BadGraph, &format!("{name} section {w} shrunk"));
    }
}

/// Op records: a nonzero reserved word 15 (every op), an unknown opcode, a
/// zero or too large dim (every used dim of every op), a section index out of
/// range, missing or of the wrong dtype or length, arena offsets beyond the
/// arena or misaligned, and overlapping regions are `BadGraph`. Every op of
/// the f32 image and point blobs (the f16 image has the same ops).
#[test]
fn bad_op_records_are_bad_graph() {
    for (name, blob) in [("image f32", image()), ("points f32", points())] {
        let count = get(blob, field::SECTION_COUNT);
        let arena = get(blob, field::ARENA_BYTES);
        let secs = sections(blob);
        for i in 0..op_count(blob) {
            let r = op(blob, i);
            let at = |word| op_word(blob, i, word);
            let mut cases: Vec<(String, usize, u32)> = vec![
                ("reserved 1".into(), at(15), 1),
                ("reserved max".into(), at(15), u32::MAX),
                ("opcode 0".into(), at(0), 0),
                ("opcode 9".into(), at(0), 9),
                ("opcode max".into(), at(0), u32::MAX),
                (
                    "relu|sigmoid".into(),
                    at(1),
                    r[1] | flag::RELU | flag::SIGMOID,
                ),
                ("src at arena end".into(), at(2), arena),
                ("src misaligned".into(), at(2), r[2] + 4),
                ("src far".into(), at(2), FAR),
                ("dst at arena end".into(), at(3), arena),
                ("dst misaligned".into(), at(3), r[3] + 4),
                ("dst NONE".into(), at(3), NONE),
            ];
            // Every dim the op uses (unused dims are 0 in the writer's records).
            for (d, _) in r[6..10].iter().enumerate().filter(|(_, &v)| v != 0) {
                cases.push((format!("dim {d} zero"), at(6 + d), 0));
                let big = MAX_DIM as u32 + 1;
                cases.push((format!("dim {d} > MAX_DIM"), at(6 + d), big));
            }
            if r[4] != NONE {
                cases.push(("scratch NONE".into(), at(4), NONE));
                cases.push(("scratch at arena end".into(), at(4), arena));
            }
            // Required weight / bias sections (s0; s1 where every op needs it).
            if r[11] != NONE {
                cases.push(("s0 = count".into(), at(11), count));
                cases.push(("s0 = NONE - 1".into(), at(11), NONE - 1));
                cases.push(("s0 = NONE".into(), at(11), NONE));
                cases.push(("s0 = ops section".into(), at(11), 0));
                // A section with a different element count.
                let other = (1..secs.len())
                    .find(|&j| secs[j].elems != secs[r[11] as usize].elems)
                    .unwrap() as u32;
                cases.push((format!("s0 = section {other}"), at(11), other));
            }
            if r[12] != NONE {
                cases.push(("s1 = count".into(), at(12), count));
            }
            // An op with src and dst distinct gets them overlapping.
            if r[2] != r[3] {
                cases.push(("dst = src".into(), at(3), r[2]));
            }
            if r[0] == opcode::SQUEEZE_EXCITE {
                cases.push(("in place dst moved".into(), at(3), r[2] + 16));
            }
            if r[0] == opcode::CONV || r[0] == opcode::MAX_POOL {
                let g = r[10];
                cases.push(("k even".into(), at(10), (g & !0xFF) | 2));
                cases.push(("k 0".into(), at(10), g & !0xFF));
                cases.push(("stride 0".into(), at(10), g & !0xFF00));
                cases.push(("geometry top byte".into(), at(10), g | 1 << 24));
                if r[1] & flag::SPHERICAL != 0 {
                    cases.push(("spherical pad".into(), at(10), g | 1 << 16));
                    cases.push((
                        "spherical flag cleared".into(),
                        at(1),
                        r[1] & !flag::SPHERICAL,
                    ));
                    cases.push(("rows NONE".into(), at(13), NONE));
                    cases.push(("rows = weight".into(), at(13), r[11]));
                }
            }
            if r[0] == opcode::CONV && r[1] & flag::RESIDUAL == 0 {
                cases.push(("aux without residual".into(), at(5), 0));
            }
            if r[0] == opcode::CONV && r[1] & flag::RESIDUAL != 0 {
                cases.push(("residual NONE".into(), at(5), NONE));
            }
            if r[0] == opcode::TRANSFORM {
                cases.push(("matrix NONE".into(), at(5), NONE));
            }
            if r[0] == opcode::MAX_POOL {
                cases.push(("pool relu".into(), at(1), r[1] | flag::RELU));
                cases.push(("pool exceptions".into(), at(14), r[13]));
            }
            for (what, word_at, value) in cases {
                let b = edit(blob, |b| put(b, word_at, value));
                let what = format!("{name} op {i} (opcode {}) {what} = {value:#x}", r[0]);
                expect(&b, Error::BadGraph, &what);
            }
        }
    }
}

/// A weight or bias section whose dtype is changed to a same-sized integer
/// type, or a table section changed to a float type, is `BadGraph` (the section
/// table itself is still consistent).
#[test]
fn section_of_wrong_dtype_is_bad_graph() {
    for (name, blob) in all_blobs() {
        let secs = sections(blob);
        let first = op(blob, 0);
        let mut cases = vec![(first[11] as usize, "weight"), (first[12] as usize, "bias")];
        if first[0] == opcode::CONV {
            cases.push((first[13] as usize, "rows table"));
            cases.push((first[14] as usize, "exceptions table"));
        }
        let f16 = (0..op_count(blob))
            .map(|i| op(blob, i)[11])
            .find(|&s| s != NONE && secs[s as usize].dtype == DType::F16.code());
        if let Some(s) = f16 {
            cases.push((s as usize, "f16 weight"));
        }
        for (index, what) in cases {
            let swapped = match DType::from_code(secs[index].dtype).unwrap() {
                DType::F32 => DType::U32,
                DType::U32 => DType::F32,
                DType::F16 => DType::U16,
                DType::U16 => DType::F16,
                DType::I32 => DType::U32,
                DType::I8 => DType::I8,
                DType::Ops => unreachable!(),
            };
            let b = edit(blob, |b| put(b, entry_at(index), swapped.code()));
            expect(
                &b,
                Error::BadGraph,
                &format!("{name} {what} section {index} as {swapped:?}"),
            );
        }
    }
}

/// The first spherical CONV with at least two exception records: (op index,
/// record, rows section, exceptions section).
fn nearest_conv(blob: &[u8]) -> (usize, [u32; 16], Entry, Entry) {
    let secs = sections(blob);
    let i = find_op(blob, |r| {
        r[0] == opcode::CONV && r[1] & flag::SPHERICAL != 0 && secs[r[14] as usize].elems >= 8
    });
    let r = op(blob, i);
    (i, r, secs[r[13] as usize], secs[r[14] as usize])
}

/// Inconsistent nearest tables (spherical CONV) are `BadTable`: a row `iy >= h`,
/// an `off_q` past the period, exceptions unsorted, duplicated or out of range,
/// an exception on an OUTSIDE row, a rows table of the wrong length.
#[test]
fn bad_nearest_tables_are_bad_table() {
    for (name, blob) in [("image f32", image()), ("image f16", image_f16())] {
        let (i, r, rows, ex) = nearest_conv(blob);
        let (h, w, _, _, out_h, out_w, taps) = geometry(&r);
        let rec = |n: usize| rows.offset + n * 8;
        let inside = (0..rows.elems / 2)
            .find(|&n| get(blob, rec(n)) != OUTSIDE)
            .unwrap();
        let exc = |n: usize, f: usize| ex.offset + n * 8 + f * 2;
        let last = ex.elems / 4 - 1;
        let put16 =
            |b: &mut Vec<u8>, at: usize, v: u16| b[at..at + 2].copy_from_slice(&v.to_le_bytes());
        let get16 = |at: usize| u16::from_le_bytes([blob[at], blob[at + 1]]);
        let period = (w as u32) << SPHERE_Q;
        let what = |s: &str| format!("{name} op {i} {s}");

        let cases: Vec<(&str, Vec<u8>)> = vec![
            ("iy = h", edit(blob, |b| put(b, rec(inside), h as u32))),
            (
                "iy = OUTSIDE - 1",
                edit(blob, |b| put(b, rec(inside), OUTSIDE - 1)),
            ),
            (
                "off_q = period",
                edit(blob, |b| put(b, rec(inside) + 4, period)),
            ),
            (
                "off_q max",
                edit(blob, |b| put(b, rec(inside) + 4, u32::MAX)),
            ),
            (
                "exceptions swapped",
                edit(blob, |b| {
                    let (a, c) = (exc(0, 0), exc(1, 0));
                    let first: Vec<u8> = b[a..a + 8].to_vec();
                    b.copy_within(c..c + 8, a);
                    b[c..c + 8].copy_from_slice(&first);
                }),
            ),
            (
                "exception duplicated",
                edit(blob, |b| {
                    let (a, c) = (exc(0, 0), exc(1, 0));
                    b.copy_within(a..a + 8, c);
                }),
            ),
            (
                "exception ho = out_h",
                edit(blob, |b| put16(b, exc(last, 0), out_h as u16)),
            ),
            (
                "exception t = taps",
                edit(blob, |b| put16(b, exc(last, 1), taps as u16)),
            ),
            (
                "exception wo = out_w",
                edit(blob, |b| put16(b, exc(last, 2), out_w as u16)),
            ),
            (
                "exception ix = w",
                edit(blob, |b| put16(b, exc(last, 3), w as u16)),
            ),
            (
                "exception on OUTSIDE row",
                edit(blob, |b| {
                    let (ho, t) = (get16(exc(0, 0)) as usize, get16(exc(0, 1)) as usize);
                    put(b, rec(ho * taps + t), OUTSIDE);
                }),
            ),
        ];
        for (s, b) in cases {
            expect(&b, Error::BadTable, &what(s));
        }
        // The rows table of a differently shaped layer: wrong length.
        let secs = sections(blob);
        let other = (0..op_count(blob))
            .map(|j| op(blob, j)[13])
            .find(|&s| s != NONE && s != r[13] && secs[s as usize].elems != rows.elems)
            .unwrap();
        let b = edit(blob, |b| put(b, op_word(blob, i, 13), other));
        expect(&b, Error::BadTable, &what("rows of another layer"));

        // Positive control: an exception reading zero is a valid table.
        let b = edit(blob, |b| put16(b, exc(last, 3), EXCEPTION_OUTSIDE));
        assert_eq!(load(&b), Ok(()), "{}", what("exception ix = OUTSIDE"));
    }
}

/// Inconsistent bilinear tables (spherical MAX_POOL) are `BadTable`: `y0` out
/// of `-1..h`, `wy` outside `[0, 1)` or not finite, `off_q` past the period,
/// a rows table of the wrong length.
#[test]
fn bad_bilinear_tables_are_bad_table() {
    for (name, blob) in [("image f32", image()), ("image f16", image_f16())] {
        let i = find_op(blob, |r| {
            r[0] == opcode::MAX_POOL && r[1] & flag::SPHERICAL != 0
        });
        let r = op(blob, i);
        let (h, w, ..) = geometry(&r);
        let rows = sections(blob)[r[13] as usize];
        let mid = rows.offset + (rows.elems / 3 / 2) * 12;
        let period = (w as u32) << SPHERE_Q;
        let cases: [(&str, usize, u32); 10] = [
            ("y0 = -2", mid, -2i32 as u32),
            ("y0 = h", mid, h as u32),
            ("y0 = i32::MIN", mid, i32::MIN as u32),
            ("wy = 1", mid + 4, 1.0f32.to_bits()),
            ("wy = -0.25", mid + 4, (-0.25f32).to_bits()),
            ("wy = NaN", mid + 4, f32::NAN.to_bits()),
            ("wy = inf", mid + 4, f32::INFINITY.to_bits()),
            ("off_q = period", mid + 8, period),
            ("off_q max", mid + 8, u32::MAX),
            (
                "rows = nearest rows",
                op_word(blob, i, 13),
                nearest_conv(blob).1[13],
            ),
        ];
        for (what, at, value) in cases {
            let b = edit(blob, |b| put(b, at, value));
            expect(&b, Error::BadTable, &format!("{name} op {i} {what}"));
        }
        // Positive control: -0.0 is in [0, 1).
        let b = edit(blob, |b| put(b, mid + 4, (-0.0f32).to_bits()));
        assert_eq!(load(&b), Ok(()), "{name}: wy = -0.0");
    }
}

// ---------------------------------------------------------------------------
// 4. Alignment of the blob
// ---------------------------------------------------------------------------

/// A valid blob at an address that is not 64-byte aligned
/// (`panoloc::aligned::ALIGN`) is `Misaligned`.
#[test]
fn misaligned_blob_is_misaligned() {
    for (name, blob) in all_blobs() {
        for shift in [1, 4, 8, 15, 16, 32, 48, 63] {
            let mut padded = vec![0u8; shift];
            padded.extend_from_slice(blob);
            let aligned = AlignedBytes::new(&padded);
            let at = &aligned.bytes()[shift..];
            assert_eq!(
                Model::from_blob(at).err(),
                Some(Error::Misaligned),
                "{name} at +{shift}"
            );
        }
    }
}

// ---------------------------------------------------------------------------
// 5. Run-time errors
// ---------------------------------------------------------------------------

fn image_input(len: usize) -> Vec<f32> {
    (0..len).map(|i| ((i % 97) as f32 - 48.0) / 40.0).collect()
}

fn point_input(len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 37 % 101) as f32 - 50.0) / 5.0)
        .collect()
}

/// Runs `model` on `input` for its branch.
fn embed(model: &Model<'_>, input: &[f32], arena: &mut [u8], out: &mut [f32]) -> Result<(), Error> {
    match model.header().branch {
        Branch::Image => model.embed_image(input, arena, out),
        Branch::Points => model.embed_points(input, arena, out),
    }
}

/// Wrong input lengths are `WrongInputSize`, wrong output lengths
/// `WrongOutputSize`, for both branches.
#[test]
fn wrong_input_or_output_size() {
    for (name, blob) in all_blobs() {
        let aligned = AlignedBytes::new(blob);
        let model = Model::from_blob(aligned.bytes()).unwrap();
        let (n, d) = (model.input_len(), model.descriptor_len());
        let mut arena = vec![0u8; model.arena_bytes()];
        let good = image_input(n);
        for len in [0, 1, n - 1, n + 1, 2 * n] {
            let mut out = vec![0.0; d];
            let got = embed(&model, &image_input(len), &mut arena, &mut out);
            assert_eq!(got, Err(Error::WrongInputSize), "{name} input {len}");
        }
        for len in [0, 1, d - 1, d + 1] {
            let mut out = vec![0.0; len];
            let got = embed(&model, &good, &mut arena, &mut out);
            assert_eq!(got, Err(Error::WrongOutputSize), "{name} output {len}");
        }
        let mut out = vec![0.0; d];
        assert_eq!(embed(&model, &good, &mut arena, &mut out), Ok(()), "{name}");
    }
}

/// NaN or an infinity anywhere in the input is `NonFiniteInput`.
#[test]
fn non_finite_input() {
    for (name, blob) in all_blobs() {
        let aligned = AlignedBytes::new(blob);
        let model = Model::from_blob(aligned.bytes()).unwrap();
        let n = model.input_len();
        let mut arena = vec![0u8; model.arena_bytes()];
        let mut out = vec![0.0; model.descriptor_len()];
        for bad in [f32::NAN, -f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for at in [0, n / 2, n - 1] {
                let mut input = point_input(n);
                input[at] = bad;
                let got = embed(&model, &input, &mut arena, &mut out);
                assert_eq!(got, Err(Error::NonFiniteInput), "{name} {bad} at {at}");
            }
        }
    }
}

/// An arena one byte short of the plan (aligned or not) is `ArenaTooSmall`;
/// exactly `arena_bytes()` works at every misalignment (it includes
/// `ARENA_ALIGN - 1` bytes of slack) and gives the same descriptor as a roomy aligned arena.
#[test]
fn arena_size_and_alignment() {
    for (name, blob) in all_blobs() {
        let aligned = AlignedBytes::new(blob);
        let model = Model::from_blob(aligned.bytes()).unwrap();
        let planned = model.header().arena_bytes;
        assert_eq!(model.arena_bytes(), planned + ARENA_ALIGN - 1, "{name}");
        let input = point_input(model.input_len());
        let d = model.descriptor_len();
        let run = |arena: &mut [u8]| {
            let mut out = vec![0.0; d];
            embed(&model, &input, arena, &mut out).map(|()| out)
        };
        let mut roomy = AlignedBytes::zeroed(model.arena_bytes() + 64);
        let want = run(roomy.bytes_mut()).unwrap();

        for short in [0, 1, 16, planned - 1] {
            let mut arena = AlignedBytes::zeroed(short);
            assert_eq!(
                run(arena.bytes_mut()),
                Err(Error::ArenaTooSmall),
                "{name} aligned {short}"
            );
        }
        let mut v = vec![0u8; model.arena_bytes() - ARENA_ALIGN];
        assert_eq!(
            run(&mut v),
            Err(Error::ArenaTooSmall),
            "{name} vec arena_bytes() - ARENA_ALIGN"
        );
        let mut buf = AlignedBytes::zeroed(model.arena_bytes() + 16);
        // `arena_bytes() - 1` bytes starting 1 past an aligned address leave
        // `planned - 1` bytes once aligned up.
        let arena = &mut buf.bytes_mut()[1..model.arena_bytes()];
        assert_eq!(run(arena), Err(Error::ArenaTooSmall), "{name} +1 one short");
        for shift in 1..16 {
            let arena = &mut buf.bytes_mut()[shift..shift + model.arena_bytes()];
            let got = run(arena).unwrap_or_else(|e| panic!("{name} +{shift}: {e}"));
            assert_eq!(
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "{name} +{shift}: same descriptor"
            );
        }
    }
}

/// Calling the other branch's embed function is `WrongBranch`, even with
/// arguments that would otherwise be valid.
#[test]
fn wrong_branch() {
    for (name, blob) in all_blobs() {
        let aligned = AlignedBytes::new(blob);
        let model = Model::from_blob(aligned.bytes()).unwrap();
        let input = point_input(model.input_len());
        let mut arena = vec![0u8; model.arena_bytes()];
        let mut out = vec![0.0; model.descriptor_len()];
        let got = match model.header().branch {
            Branch::Image => model.embed_points(&input, &mut arena, &mut out),
            Branch::Points => model.embed_image(&input, &mut arena, &mut out),
        };
        assert_eq!(got, Err(Error::WrongBranch), "{name}");
    }
}

// ---------------------------------------------------------------------------
// 6. Fuzzing with recomputed CRC
// ---------------------------------------------------------------------------

/// xorshift64* (no extra dependencies, deterministic).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Fuzz iterations per test: 3,000, or `$PANOLOC_FUZZ_ITERATIONS`.
fn fuzz_iterations() -> usize {
    std::env::var("PANOLOC_FUZZ_ITERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3000)
}

/// Largest arena the fuzzer allocates for a mutated model.
const FUZZ_ARENA_LIMIT: usize = 64 << 20;

#[derive(Default)]
struct FuzzStats {
    iterations: usize,
    load_errors: BTreeMap<String, usize>,
    loaded: usize,
    ran_ok: usize,
    ran_ok_non_finite: usize,
    run_errors: BTreeMap<String, usize>,
    skipped_big_arena: usize,
    panics: Vec<String>,
    slowest: Duration,
}

/// Applies 1..=4 random mutations to `blob`, biased towards the header, the
/// section table, the op records and the spherical tables. Returns a
/// description.
fn mutate(rng: &mut Rng, blob: &mut Vec<u8>, tables: &[(usize, usize)]) -> String {
    let structural = sections(blob)[0].end();
    let mut log = Vec::new();
    for _ in 0..1 + rng.below(4) {
        let len = blob.len();
        let at = match rng.below(10) {
            0..=4 => rng.below(structural),
            5..=7 if !tables.is_empty() => {
                let (start, end) = tables[rng.below(tables.len())];
                start + rng.below(end - start)
            }
            _ => rng.below(len),
        }
        .min(len - 1);
        match rng.below(20) {
            0..=4 => {
                let v = rng.next() as u8;
                log.push(format!("byte[{at}]={v:#x}"));
                blob[at] = v;
            }
            5..=8 => {
                let bit = rng.below(8);
                log.push(format!("byte[{at}]^=1<<{bit}"));
                blob[at] ^= 1 << bit;
            }
            9..=16 => {
                let at = (at & !3).min(len - 4);
                let old = get(blob, at);
                let pool = [
                    0,
                    1,
                    2,
                    3,
                    7,
                    8,
                    15,
                    16,
                    17,
                    64,
                    255,
                    256,
                    0x7FFF,
                    0x8000,
                    0xFFFF,
                    0x1_0000,
                    MAX_DIM as u32,
                    MAX_DIM as u32 + 1,
                    0x7FFF_FFFF,
                    0x8000_0000,
                    u32::MAX - 15,
                    u32::MAX - 1,
                    u32::MAX,
                    old.wrapping_add(1),
                    old.wrapping_sub(1),
                    old.wrapping_add(16),
                    old.wrapping_sub(16),
                    old.wrapping_mul(2),
                    old / 2,
                    old ^ 0x8000_0000,
                ];
                let v = pool[rng.below(pool.len())];
                log.push(format!("u32[{at}]={v:#x} (was {old:#x})"));
                put(blob, at, v);
            }
            17..=18 => {
                let at = (at & !3).min(len - 4);
                let from = (rng.below(structural) & !3).min(len - 4);
                let v = get(blob, from);
                log.push(format!("u32[{at}]=u32[{from}]={v:#x}"));
                put(blob, at, v);
            }
            _ => {
                let new_len = HEADER_BYTES + rng.below(len + 64 - HEADER_BYTES);
                log.push(format!("resize {len}->{new_len}"));
                blob.resize(new_len, 0);
                put(blob, field::TOTAL_BYTES, new_len as u32);
            }
        }
    }
    log.join(", ")
}

/// Byte ranges of the spherical table sections (named by CONV / MAX_POOL
/// words 13 and 14).
fn table_ranges(blob: &[u8]) -> Vec<(usize, usize)> {
    let secs = sections(blob);
    let mut ranges: Vec<(usize, usize)> = (0..op_count(blob))
        .map(|i| op(blob, i))
        .filter(|r| r[0] == opcode::CONV || r[0] == opcode::MAX_POOL)
        .flat_map(|r| [r[13], r[14]])
        .filter(|&s| s != NONE)
        .map(|s| secs[s as usize])
        .filter(|s| s.bytes > 0)
        .map(|s| (s.offset, s.end()))
        .collect();
    ranges.sort_unstable();
    ranges.dedup();
    ranges
}

fn fuzz(bases: &[(&str, &[u8])], iterations: usize, seed: u64) -> FuzzStats {
    let mut rng = Rng(seed);
    let mut stats = FuzzStats::default();
    let tables: Vec<Vec<(usize, usize)>> = bases.iter().map(|(_, b)| table_ranges(b)).collect();
    for it in 0..iterations {
        let which = it % bases.len();
        let (name, base) = bases[which];
        let mut blob = base.to_vec();
        let log = mutate(&mut rng, &mut blob, &tables[which]);
        let blob = with_crc(blob);
        let input_seed = rng.next();
        let start = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| {
            let aligned = AlignedBytes::new(&blob);
            let model = match Model::from_blob(aligned.bytes()) {
                Ok(m) => m,
                Err(e) => return (Err(e), None),
            };
            if model.arena_bytes() > FUZZ_ARENA_LIMIT || model.input_len() > FUZZ_ARENA_LIMIT {
                return (Ok(()), None);
            }
            let mut r = Rng(input_seed | 1);
            let input: Vec<f32> = (0..model.input_len())
                .map(|_| (r.below(2001) as f32 - 1000.0) / 500.0)
                .collect();
            let mut arena = vec![0u8; model.arena_bytes()];
            let mut out = vec![0.0; model.descriptor_len()];
            let ran = embed(&model, &input, &mut arena, &mut out);
            let finite = out.iter().all(|v| v.is_finite());
            (Ok(()), Some(ran.map(|()| finite)))
        }));
        stats.slowest = stats.slowest.max(start.elapsed());
        stats.iterations += 1;
        match outcome {
            Err(_) => stats.panics.push(format!("{name} iteration {it}: {log}")),
            Ok((Err(e), _)) => *stats.load_errors.entry(format!("{e:?}")).or_default() += 1,
            Ok((Ok(()), None)) => {
                stats.loaded += 1;
                stats.skipped_big_arena += 1;
            }
            Ok((Ok(()), Some(ran))) => {
                stats.loaded += 1;
                match ran {
                    Ok(finite) => {
                        stats.ran_ok += 1;
                        stats.ran_ok_non_finite += usize::from(!finite);
                    }
                    Err(e) => *stats.run_errors.entry(format!("{e:?}")).or_default() += 1,
                }
            }
        }
    }
    stats
}

fn report(what: &str, s: &FuzzStats) {
    println!(
        "fuzz {what}: {} iterations, load errors {:?}, loaded {} (ran ok {}, of which non-finite \
         descriptor {}; run errors {:?}; skipped for arena > {} MiB {}), slowest iteration {:?}",
        s.iterations,
        s.load_errors,
        s.loaded,
        s.ran_ok,
        s.ran_ok_non_finite,
        s.run_errors,
        FUZZ_ARENA_LIMIT >> 20,
        s.skipped_big_arena,
        s.slowest,
    );
    assert!(
        s.panics.is_empty(),
        "{what}: {} panics:\n{}",
        s.panics.len(),
        s.panics.join("\n")
    );
}

/// [`fuzz_iterations`] random multi-byte mutations (CRC recomputed) of the f32 and f16 image
/// blobs: loading and, if it loads, running never panics.
#[test]
fn fuzz_image_blobs() {
    let s = fuzz(
        &[("image f32", image()), ("image f16", image_f16())],
        fuzz_iterations(),
        0x9E37_79B9_7F4A_7C15,
    );
    report("image", &s);
}

/// [`fuzz_iterations`] random multi-byte mutations (CRC recomputed) of the point blob:
/// loading and, if it loads, running never panics.
#[test]
fn fuzz_point_blob() {
    let s = fuzz(
        &[("points f32", points())],
        fuzz_iterations(),
        0xD1B5_4A32_D192_ED03,
    );
    report("points", &s);
}

// ---------------------------------------------------------------------------
// 7. The int8 point tail (format version 2)
// ---------------------------------------------------------------------------

/// The int8 point blobs load, say format version 2 (they use its ops) and
/// run; the float point blob still says version 1, the image blobs 3 (they
/// record their normalisation).
#[test]
fn int8_point_blobs_are_version_2() {
    for (name, blob) in all_blobs() {
        let want = if name.starts_with("image") { 3 } else { 1 };
        assert_eq!(get(blob, field::VERSION), want, "{name}");
    }
    for (name, blob) in int8_point_blobs() {
        assert_eq!(load(blob), Ok(()), "{name}");
        assert_eq!(get(blob, field::VERSION), 2, "{name}");
        find_op(blob, |r| r[0] == opcode::NETVLAD_I8);
        let aligned = AlignedBytes::new(blob);
        let model = Model::from_blob(aligned.bytes()).unwrap();
        let mut arena = vec![0u8; model.arena_bytes()];
        let mut out = vec![0.0; model.descriptor_len()];
        let input = point_input(model.input_len());
        assert_eq!(
            embed(&model, &input, &mut arena, &mut out),
            Ok(()),
            "{name}"
        );
        assert!(out.iter().all(|v| v.is_finite()), "{name}");
    }
    find_op(&blobs().points_i8, |r| r[0] == opcode::SQUEEZE_EXCITE_I8);
}

/// A blob stamped with a version older than one of its ops is `BadGraph`;
/// versions outside `MIN_VERSION ..= VERSION` are `UnsupportedVersion`.
#[test]
fn ops_newer_than_the_blob_version_are_bad_graph() {
    for (name, blob) in int8_point_blobs() {
        let b = edit(blob, |b| put(b, field::VERSION, 1));
        expect(&b, Error::BadGraph, &format!("{name} as version 1"));
        for v in [0, panoloc::format::VERSION + 1, u32::MAX] {
            let b = edit(blob, |b| put(b, field::VERSION, v));
            expect(
                &b,
                Error::UnsupportedVersion,
                &format!("{name} as version {v}"),
            );
        }
    }
    // A version-1 blob may be stamped 2 or 3; an image blob without its
    // normalisation, 2 or 1.
    for (name, blob) in all_blobs() {
        let versions: &[u32] = if name.starts_with("image") {
            &[1, 2]
        } else {
            &[2, 3]
        };
        for &v in versions {
            let b = edit(blob, |b| {
                put(b, field::VERSION, v);
                if v < 3 {
                    put(b, field::NORM_SECTION, 0);
                }
            });
            assert_eq!(load(&b), Ok(()), "{name} as version {v}");
        }
    }
}

/// Every field of the SQUEEZE_EXCITE_I8 and NETVLAD_I8 records: flags, dims
/// (zero, above the limits), sections (missing, wrong dtype or length,
/// unused slots set), the parameter section (missing, wrong length, an
/// invalid channel scale or offset), the gates input, the scratch, and
/// overlapping regions are `BadGraph`.
#[test]
fn bad_int8_tail_records_are_bad_graph() {
    for (name, blob) in int8_point_blobs() {
        let arena = get(blob, field::ARENA_BYTES);
        let secs = sections(blob);
        let count = secs.len() as u32;
        for i in 0..op_count(blob) {
            let r = op(blob, i);
            if r[0] != opcode::NETVLAD_I8 && r[0] != opcode::SQUEEZE_EXCITE_I8 {
                continue;
            }
            let at = |word| op_word(blob, i, word);
            let s0 = secs[r[11] as usize];
            let other = |len: usize| {
                (1..secs.len())
                    .find(|&j| secs[j].elems != len && secs[j].dtype == DType::F32.code())
                    .unwrap() as u32
            };
            let params = secs[r[15] as usize];
            let wrong_params = (1..secs.len())
                .find(|&j| secs[j].dtype == DType::I32.code() && secs[j].elems != params.elems)
                .unwrap() as u32;
            let mut cases: Vec<(String, usize, u32)> = vec![
                ("flag relu".into(), at(1), flag::RELU),
                ("flag normalize".into(), at(1), flag::NORMALIZE_INPUT),
                ("flag output f32".into(), at(1), flag::OUTPUT_F32),
                ("dim 0 zero".into(), at(6), 0),
                ("dim 1 zero".into(), at(7), 0),
                ("dim 2 zero".into(), at(8), 0),
                ("dim 2 > MAX_DIM".into(), at(8), MAX_DIM as u32 + 1),
                ("dim 0 doubled".into(), at(6), 2 * r[6]),
                ("dim 1 halved".into(), at(7), r[7] / 2),
                ("s0 NONE".into(), at(11), NONE),
                ("s0 = ops".into(), at(11), 0),
                ("s0 = count".into(), at(11), count),
                ("s0 wrong length".into(), at(11), other(s0.elems)),
                ("s0 = params (i32)".into(), at(11), r[15]),
                ("s1 = count".into(), at(12), count),
                ("s1 = params (i32)".into(), at(12), r[15]),
                ("s3 set".into(), at(14), r[11]),
                ("params NONE".into(), at(15), NONE),
                ("params = ops".into(), at(15), 0),
                ("params = s0 (f32)".into(), at(15), r[11]),
                ("params wrong length".into(), at(15), wrong_params),
                ("scratch NONE".into(), at(4), NONE),
                ("scratch at arena end".into(), at(4), arena),
                ("scratch misaligned".into(), at(4), r[4] + 4),
                ("scratch = src".into(), at(4), r[2]),
                ("dst = src".into(), at(3), r[2]),
                ("dst NONE".into(), at(3), NONE),
                ("src far".into(), at(2), FAR),
            ];
            if r[0] == opcode::SQUEEZE_EXCITE_I8 {
                cases.extend([
                    ("s1 NONE".into(), at(12), NONE),
                    ("s2 set".into(), at(13), r[11]),
                    ("aux set".into(), at(5), r[3]),
                    ("rows > SE_MAX_ROWS".into(), at(6), SE_MAX_ROWS as u32 + 1),
                ]);
            } else {
                cases.extend([
                    ("s2 NONE".into(), at(13), NONE),
                    (
                        "s2 wrong length".into(),
                        at(13),
                        other(secs[r[13] as usize].elems),
                    ),
                    (
                        "n > VLAD_MAX_POINTS".into(),
                        at(6),
                        VLAD_MAX_POINTS as u32 + 1,
                    ),
                    ("opcode NETVLAD".into(), at(0), opcode::NETVLAD),
                ]);
                if r[5] != NONE {
                    cases.extend([
                        ("gates misaligned".into(), at(5), r[5] + 4),
                        ("gates far".into(), at(5), FAR),
                        ("gates at arena end".into(), at(5), arena),
                        ("gates = src".into(), at(5), r[2]),
                        ("gates = dst".into(), at(5), r[3]),
                        ("gates = scratch".into(), at(5), r[4]),
                    ]);
                } else {
                    cases.push(("gates far".into(), at(5), FAR));
                }
            }
            for (what, word_at, value) in cases {
                let b = edit(blob, |b| put(b, word_at, value));
                let what = format!("{name} op {i} (opcode {}) {what} = {value:#x}", r[0]);
                expect(&b, Error::BadGraph, &what);
            }
            // Channel quantizations that are not a finite positive scale and
            // a finite offset.
            let first = params.offset + 4 * QPARAM_HEAD;
            let last = params.end() - 8;
            for (what, word_at, value) in [
                ("scale 0", first, 0f32),
                ("scale -1", first, -1.0),
                ("scale NaN", last, f32::NAN),
                ("scale inf", first, f32::INFINITY),
                ("offset inf", first + 4, f32::NEG_INFINITY),
                ("offset NaN", last + 4, f32::NAN),
            ] {
                let b = edit(blob, |b| put(b, word_at, value.to_bits()));
                expect(&b, Error::BadGraph, &format!("{name} op {i} {what}"));
            }
        }
    }
}

/// The output stage of an int8-output DENSE_I8 is checked at load, not
/// first when it runs: a zero point outside -128..=127, min > max, or a
/// per-channel requantization with a negative multiplier or a shift outside
/// -31..=30 is `BadGraph`.
#[test]
fn bad_int8_output_stages_are_bad_graph() {
    for (name, blob) in int8_point_blobs() {
        let secs = sections(blob);
        let i = find_op(blob, |r| {
            r[0] == opcode::DENSE_I8 && r[1] & flag::OUTPUT_F32 == 0
        });
        let params = secs[op(blob, i)[15] as usize];
        let head = |w: usize| params.offset + 4 * w;
        let channel = params.offset + 4 * QPARAM_HEAD;
        let last = params.end() - 8;
        let min = get(blob, head(2));
        for (what, at, value) in [
            ("input zp 128", head(0), 128),
            ("output zp -129", head(1), (-129i32) as u32),
            ("min > max", head(3), min.wrapping_sub(1)),
            ("multiplier < 0", channel, (-1i32) as u32),
            ("shift 31", channel + 4, 31),
            ("shift -32", last + 4, (-32i32) as u32),
        ] {
            let b = edit(blob, |b| put(b, at, value));
            expect(&b, Error::BadGraph, &format!("{name} op {i} {what}"));
        }
    }
}

/// [`fuzz_iterations`] random multi-byte mutations (CRC recomputed) of the
/// int8 point blobs: loading and, if it loads, running never panics.
#[test]
fn fuzz_int8_point_blobs() {
    let s = fuzz(
        &int8_point_blobs(),
        fuzz_iterations(),
        0x6A09_E667_F3BC_C908,
    );
    report("int8 points", &s);
}
