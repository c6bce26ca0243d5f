use panoloc::format::read_u32;
use panoloc::format::{field, Precision, HEADER_BYTES, OP_RECORD_BYTES, SECTION_ENTRY_BYTES};
use weights_tool::{convert, AlignedBytes, ImportOptions};
const OPTS: ImportOptions = ImportOptions {
    input_size: (64, 128),
    points: 512,
    no_attention: false,
};
#[test]
fn probe() {
    for (ck, p) in [
        ("image_ae_spherical.pth.tar", Precision::F32),
        ("point_ae.ckpt", Precision::F32),
        ("image_ae_spherical.pth.tar", Precision::F16),
    ] {
        let t = std::time::Instant::now();
        let (b, stats, v) = convert(&host_tests::golden(ck), &OPTS, p).unwrap();
        println!(
            "{ck} {p:?} {v:?} {stats:?} len {} convert {:?}",
            b.len(),
            t.elapsed()
        );
        for f in 0..16 {
            print!("{} ", read_u32(&b, f * 4).unwrap());
        }
        println!();
        let n = read_u32(&b, field::SECTION_COUNT).unwrap() as usize;
        for i in 0..n {
            let a = HEADER_BYTES + i * SECTION_ENTRY_BYTES;
            println!(
                "  s{i}: {} {} {} {}",
                read_u32(&b, a).unwrap(),
                read_u32(&b, a + 4).unwrap(),
                read_u32(&b, a + 8).unwrap(),
                read_u32(&b, a + 12).unwrap()
            );
        }
        let off = read_u32(&b, HEADER_BYTES + 4).unwrap() as usize;
        let nops = read_u32(&b, HEADER_BYTES + 12).unwrap() as usize;
        for o in 0..nops {
            let a = off + o * OP_RECORD_BYTES;
            let w: Vec<u32> = (0..16).map(|k| read_u32(&b, a + 4 * k).unwrap()).collect();
            println!("  op{o}: {w:?}");
        }
        let al = AlignedBytes::new(&b);
        let m = panoloc::Model::from_blob(al.bytes()).unwrap();
        let mut arena = vec![0u8; m.arena_bytes()];
        let input = vec![0.1f32; m.input_len()];
        let mut out = vec![0.0; m.descriptor_len()];
        let t = std::time::Instant::now();
        for _ in 0..10 {
            match m.header().branch {
                panoloc::Branch::Image => m.embed_image(&input, &mut arena, &mut out),
                _ => m.embed_points(&input, &mut arena, &mut out),
            }
            .unwrap();
        }
        println!("embed x10 {:?}", t.elapsed());
    }
}
