//! Top-1 agreement of compact database storages with exact f32 search on
//! demo town 1: the main job's int8 blobs (image blob on raw u8 RGB, point
//! blob for the database), the whole mapping drive as the database, every
//! image of both query drives as queries.
//!
//! For each model pair: the f32 database searched exactly (the reference),
//! plain int8, f16, and int8-refine with shortlists R = 1 ..= 64 (and, as
//! the alternative second section, the int8 shortlist re-ranked on f16).
//!
//! `cargo run --release -p panoloc-demo --example refine_agreement`

use anyhow::{anyhow, Result};
use demo_world::{Traversal, World, WorldConfig};
use panoloc::format::database::Storage;
use panoloc::{Database, Model};
use panoloc_demo::{
    calibration_world, convert_image, database_entries, model_path, CALIBRATION_STRIDE,
};
use rayon::prelude::*;
use weights_tool::db::blob::build_blob;
use weights_tool::db::recall::{nearest, nearest_refined};

const SHORTLISTS: [usize; 7] = [1, 2, 4, 8, 16, 32, 64];

fn main() -> Result<()> {
    let world = World::generate(&WorldConfig::default());
    let radius = world.config().positive_radius_m;
    let calib = calibration_world();
    let mut queries = world.poses_of(Traversal::Query(1)).to_vec();
    queries.extend_from_slice(world.poses_of(Traversal::Query(2)));
    for (name, image, points) in [
        (
            "AE-Spherical",
            "image_ae_spherical.pth.tar",
            "point_ae_spherical.ckpt",
        ),
        ("ResNet", "image_resnet.pth.tar", "point_resnet.ckpt"),
    ] {
        let image_blob = convert_image(&calib, &model_path(image), CALIBRATION_STRIDE)?;
        let (_, entries) =
            database_entries(&world, &calib, &model_path(points), CALIBRATION_STRIDE)?;
        let model = Model::from_blob(image_blob.bytes()).map_err(|e| anyhow!("{e}"))?;
        let d = model.descriptor_len();
        let desc: Vec<Vec<f32>> = queries
            .par_iter()
            .map_init(
                || vec![0u8; model.arena_bytes()],
                |arena, p| {
                    let rgb = world.render_image(p).into_raw();
                    let mut out = vec![0.0; d];
                    model
                        .embed_image_u8(&rgb, arena, &mut out)
                        .map(|_| out)
                        .map_err(|e| anyhow!("{e}"))
                },
            )
            .collect::<Result<_>>()?;
        let blobs: Vec<_> = [Storage::F32, Storage::F16, Storage::I8, Storage::I8Refine]
            .iter()
            .map(|&s| build_blob(&entries, s, radius))
            .collect::<Result<_>>()?;
        let dbs: Vec<Database<'_>> = blobs
            .iter()
            .map(|b| Database::from_blob(b.bytes()).map_err(|e| anyhow!("{e}")))
            .collect::<Result<_>>()?;
        let [f32_db, f16_db, i8_db, refine_db] = [dbs[0], dbs[1], dbs[2], dbs[3]];
        let top1 = |db: &Database<'_>, q: &[f32]| -> Result<usize> { Ok(nearest(db, q, 1)?[0].0) };
        let (mut plain, mut half) = (0, 0);
        let mut refine = [0usize; SHORTLISTS.len()];
        let mut refine_f16 = [0usize; SHORTLISTS.len()];
        let mut refine_top5 = 0;
        let mut gaps = Vec::new();
        // Single-shot recall@1 (2D->3D, the world's radius) per storage:
        // f32, int8, int8-refine.
        let mut found = [0usize; 3];
        for (q, pose) in desc.iter().zip(&queries) {
            for (f, db) in found.iter_mut().zip([&f32_db, &i8_db, &refine_db]) {
                let e = db.entry(top1(db, q)?).map_err(|e| anyhow!("{e}"))?;
                let (dx, dy) = (e.position[0] - pose.x, e.position[1] - pose.y);
                *f += usize::from(dx.hypot(dy) <= radius);
            }
            let exact = nearest(&f32_db, q, 5)?;
            let want = exact[0].0;
            gaps.push((exact[1].1 - exact[0].1) / exact[0].1);
            plain += usize::from(top1(&i8_db, q)? == want);
            half += usize::from(top1(&f16_db, q)? == want);
            for (k, &r) in SHORTLISTS.iter().enumerate() {
                refine[k] += usize::from(nearest_refined(&refine_db, q, 1, r)?[0].0 == want);
                let mut short = nearest(&i8_db, q, r)?;
                f16_db.rerank(q, &mut short).map_err(|e| anyhow!("{e}"))?;
                refine_f16[k] += usize::from(short[0].0 == want);
            }
            let got = nearest(&refine_db, q, 5)?;
            refine_top5 += usize::from(got.iter().map(|h| h.0).eq(exact.iter().map(|h| h.0)));
        }
        let n = desc.len();
        let pct = |a: usize| 100.0 * a as f64 / n as f64;
        gaps.sort_by(f32::total_cmp);
        let tight = gaps.iter().filter(|&&g| g < 1e-3).count();
        println!(
            "{name}: {} database entries of {d} values, {n} queries (both query drives); \
             f32 top-2 gap < 0.1 %: {tight} queries, smallest {:.2e}",
            entries.place_ids.len(),
            gaps[0]
        );
        println!(
            "  int8        top-1 = f32: {plain}/{n} ({:.2} %)",
            pct(plain)
        );
        println!("  f16         top-1 = f32: {half}/{n} ({:.2} %)", pct(half));
        for (k, &r) in SHORTLISTS.iter().enumerate() {
            println!(
                "  int8-refine R={r:<2} top-1 = f32: {}/{n} ({:.2} %) | int8 shortlist re-ranked on f16: {}/{n} ({:.2} %)",
                refine[k],
                pct(refine[k]),
                refine_f16[k],
                pct(refine_f16[k])
            );
        }
        println!(
            "  int8-refine R={} top-5 order = f32: {refine_top5}/{n} ({:.2} %)",
            panoloc::database::REFINE_SHORTLIST,
            pct(refine_top5)
        );
        println!(
            "  recall@1 (2D->3D, {radius} m): f32 {:.2} %, int8 {:.2} %, int8-refine {:.2} %",
            pct(found[0]),
            pct(found[1]),
            pct(found[2])
        );
    }
    Ok(())
}
