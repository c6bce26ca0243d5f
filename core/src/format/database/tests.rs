extern crate std;
use super::testing::{build, AlignedBlob};
use super::*;
use std::vec::Vec;

const DIM: usize = 4;

fn sample() -> (Vec<f32>, Vec<u32>, Vec<f32>, Vec<f32>) {
    let desc: Vec<f32> = (0..3 * DIM).map(|i| (i as f32 - 5.0) * 0.25).collect();
    (
        desc,
        std::vec![7, 8, 9],
        std::vec![0.0, 0.0, 10.0, 0.0, 20.0, 5.0],
        std::vec![0.1, 0.2, 0.3],
    )
}

fn entries<'e>(s: &'e (Vec<f32>, Vec<u32>, Vec<f32>, Vec<f32>), headings: bool) -> Entries<'e> {
    Entries {
        dim: DIM,
        descriptors: &s.0,
        place_ids: &s.1,
        positions: &s.2,
        headings: headings.then_some(&s.3[..]),
        radius: 20.0,
    }
}

fn parse(blob: &AlignedBlob) -> Result<DatabaseBlob<'_>> {
    DatabaseBlob::parse(blob.bytes())
}

#[test]
fn round_trip_every_storage() {
    let s = sample();
    for storage in [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine] {
        for headings in [false, true] {
            let blob = build(&entries(&s, headings), storage);
            let db = parse(&blob).unwrap();
            // The oldest version that holds the storage: plain storages
            // are written exactly as by format v1.
            let version = if storage == Storage::I8Refine { 2 } else { 1 };
            assert_eq!(db.header.version, version);
            assert_eq!(
                read_usize(blob.bytes(), field::SECTION_COUNT).unwrap(),
                storage.section_count()
            );
            assert_eq!(db.header.entries, 3);
            assert_eq!(db.header.dim, DIM);
            assert_eq!(db.header.storage, storage);
            assert_eq!(db.header.headings, headings);
            assert_eq!(db.header.radius, 20.0);
            assert_eq!(db.place_ids, &s.1[..]);
            assert_eq!(db.positions, &s.2[..]);
            assert_eq!(db.headings, if headings { &s.3[..] } else { &[] });
            // Every section starts on the writer's cache line.
            let count = storage.section_count();
            let table = SectionTable::parse(blob.bytes(), HEADER_BYTES, count).unwrap();
            for i in 0..count {
                let sec = table.get(i).unwrap();
                assert_eq!(
                    (sec.bytes.as_ptr() as usize - blob.bytes().as_ptr() as usize) % SECTION_ALIGN,
                    0
                );
            }
            match db.descriptors {
                Descriptors::F32(v) => assert_eq!(v, &s.0[..]),
                Descriptors::F16(v) => {
                    for (a, b) in v.iter().zip(&s.0) {
                        assert_eq!(a.to_f32(), *b); // quarters are exact in f16
                    }
                }
                Descriptors::I8 { values, scales } => {
                    for (e, x) in s.0.chunks(DIM).enumerate() {
                        let max = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                        assert_eq!(scales[e], max / 127.0);
                        for (q, v) in values[e * DIM..(e + 1) * DIM].iter().zip(x) {
                            assert!((f32::from(*q) * scales[e] - v).abs() <= scales[e] / 2.0);
                        }
                    }
                    assert!(values.contains(&127) || values.contains(&-127));
                }
                Descriptors::I8Refine {
                    values,
                    scales,
                    residuals,
                } => {
                    for (e, x) in s.0.chunks(DIM).enumerate() {
                        let sc = scales[e];
                        let at = e * DIM..(e + 1) * DIM;
                        let codes = values[at.clone()].iter().zip(&residuals[at]);
                        for ((&c, &r), &v) in codes.zip(x) {
                            assert_eq!(c, quantize_value(v, sc));
                            // 16-bit: within s / 512 (and f32 rounding),
                            // s / 256 where the residual saturates.
                            let err = (refined_value(sc, c, r) - v).abs();
                            let half = v / sc - f32::from(c) == 0.5;
                            let bound = if half { 256.0 } else { 512.0 };
                            assert!(err <= sc / bound * 1.001, "{v} {c} {r} {sc}");
                        }
                    }
                }
            }
            assert_eq!(
                blob.bytes().len(),
                blob_bytes(&entries(&s, headings), storage).unwrap()
            );
        }
    }
}

#[test]
fn bytes_per_entry() {
    assert_eq!(Storage::I8.bytes_per_entry(256, false), 256 + 4 + 4 + 8);
    assert_eq!(Storage::F16.bytes_per_entry(256, true), 512 + 4 + 8 + 4);
    assert_eq!(Storage::F32.bytes_per_entry(256, false), 1024 + 12);
    assert_eq!(
        Storage::I8Refine.bytes_per_entry(256, false),
        256 + 256 + 4 + 4 + 8
    );
}

#[test]
fn residuals_refine_the_int8_code() {
    let scale = 0.5;
    for (v, c, r) in [
        (0.0, 0, 0),
        (1.0, 2, 0),
        // 1.3 / 0.5 = 2.6: code 3, residual round(-0.4 * 256) = -102.
        (1.3, 3, -102),
        (-1.3, -3, 102),
        // Exactly half way: the code rounds away, the residual is -128.
        (1.25, 3, -128),
        // -2.5 rounds to -3, +0.5 * 256 = 128 saturates at 127.
        (-1.25, -3, 127),
        // Saturated codes keep their residual range.
        (63.5, 127, 0),
        (-63.5, -127, 0),
    ] {
        assert_eq!(quantize_value(v, scale), c, "{v}");
        assert_eq!(quantize_residual(v, scale), r, "{v}");
    }
    assert_eq!(refined_value(0.5, 3, -128), 1.25);
    assert_eq!(refined_value(0.5, -3, 127), -1.5 + 0.5 * 127.0 / 256.0);
    assert_eq!(refined_value(2.0, -127, -128), -255.0);
}

#[test]
fn refine_header_and_section_errors() {
    let s = sample();
    let blob = build(&entries(&s, true), Storage::I8Refine);
    // Version 1 has no int8-refine storage.
    assert_eq!(mutated(&blob, field::VERSION, 1), Err(Error::BadHeader));
    assert_eq!(
        mutated(&blob, field::VERSION, 3),
        Err(Error::UnsupportedVersion)
    );
    // The section count follows the storage.
    assert_eq!(
        mutated(&blob, field::SECTION_COUNT, 5),
        Err(Error::BadHeader)
    );
    assert_eq!(
        mutated(&blob, field::SECTION_COUNT, 7),
        Err(Error::BadHeader)
    );
    assert_eq!(
        mutated(&blob, field::STORAGE, Storage::I8.code()),
        Err(Error::BadHeader)
    );
    assert_eq!(mutated(&blob, field::STORAGE, 4), Err(Error::BadHeader));
    // A plain int8 blob relabelled int8-refine: 5 sections, not 6.
    let plain = build(&entries(&s, true), Storage::I8);
    assert_eq!(
        mutated(&plain, field::STORAGE, Storage::I8Refine.code()),
        Err(Error::BadHeader)
    );
    // ... and a v2 plain blob is fine (versions only bound from below).
    assert!(mutated(&plain, field::VERSION, 2).is_ok());
    // The residual section: dtype, element count, bytes, offset.
    let entry = |i: usize, word: usize| HEADER_BYTES + i * 16 + 4 * word;
    let r = section::RESIDUALS;
    for (word, bits) in [
        (0, DType::U16.code()),
        (0, DType::F32.code()),
        (0, 0),
        (3, (DIM * 3 - 1) as u32),
        (3, (DIM * 3 + 1) as u32),
        (2, (DIM * 3 - 1) as u32),
        (1, 0),
        (1, u32::MAX),
        (2, u32::MAX),
    ] {
        assert_eq!(
            mutated(&blob, entry(r, word), bits),
            Err(Error::BadSection),
            "word {word} = {bits:#x}"
        );
    }
    // The scales of int8-refine are checked as int8's.
    let table = SectionTable::parse(blob.bytes(), HEADER_BYTES, REFINE_SECTION_COUNT).unwrap();
    let scales = table.get(section::SCALES).unwrap().bytes.as_ptr() as usize
        - blob.bytes().as_ptr() as usize;
    assert_eq!(
        mutated(&blob, scales, f32::NAN.to_bits()),
        Err(Error::BadValue)
    );
    assert_eq!(mutated(&blob, scales + 8, 0), Err(Error::BadValue));
    // Every residual byte is valid.
    let res = table.get(r).unwrap().bytes.as_ptr() as usize - blob.bytes().as_ptr() as usize;
    assert!(mutated(&blob, res, 0x8080_8080).is_ok());
}

#[test]
fn writer_rejects_inconsistent_or_non_finite_entries() {
    let s = sample();
    let ok = entries(&s, true);
    let mut buf = AlignedBlob::zeroed(4096);
    let short = &s.0[..DIM * 2];
    let nan_desc: Vec<f32> =
        s.0.iter()
            .map(|&v| if v == 0.0 { f32::NAN } else { v })
            .collect();
    let inf_pos = [0.0, 0.0, f32::INFINITY, 0.0, 1.0, 1.0];
    let cases: [Entries<'_>; 7] = [
        Entries {
            descriptors: short,
            ..ok
        },
        Entries {
            positions: &s.2[..4],
            ..ok
        },
        Entries {
            headings: Some(&s.3[..2]),
            ..ok
        },
        Entries { dim: 0, ..ok },
        Entries {
            descriptors: &nan_desc,
            ..ok
        },
        Entries {
            positions: &inf_pos,
            ..ok
        },
        Entries { radius: 0.0, ..ok },
    ];
    for (i, e) in cases.iter().enumerate() {
        assert_eq!(
            write(e, Storage::F32, buf.bytes_mut()),
            Err(Error::BadValue),
            "case {i}"
        );
    }
    let none = Entries {
        place_ids: &[],
        descriptors: &[],
        positions: &[],
        headings: None,
        ..ok
    };
    assert_eq!(
        write(&none, Storage::F32, buf.bytes_mut()),
        Err(Error::BadValue)
    );
    let need = blob_bytes(&ok, Storage::F32).unwrap();
    assert_eq!(
        write(&ok, Storage::F32, &mut buf.bytes_mut()[..need - 1]),
        Err(Error::BufferTooSmall)
    );
    // f16 overflows to infinity: refused, not stored.
    let big: Vec<f32> = s.0.iter().map(|v| v * 1e6).collect();
    assert_eq!(
        write(
            &Entries {
                descriptors: &big,
                ..ok
            },
            Storage::F16,
            buf.bytes_mut()
        ),
        Err(Error::BadValue)
    );
}

/// Writes `bits` at `at`, fixes the CRC and parses.
fn mutated(blob: &AlignedBlob, at: usize, bits: u32) -> Result<()> {
    let mut m = AlignedBlob::zeroed(blob.len);
    m.bytes_mut().copy_from_slice(blob.bytes());
    m.bytes_mut()[at..at + 4].copy_from_slice(&bits.to_le_bytes());
    m.fix_crc();
    parse(&m).map(|_| ())
}

#[test]
fn every_header_and_section_error() {
    let s = sample();
    let blob = build(&entries(&s, true), Storage::I8);
    let b = blob.bytes();
    // Prefix: truncation, magic, version, length, checksum, alignment.
    assert_eq!(DatabaseBlob::parse(&b[..63]).err(), Some(Error::Truncated));
    assert_eq!(
        DatabaseBlob::parse(&b[..b.len() - 1]).err(),
        Some(Error::Truncated)
    );
    let mut model_magic = AlignedBlob::zeroed(b.len());
    model_magic.bytes_mut().copy_from_slice(b);
    model_magic.bytes_mut()[..8].copy_from_slice(b"PANOLOC\0");
    assert_eq!(parse(&model_magic).err(), Some(Error::BadMagic));
    assert_eq!(
        mutated(&blob, field::VERSION, 3),
        Err(Error::UnsupportedVersion)
    );
    assert_eq!(
        mutated(&blob, field::VERSION, 0),
        Err(Error::UnsupportedVersion)
    );
    let mut longer = AlignedBlob::zeroed(b.len() + 16);
    longer.bytes_mut()[..b.len()].copy_from_slice(b);
    assert_eq!(parse(&longer).err(), Some(Error::LengthMismatch));
    let mut flipped = AlignedBlob::zeroed(b.len());
    flipped.bytes_mut().copy_from_slice(b);
    flipped.bytes_mut()[b.len() - 1] ^= 1;
    assert_eq!(parse(&flipped).err(), Some(Error::BadChecksum));
    let mut shifted = AlignedBlob::zeroed(b.len() + 1);
    shifted.bytes_mut()[1..].copy_from_slice(b);
    assert_eq!(
        DatabaseBlob::parse(&shifted.bytes()[1..]).err(),
        Some(Error::Misaligned)
    );

    // Header fields.
    for (at, bits) in [
        (field::SECTION_COUNT, 4),
        (field::SECTION_COUNT, 6),
        (field::ENTRIES, 0),
        (field::DIM, 0),
        (field::DIM, MAX_DIM as u32 + 1),
        (field::STORAGE, 3),
        (field::FLAGS, 2),
        (field::RADIUS, f32::NAN.to_bits()),
        (field::RADIUS, f32::INFINITY.to_bits()),
        (field::RADIUS, (-1.0f32).to_bits()),
        (field::RADIUS, 0),
        (field::RESERVED + 8, 1),
    ] {
        assert_eq!(
            mutated(&blob, at, bits),
            Err(Error::BadHeader),
            "field {at} = {bits:#x}"
        );
    }
    // Counts that disagree with the sections: entries, dim, storage, flags.
    assert_eq!(mutated(&blob, field::ENTRIES, 2), Err(Error::BadSection));
    assert_eq!(
        mutated(&blob, field::ENTRIES, u32::MAX),
        Err(Error::BadSection)
    );
    assert_eq!(mutated(&blob, field::DIM, 2), Err(Error::BadSection));
    assert_eq!(
        mutated(&blob, field::STORAGE, Storage::F32.code()),
        Err(Error::BadSection)
    );
    assert_eq!(mutated(&blob, field::FLAGS, 0), Err(Error::BadSection));

    // Section table entries.
    let entry = |i: usize, word: usize| HEADER_BYTES + i * 16 + 4 * word;
    assert_eq!(
        mutated(&blob, entry(2, 0), DType::F32.code()),
        Err(Error::BadSection)
    );
    assert_eq!(mutated(&blob, entry(2, 0), 99), Err(Error::BadSection));
    assert_eq!(mutated(&blob, entry(3, 1), 8), Err(Error::BadSection)); // overlaps the table
    assert_eq!(mutated(&blob, entry(3, 2), 4), Err(Error::BadSection)); // bytes != elems * 4
    assert_eq!(
        mutated(&blob, entry(4, 2), u32::MAX),
        Err(Error::BadSection)
    );
    assert_eq!(mutated(&blob, entry(0, 3), 5), Err(Error::BadSection));
}

#[test]
fn non_finite_values_are_rejected() {
    let s = sample();
    let blob = build(&entries(&s, true), Storage::I8);
    let table = SectionTable::parse(blob.bytes(), HEADER_BYTES, SECTION_COUNT).unwrap();
    let at =
        |i: usize| table.get(i).unwrap().bytes.as_ptr() as usize - blob.bytes().as_ptr() as usize;
    for bits in [
        f32::NAN.to_bits(),
        f32::INFINITY.to_bits(),
        0,
        (-0.5f32).to_bits(),
    ] {
        assert_eq!(
            mutated(&blob, at(section::SCALES) + 4, bits),
            Err(Error::BadValue)
        );
    }
    // A scale whose largest value would pass MAX_VALUE; the largest that
    // does not is accepted.
    let limit = MAX_VALUE / 127.0;
    let above = f32::from_bits(limit.to_bits() + 1);
    let ok = f32::from_bits(limit.to_bits() - 1);
    let scale = at(section::SCALES) + 4;
    assert_eq!(mutated(&blob, scale, above.to_bits()), Err(Error::BadValue));
    assert_eq!(mutated(&blob, scale, ok.to_bits()), Ok(()));
    // An int8 code of -128, which the writer never writes.
    let code = at(section::DESCRIPTORS);
    let word = u32::from_le_bytes(blob.bytes()[code..code + 4].try_into().unwrap());
    assert_eq!(
        mutated(&blob, code, (word & !0xFF) | 0x80),
        Err(Error::BadValue)
    );
    for sec in [section::POSITIONS, section::HEADINGS] {
        assert_eq!(
            mutated(&blob, at(sec) + 4, f32::NAN.to_bits()),
            Err(Error::BadValue)
        );
        assert_eq!(
            mutated(&blob, at(sec), f32::NEG_INFINITY.to_bits()),
            Err(Error::BadValue)
        );
    }
    let f = build(&entries(&s, false), Storage::F32);
    let table = SectionTable::parse(f.bytes(), HEADER_BYTES, SECTION_COUNT).unwrap();
    let desc = table.get(section::DESCRIPTORS).unwrap().bytes.as_ptr() as usize
        - f.bytes().as_ptr() as usize;
    assert_eq!(
        mutated(&f, desc + 8, f32::NAN.to_bits()),
        Err(Error::BadValue)
    );
    let h = build(&entries(&s, false), Storage::F16);
    let table = SectionTable::parse(h.bytes(), HEADER_BYTES, SECTION_COUNT).unwrap();
    let desc = table.get(section::DESCRIPTORS).unwrap().bytes.as_ptr() as usize
        - h.bytes().as_ptr() as usize;
    // 0x7C00 is +inf in f16 (two halves in one word).
    assert_eq!(mutated(&h, desc, 0x7C00_0000), Err(Error::BadValue));
}

#[test]
fn truncations_never_panic() {
    let s = sample();
    for storage in [Storage::I8, Storage::I8Refine] {
        let blob = build(&entries(&s, true), storage);
        for len in 0..blob.len {
            let mut t = AlignedBlob::zeroed(len);
            t.bytes_mut().copy_from_slice(&blob.bytes()[..len]);
            assert!(parse(&t).is_err(), "{len}");
        }
    }
}

#[test]
fn quantize_value_rounds_half_away_and_saturates() {
    assert_eq!(quantize_value(2.5, 1.0), 3);
    assert_eq!(quantize_value(-2.5, 1.0), -3);
    assert_eq!(quantize_value(2.49, 1.0), 2);
    assert_eq!(quantize_value(1000.0, 1.0), 127);
    assert_eq!(quantize_value(-1000.0, 1.0), -127);
    assert_eq!(entry_scale(&[0.0, 0.0]), 1.0);
    assert_eq!(entry_scale(&[-254.0, 1.0]), 2.0);
}
