//! Brute-force search of `panoloc::database::Database`: time per query and
//! bytes per entry at N = 1 000, 10 000 and 100 000 random 256-D entries,
//! f32 vs int8 vs int8-refine storage (shortlist `REFINE_SHORTLIST` and 32),
//! and the top-1 agreement of int8 and int8-refine with f32.
//!
//! `cargo bench -p panoloc --bench database` (add
//! the fastest kernel variant this CPU has).
//! Optional argument: the largest N to run. Entries are uniform in [-1, 1]
//! times a per-entry norm in [0.5, 4.5] (descriptors are not normalised);
//! queries are an entry plus uniform noise of +-0.5 per value ("revisit")
//! or fresh random vectors ("random"), for which the top-1 is a near tie.

use std::hint::black_box;
mod common;
use common::time;

use panoloc::format::database::{blob_bytes, write, Entries, Storage};
use panoloc::Database;

const DIM: usize = 256;
const QUERIES: usize = 200;

struct Rng(u32);

impl Rng {
    fn next(&mut self) -> u32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 17;
        self.0 ^= self.0 << 5;
        self.0
    }
    fn f32(&mut self) -> f32 {
        (self.next() >> 8) as f32 / (1u32 << 23) as f32 - 1.0
    }
}

/// A 16-byte aligned window of `len` bytes in `buf`.
fn aligned(buf: &mut Vec<u8>, len: usize) -> &mut [u8] {
    buf.resize(len + 16, 0);
    let off = buf.as_ptr().align_offset(16);
    &mut buf[off..off + len]
}

fn main() {
    let max_n: usize = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with("--"))
        .and_then(|a| a.parse().ok())
        .unwrap_or(100_000);
    println!(
        "dim {DIM}, {QUERIES} queries for agreement; time = best per query, top-10; int8 kernel {}",
        panoloc::kernels::distance::dot_kernel_name(panoloc::Kernels::detect())
    );
    for n in [1_000, 10_000, 100_000] {
        if n > max_n {
            continue;
        }
        let mut rng = Rng(0x1234_5678);
        let mut desc = vec![0.0f32; n * DIM];
        for x in desc.chunks_mut(DIM) {
            let s = 0.5 + 4.0 * rng.f32().abs();
            x.iter_mut().for_each(|v| *v = s * rng.f32());
        }
        let ids: Vec<u32> = (0..n as u32).collect();
        let pos: Vec<f32> = (0..n).flat_map(|i| [10.0 * i as f32, 0.0]).collect();
        let e = Entries {
            dim: DIM,
            descriptors: &desc,
            place_ids: &ids,
            positions: &pos,
            headings: None,
            radius: 20.0,
        };
        let (mut bf, mut bi, mut br, mut bh) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let lh = blob_bytes(&e, Storage::F16).unwrap();
        let h_bytes = aligned(&mut bh, lh);
        write(&e, Storage::F16, h_bytes).unwrap();
        let h = Database::from_blob(h_bytes).unwrap();
        let lf = blob_bytes(&e, Storage::F32).unwrap();
        let li = blob_bytes(&e, Storage::I8).unwrap();
        let lr = blob_bytes(&e, Storage::I8Refine).unwrap();
        let f_bytes = aligned(&mut bf, lf);
        write(&e, Storage::F32, f_bytes).unwrap();
        let i_bytes = aligned(&mut bi, li);
        write(&e, Storage::I8, i_bytes).unwrap();
        let r_bytes = aligned(&mut br, lr);
        write(&e, Storage::I8Refine, r_bytes).unwrap();
        let f = Database::from_blob(f_bytes).unwrap();
        let i = Database::from_blob(i_bytes).unwrap();
        let r = Database::from_blob(r_bytes).unwrap();
        let mut scratch = vec![0i8; DIM];

        let mut revisit = Vec::new();
        let mut random = Vec::new();
        for _ in 0..QUERIES {
            let k = rng.next() as usize % n;
            revisit.push(
                desc[k * DIM..(k + 1) * DIM]
                    .iter()
                    .map(|v| v + 0.5 * rng.f32())
                    .collect::<Vec<f32>>(),
            );
            random.push((0..DIM).map(|_| 2.0 * rng.f32()).collect::<Vec<f32>>());
        }
        let agree = |db: &Database<'_>, qs: &[Vec<f32>], scratch: &mut [i8]| {
            qs.iter()
                .filter(|q| {
                    let a = f.top_k::<1>(q, &mut []).unwrap()[0].index;
                    let b = db.top_k::<1>(q, scratch).unwrap()[0].index;
                    a == b
                })
                .count()
        };
        let agree_revisit = agree(&i, &revisit, &mut scratch);
        let agree_random = agree(&i, &random, &mut scratch);
        let refine_revisit = agree(&r, &revisit, &mut scratch);
        let refine_random = agree(&r, &random, &mut scratch);
        let q = &revisit[0];
        let tf = time(|| {
            black_box(f.top_k::<10>(black_box(q), &mut []).unwrap());
        });
        let ti = time(|| {
            black_box(i.top_k::<10>(black_box(q), &mut scratch).unwrap());
        });
        let tr = time(|| {
            black_box(r.top_k::<10>(black_box(q), &mut scratch).unwrap());
        });
        let th = time(|| {
            black_box(h.top_k::<10>(black_box(q), &mut []).unwrap());
        });
        let tr32 = time(|| {
            black_box(
                r.top_k_refined_within::<10, 32>(black_box(q), &mut scratch, 20.0)
                    .unwrap(),
            );
        });
        println!(
            "N={n:<6} f32: {:>9.1} us/query {:>5} B/entry | int8: {:>9.1} us/query {:>4} B/entry ({:.2}x) | int8 top-1 = f32: revisit {agree_revisit}/{QUERIES}, random {agree_random}/{QUERIES}",
            tf * 1e6,
            Storage::F32.bytes_per_entry(DIM, false),
            ti * 1e6,
            Storage::I8.bytes_per_entry(DIM, false),
            tf / ti,
        );
        println!(
            "         int8-refine R={}: {:>9.1} us/query, R=32: {:>9.1} us/query {:>4} B/entry ({:.2}x f32) | int8-refine top-1 = f32: revisit {refine_revisit}/{QUERIES}, random {refine_random}/{QUERIES} | f16: {:>9.1} us/query {:>4} B/entry",
            panoloc::database::REFINE_SHORTLIST,
            tr * 1e6,
            tr32 * 1e6,
            Storage::I8Refine.bytes_per_entry(DIM, false),
            tf / tr,
            th * 1e6,
            Storage::F16.bytes_per_entry(DIM, false),
        );
    }
}
