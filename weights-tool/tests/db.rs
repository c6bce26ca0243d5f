//! End-to-end tests of `weights-tool db` (build, inspect, query, eval) on a
//! tiny synthetic data set written to a temp dir: 12 map places 30 m apart
//! with a query 2 m beside each, using golden scenes (images and clouds of
//! `host-tests/golden/extra_*.npy`) and the small golden models.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde_json::Value;
use tempfile::TempDir;

mod common;
use common::{golden, run};

/// Map places (each with one query).
const PLACES: usize = 12;
/// First golden scene used (the retrieval part of `extra_*.npy`).
const FIRST_SCENE: usize = 24;

fn run_ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "weights-tool {args:?} failed:\nstdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn run_err(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        !o.status.success(),
        "weights-tool {args:?} unexpectedly succeeded"
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn json(args: &[&str]) -> Value {
    serde_json::from_str(&run_ok(args)).expect("JSON output")
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

fn read_npy<T: npyz::Deserialize>(path: &Path) -> (Vec<u64>, Vec<T>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec().unwrap())
}

/// The data set, the two model blobs and the descriptors `embed` gives.
struct Fixture {
    dir: TempDir,
    image_blob: PathBuf,
    point_blob: PathBuf,
    /// Image descriptors of the queries (ids 100 + i).
    query_images: Vec<Vec<f32>>,
    /// Point descriptors of the map (ids i).
    map_points: Vec<Vec<f32>>,
}

impl Fixture {
    fn data(&self) -> &Path {
        self.dir.path()
    }
}

fn map_pos(i: usize) -> [f32; 2] {
    [30.0 * i as f32, 0.0]
}

fn query_pos(i: usize) -> [f32; 2] {
    [30.0 * i as f32 + 2.0, 1.0]
}

/// Writes the data set once: map rows `i` (test), queries `100 + i` (test)
/// with the same scenes, and three map rows `50..53` in the train split.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("images")).unwrap();
        std::fs::create_dir_all(d.join("submaps")).unwrap();
        let (ishape, pixels) = read_npy::<u8>(&golden("extra_images.npy"));
        let (pshape, points) = read_npy::<f32>(&golden("extra_points.npy"));
        let (h, w) = (ishape[1] as u32, ishape[2] as u32);
        let image_len = (h * w * 3) as usize;
        let cloud_len = (pshape[1] * 3) as usize;
        let write_scene = |id: usize, scene: usize| {
            let px = pixels[scene * image_len..(scene + 1) * image_len].to_vec();
            image::RgbImage::from_raw(w, h, px)
                .unwrap()
                .save(d.join("images").join(format!("{id}.png")))
                .unwrap();
            let bin: Vec<u8> = points[scene * cloud_len..(scene + 1) * cloud_len]
                .chunks(3)
                .flat_map(|p| [p[0], p[1], p[2], 0.0])
                .flat_map(f32::to_le_bytes)
                .collect();
            std::fs::write(d.join("submaps").join(format!("{id}.bin")), bin).unwrap();
        };
        let mut csv = String::from("id,x,y,heading,traversal,split\n");
        for i in 0..PLACES {
            write_scene(i, FIRST_SCENE + i);
            write_scene(100 + i, FIRST_SCENE + i);
            let [x, y] = map_pos(i);
            csv += &format!("{i},{x},{y},0.5,map,test\n");
            let [x, y] = query_pos(i);
            csv += &format!("{},{x},{y},0.25,query,test\n", 100 + i);
        }
        for i in 50..53 {
            write_scene(i, FIRST_SCENE + PLACES + i - 50);
            csv += &format!("{i},{},500,0,map,train\n", 30 * i);
        }
        std::fs::write(d.join("poses.csv"), csv).unwrap();
        std::fs::write(d.join("world.json"), r#"{"positive_radius_m": 20.0}"#).unwrap();

        let image_blob = d.join("image.blob");
        let point_blob = d.join("point.blob");
        run_ok(&[
            "convert",
            s(&golden("image_ae_spherical.pth.tar")),
            "-o",
            s(&image_blob),
            "--input-size",
            "64x128",
        ]);
        run_ok(&[
            "convert",
            s(&golden("point_ae.ckpt")),
            "-o",
            s(&point_blob),
            "--points",
            "512",
        ]);
        let embed = |blob: &Path, files: Vec<PathBuf>, out: &str| -> Vec<Vec<f32>> {
            let out = d.join(out);
            let mut args = vec![
                "embed".to_string(),
                s(blob).into(),
                "-o".into(),
                s(&out).into(),
            ];
            args.extend(files.iter().map(|f| s(f).to_string()));
            run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
            let (shape, v) = read_npy::<f32>(&out);
            v.chunks(shape[1] as usize).map(<[f32]>::to_vec).collect()
        };
        let query_images = embed(
            &image_blob,
            (0..PLACES)
                .map(|i| d.join("images").join(format!("{}.png", 100 + i)))
                .collect(),
            "q.npy",
        );
        let map_points = embed(
            &point_blob,
            (0..PLACES)
                .map(|i| d.join("submaps").join(format!("{i}.bin")))
                .collect(),
            "m.npy",
        );
        Fixture {
            dir,
            image_blob,
            point_blob,
            query_images,
            map_points,
        }
    })
}

fn build_db(f: &Fixture, precision: &str) -> PathBuf {
    let out = f.data().join(format!("db_{precision}.bin"));
    let d = f.data();
    let stdout = run_ok(&[
        "db",
        "build",
        "--model",
        s(&f.point_blob),
        "--submaps",
        s(&d.join("submaps")),
        "--poses",
        s(&d.join("poses.csv")),
        "-o",
        s(&out),
        "--precision",
        precision,
    ]);
    assert!(stdout.contains(&format!("{PLACES} entries")), "{stdout}");
    out
}

/// Squared distances of `q` to every row of `db`, and the indices nearest first.
fn brute(db: &[Vec<f32>], q: &[f32]) -> (Vec<f64>, Vec<usize>) {
    let d: Vec<f64> = db
        .iter()
        .map(|x| x.iter().zip(q).map(|(a, b)| f64::from(a - b).powi(2)).sum())
        .collect();
    let mut order: Vec<usize> = (0..db.len()).collect();
    order.sort_by(|&a, &b| d[a].total_cmp(&d[b]).then(a.cmp(&b)));
    (d, order)
}

#[test]
fn build_and_inspect_every_precision() {
    let f = fixture();
    let dim = f.map_points[0].len();
    // int8-refine: an int8 code and an int8 residual per value.
    for (precision, elem, scale) in [
        ("f32", 4, 0),
        ("f16", 2, 0),
        ("int8", 1, 4),
        ("int8-refine", 2, 4),
    ] {
        let db = build_db(f, precision);
        let r = json(&["db", "inspect", s(&db), "--json"]);
        assert_eq!(r["entries"], PLACES, "{r}");
        assert_eq!(r["dim"], dim);
        assert_eq!(r["precision"], precision);
        assert_eq!(r["version"], if precision == "int8-refine" { 2 } else { 1 });
        assert_eq!(
            r["refine_shortlist"].is_null(),
            precision != "int8-refine",
            "{r}"
        );
        assert_eq!(r["headings"], true);
        assert_eq!(r["radius_m"], 20.0);
        // descriptor, scale, id, x y, heading
        assert_eq!(r["bytes_per_entry"], dim * elem + scale + 4 + 8 + 4);
        assert_eq!(r["total_bytes"], std::fs::metadata(&db).unwrap().len());
        // The train rows (ids 50..53) are not in the test split.
        assert_eq!(r["place_id_range"], serde_json::json!([0, PLACES - 1]));
        assert_eq!(
            r["x_range"],
            serde_json::json!([0.0, 30.0 * (PLACES - 1) as f64])
        );
        let text = run_ok(&["db", "inspect", s(&db)]);
        assert!(
            text.contains(&format!(
                "{PLACES} entries of {dim} values ({precision}, with headings)"
            )),
            "{text}"
        );
    }
    // --split all takes the train rows too.
    let d = f.data();
    let all = d.join("db_all.bin");
    run_ok(&[
        "db",
        "build",
        "--model",
        s(&f.point_blob),
        "--submaps",
        s(&d.join("submaps")),
        "--poses",
        s(&d.join("poses.csv")),
        "-o",
        s(&all),
        "--split",
        "all",
        "--radius",
        "7.5",
    ]);
    let r = json(&["db", "inspect", s(&all), "--json"]);
    assert_eq!(r["entries"], PLACES + 3);
    assert_eq!(r["radius_m"], 7.5);
}

#[test]
fn query_matches_brute_force_on_embed_output() {
    let f = fixture();
    let db = build_db(f, "f32");
    // Same-modal: a map sub-map finds itself at distance 0.
    let r = json(&[
        "db",
        "query",
        "--model",
        s(&f.point_blob),
        "--db",
        s(&db),
        s(&f.data().join("submaps/3.bin")),
        "--top-k",
        "3",
        "--json",
    ]);
    let hits = r[0]["hits"].as_array().unwrap();
    assert_eq!(hits.len(), 3);
    assert_eq!(hits[0]["place_id"], 3);
    assert_eq!(hits[0]["distance"], 0.0);
    assert_eq!(hits[0]["position"], serde_json::json!([90.0, 0.0]));
    let c = hits[0]["confidence"].as_f64().unwrap();
    assert!(c > 0.0 && c <= 1.0, "{c}");
    // Cross-modal: an image query ranks the map as brute force on the
    // descriptors of `embed` does.
    let q = f.data().join("images/105.png");
    let r = json(&[
        "db",
        "query",
        "--model",
        s(&f.image_blob),
        "--db",
        s(&db),
        s(&q),
        "--top-k",
        "5",
        "--json",
    ]);
    let hits = r[0]["hits"].as_array().unwrap();
    let (dist, order) = brute(&f.map_points, &f.query_images[5]);
    for (rank, h) in hits.iter().enumerate() {
        let i = order[rank];
        assert_eq!(h["rank"], rank);
        assert_eq!(h["index"], i, "rank {rank}");
        assert_eq!(h["place_id"], i);
        let got = h["distance"].as_f64().unwrap();
        assert!(
            (got - dist[i]).abs() <= 1e-5 * dist[i].max(1e-12),
            "{got} vs {}",
            dist[i]
        );
        let c = h["confidence"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&c));
        if rank > 0 {
            // Places 30 m apart: every other entry lies elsewhere, so any
            // match below the first is beaten by one elsewhere.
            assert_eq!(c, 0.0);
        }
    }
    let text = run_ok(&[
        "db",
        "query",
        "--model",
        s(&f.image_blob),
        "--db",
        s(&db),
        s(&q),
    ]);
    assert!(
        text.contains("confidence") && text.lines().count() == 7,
        "{text}"
    );
    // Int8: the same nearest entry for the same-modal query.
    let db8 = build_db(f, "int8");
    let r = json(&[
        "db",
        "query",
        "--model",
        s(&f.point_blob),
        "--db",
        s(&db8),
        s(&f.data().join("submaps/7.bin")),
        "--top-k",
        "1",
        "--json",
    ]);
    assert_eq!(r[0]["hits"][0]["place_id"], 7);
    // Int8-refine: the brute-force order of the cross-modal query, with its
    // distances to the 16-bit values' precision.
    let refine = build_db(f, "int8-refine");
    let r = json(&[
        "db",
        "query",
        "--model",
        s(&f.image_blob),
        "--db",
        s(&refine),
        s(&q),
        "--top-k",
        "5",
        "--json",
    ]);
    let hits = r[0]["hits"].as_array().unwrap();
    assert_eq!(hits.len(), 5);
    for (rank, h) in hits.iter().enumerate() {
        let i = order[rank];
        assert_eq!(h["index"], i, "rank {rank}");
        let got = h["distance"].as_f64().unwrap();
        assert!(
            (got - dist[i]).abs() <= 1e-3 * dist[i],
            "{got} vs {}",
            dist[i]
        );
    }
}

/// recall@n of the 2D->3D task by brute force on `embed` descriptors.
fn brute_recall(f: &Fixture, n: usize) -> f64 {
    let mut found = 0;
    for (i, q) in f.query_images.iter().enumerate() {
        let (_, order) = brute(&f.map_points, q);
        let qp = query_pos(i);
        found += usize::from(order[..n.min(PLACES)].iter().any(|&j| {
            let p = map_pos(j);
            (p[0] - qp[0]).hypot(p[1] - qp[1]) <= 20.0
        }));
    }
    found as f64 / PLACES as f64
}

#[test]
fn eval_reports_every_task() {
    let f = fixture();
    let r = json(&[
        "db",
        "eval",
        "--image-model",
        s(&f.image_blob),
        "--point-model",
        s(&f.point_blob),
        "--data",
        s(f.data()),
        "--json",
    ]);
    assert_eq!(r["radius_m"], 20.0);
    assert_eq!(r["precision"], "f32");
    let tasks = r["tasks"].as_array().unwrap();
    let names: Vec<&str> = tasks.iter().map(|t| t["task"].as_str().unwrap()).collect();
    assert_eq!(names, ["2D->3D", "3D->2D", "2D->2D", "3D->3D"]);
    for t in tasks {
        assert_eq!(t["database"], PLACES);
        assert_eq!(t["queries"], PLACES);
        assert_eq!(t["evaluated"], PLACES);
        assert_eq!(t["one_percent_n"], 1);
        // Exactly one map place lies within 20 m of each query.
        assert!((t["chance"].as_f64().unwrap() - 1.0 / PLACES as f64).abs() < 1e-12);
        let at: Vec<f64> = t["recall_at"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p[1].as_f64().unwrap())
            .collect();
        assert!(at.windows(2).all(|w| w[0] <= w[1]), "{at:?}");
        // N = 20 > 12 entries: every query is found.
        assert_eq!(at[3], 1.0);
        assert_eq!(t["recall_one_percent"], at[0]);
    }
    // Same scenes in both traversals: same-modal retrieval is exact.
    for t in &tasks[2..] {
        assert_eq!(t["recall_at"][0][1], 1.0, "{}", t["task"]);
    }
    for (k, n) in [1, 5, 10].iter().enumerate() {
        assert_eq!(
            tasks[0]["recall_at"][k][1].as_f64().unwrap(),
            brute_recall(f, *n),
            "R@{n}"
        );
    }
    // int8-refine: 12 entries, all in the shortlist, re-ranked by their
    // 16-bit values: the f32 table.
    let refine = json(&[
        "db",
        "eval",
        "--image-model",
        s(&f.image_blob),
        "--point-model",
        s(&f.point_blob),
        "--data",
        s(f.data()),
        "--precision",
        "int8-refine",
        "--json",
    ]);
    assert_eq!(refine["precision"], "int8-refine");
    for (a, b) in refine["tasks"].as_array().unwrap().iter().zip(tasks) {
        assert_eq!(a["recall_at"], b["recall_at"], "{}", a["task"]);
    }
    // Text table, one model only, int8 databases, radius override.
    let text = run_ok(&[
        "db",
        "eval",
        "--point-model",
        s(&f.point_blob),
        "--data",
        s(f.data()),
        "--precision",
        "int8",
    ]);
    assert!(
        text.contains("3D->3D") && !text.contains("2D->") && text.contains("precision int8"),
        "{text}"
    );
    let r = json(&[
        "db",
        "eval",
        "--image-model",
        s(&f.image_blob),
        "--data",
        s(f.data()),
        "--radius",
        "1",
        "--json",
    ]);
    // Queries lie 2.2 m from their place: none has a positive within 1 m.
    assert_eq!(r["tasks"][0]["evaluated"], 0);
}

#[test]
fn eval_compares_with_a_baseline() {
    let f = fixture();
    let d = f.data();
    let eval = |extra: &[&str]| {
        let mut args = vec!["db", "eval", "--data", s(d), "--json"];
        args.extend_from_slice(extra);
        json(&args)
    };
    let models = [
        "--image-model",
        s(&f.image_blob),
        "--point-model",
        s(&f.point_blob),
    ];
    // Against themselves: no query differs.
    let same = eval(&[&models[..], &["--baseline-image-model", s(&f.image_blob)]].concat());
    for t in same["tasks"].as_array().unwrap() {
        let p = &t["against_baseline"];
        assert_eq!(p["queries"], PLACES, "{}", t["task"]);
        assert_eq!(
            (
                &p["nearest_differs"],
                &p["found_only_here"],
                &p["found_only_baseline"]
            ),
            (&Value::from(0), &Value::from(0), &Value::from(0))
        );
        assert_eq!(p["p_value"], 1.0);
    }
    assert!(!eval(&models).to_string().contains("against_baseline"));
    // Against another image model: the discordant queries are the recall@1
    // difference from that model's own evaluation; 3D->3D is unchanged.
    let other = d.join("other_image.blob");
    run_ok(&[
        "convert",
        s(&golden("image_resnet.pth.tar")),
        "-o",
        s(&other),
        "--input-size",
        "64x128",
    ]);
    let here = eval(&[&models[..], &["--baseline-image-model", s(&other)]].concat());
    let base = eval(&[
        "--image-model",
        s(&other),
        "--point-model",
        s(&f.point_blob),
    ]);
    let text = run_ok(
        &[
            &["db", "eval", "--data", s(d)][..],
            &models[..],
            &["--baseline-image-model", s(&other)],
        ]
        .concat(),
    );
    assert!(text.contains("against the baseline models"), "{text}");
    let mut differs = 0;
    for (t, b) in here["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .zip(base["tasks"].as_array().unwrap())
    {
        let p = &t["against_baseline"];
        let count = |k: &str| p[k].as_i64().unwrap();
        let r1 = |t: &Value| t["recall_at"][0][1].as_f64().unwrap();
        let change = (r1(t) - r1(b)) * PLACES as f64;
        assert_eq!(
            (count("found_only_here") - count("found_only_baseline")) as f64,
            change.round(),
            "{}",
            t["task"]
        );
        let p_value = p["p_value"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&p_value));
        differs += count("nearest_differs");
        if t["task"] == "3D->3D" {
            assert_eq!(count("nearest_differs"), 0);
        }
    }
    assert!(
        differs > 0,
        "the other image model changes no nearest entry"
    );
    let err = run_err(&[
        "db",
        "eval",
        "--data",
        s(d),
        "--image-model",
        s(&f.image_blob),
        "--baseline-point-model",
        s(&f.point_blob),
    ]);
    assert!(err.contains("baseline model needs"), "{err}");
    // Several query traversals: the map as queries too.
    let both = eval(&[&models[..], &["--query-traversal", "query,map"]].concat());
    assert_eq!(both["tasks"][0]["queries"], 2 * PLACES);
}

#[test]
fn errors_are_reported() {
    let f = fixture();
    let d = f.data();
    let err = run_err(&["db", "inspect", s(&f.point_blob)]);
    assert!(err.contains("bad magic"), "{err}");
    let build = |model: &Path, traversal: &str| {
        run_err(&[
            "db",
            "build",
            "--model",
            s(model),
            "--submaps",
            s(&d.join("submaps")),
            "--poses",
            s(&d.join("poses.csv")),
            "-o",
            s(&d.join("never.bin")),
            "--traversal",
            traversal,
        ])
    };
    assert!(build(&f.image_blob, "map").contains("point-cloud model"));
    assert!(build(&f.point_blob, "nowhere").contains("no rows"));
    let err = run_err(&["db", "eval", "--data", s(d)]);
    assert!(err.contains("--image-model"), "{err}");
    let err = run_err(&[
        "db",
        "query",
        "--model",
        s(&f.point_blob),
        "--db",
        s(&f.point_blob),
        s(&d.join("submaps/1.bin")),
    ]);
    assert!(err.contains("invalid database"), "{err}");
    assert!(!d.join("never.bin").exists());
}

/// A data set of three map places copied from the fixture's (sub-maps 0, 1,
/// 2, `poses.csv`, `world.json`) with a copy of the point blob, `point.blob`.
fn tiny_dataset(f: &Fixture) -> TempDir {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir(d.join("submaps")).unwrap();
    for i in 0..3 {
        let name = format!("submaps/{i}.bin");
        std::fs::copy(f.data().join(&name), d.join(&name)).unwrap();
    }
    std::fs::copy(&f.point_blob, d.join("point.blob")).unwrap();
    std::fs::write(
        d.join("poses.csv"),
        "id,x,y,heading,traversal,split\n0,0,0,0,map,test\n1,30,0,0,map,test\n2,60,0,0,map,test\n",
    )
    .unwrap();
    std::fs::write(d.join("world.json"), r#"{"positive_radius_m": 20.0}"#).unwrap();
    dir
}

/// `db build` of the tiny data set in `d` to `output`.
fn build_tiny(d: &Path, output: &Path) -> std::process::Output {
    run(&[
        "db",
        "build",
        "--model",
        s(&d.join("point.blob")),
        "--submaps",
        s(&d.join("submaps")),
        "--poses",
        s(&d.join("poses.csv")),
        "-o",
        s(output),
    ])
}

/// The names and contents of every file under `dir`.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files.extend(tree(&p));
        } else {
            files.push((p.clone(), std::fs::read(&p).unwrap_or_default()));
        }
    }
    files.sort();
    files
}

#[test]
fn build_refuses_an_output_that_is_an_input() {
    let f = fixture();
    let dir = tiny_dataset(f);
    let d = dir.path();
    #[cfg(unix)]
    std::os::unix::fs::symlink(d.join("poses.csv"), d.join("link.csv")).unwrap();
    let before = tree(d);
    let cases = [
        (d.join("poses.csv"), d.join("poses.csv")),
        (d.join("point.blob"), d.join("point.blob")),
        (d.join("submaps/1.bin"), d.join("submaps").join("1.bin")),
        (d.join("world.json"), d.join("world.json")),
        (d.join("submaps/../poses.csv"), d.join("poses.csv")),
        #[cfg(unix)]
        (d.join("link.csv"), d.join("poses.csv")),
    ];
    for (output, input) in &cases {
        let o = build_tiny(d, output);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "-o {}: {err}", output.display());
        assert!(
            err.contains(&format!(
                "output {} is also an input ({}); refusing to overwrite it",
                output.display(),
                input.display()
            )),
            "{err}"
        );
        assert_eq!(tree(d), before, "-o {}", output.display());
    }
    // Refused before the embedding: a bad sub-map is not reached.
    let good = std::fs::read(d.join("submaps/2.bin")).unwrap();
    std::fs::write(d.join("submaps/2.bin"), b"short").unwrap();
    let o = build_tiny(d, &d.join("poses.csv"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("is also an input") && !err.contains("KITTI"),
        "{err}"
    );
    std::fs::write(d.join("submaps/2.bin"), good).unwrap();
    // A new file is written, atomically.
    let out = d.join("map.db");
    let o = build_tiny(d, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = json(&["db", "inspect", s(&out), "--json"]);
    assert_eq!(r["entries"], 3);
    assert_eq!(tree(d).len(), before.len() + 1);
}

/// Runs the tool with `args` and fails the test if it takes more than a
/// minute (a read that blocks).
fn run_soon(args: &[&str]) -> std::process::Output {
    let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let _ = tx.send(run(&args));
    });
    rx.recv_timeout(std::time::Duration::from_secs(60))
        .expect("weights-tool did not finish within a minute")
}

#[test]
fn build_refuses_submaps_that_are_not_small_regular_files() {
    let f = fixture();
    let dir = tiny_dataset(f);
    let d = dir.path();
    let submap = d.join("submaps/1.bin");
    let out = d.join("map.db");
    let build = || {
        run_soon(&[
            "db",
            "build",
            "--model",
            s(&d.join("point.blob")),
            "--submaps",
            s(&d.join("submaps")),
            "--poses",
            s(&d.join("poses.csv")),
            "-o",
            s(&out),
        ])
    };
    let refused = |what: &str| {
        let o = build();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{what}: {err}");
        assert!(err.contains(what), "{err}");
        assert!(!out.exists());
    };
    std::fs::remove_file(&submap).unwrap();
    std::fs::create_dir(&submap).unwrap();
    refused("1.bin: a directory; expected a regular file");
    std::fs::remove_dir(&submap).unwrap();
    // A sparse sub-map of 1 GiB.
    std::fs::File::create(&submap)
        .unwrap()
        .set_len(1 << 30)
        .unwrap();
    refused("1.bin: 1073741824 bytes, more than the limit of 64 MiB");
    std::fs::remove_file(&submap).unwrap();
    #[cfg(unix)]
    {
        if Path::new("/dev/zero").exists() {
            std::os::unix::fs::symlink("/dev/zero", &submap).unwrap();
            refused("1.bin: a character device");
            std::fs::remove_file(&submap).unwrap();
        }
        let made = std::process::Command::new("mkfifo").arg(&submap).status();
        if made.is_ok_and(|s| s.success()) {
            refused("1.bin: a FIFO");
            std::fs::remove_file(&submap).unwrap();
        } else {
            eprintln!("FIFO case skipped: mkfifo is not available");
        }
    }
    // The poses and world.json are read under the same rules.
    std::fs::copy(f.data().join("submaps/1.bin"), &submap).unwrap();
    std::fs::remove_file(d.join("world.json")).unwrap();
    std::fs::create_dir(d.join("world.json")).unwrap();
    refused("world.json: a directory");
    std::fs::remove_dir(d.join("world.json")).unwrap();
    let o = build();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn eval_warns_when_the_queries_are_database_rows() {
    let f = fixture();
    let eval = |query_traversal: &str| {
        let o = run(&[
            "db",
            "eval",
            "--point-model",
            s(&f.point_blob),
            "--data",
            s(f.data()),
            "--query-traversal",
            query_traversal,
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: Value = serde_json::from_slice(&o.stdout).unwrap();
        (String::from_utf8_lossy(&o.stderr).into_owned(), report)
    };
    let (err, r) = eval("map");
    assert!(
        err.contains("warning: every query row is also a database row: the same-modal tasks"),
        "{err}"
    );
    let warnings = r["warnings"].as_array().unwrap();
    assert_eq!(warnings.len(), 1, "{r}");
    assert!(err.contains(warnings[0].as_str().unwrap()), "{err}");
    assert_eq!(r["tasks"][0]["recall_at"][0][1], 1.0);
    let (err, r) = eval("query,map");
    assert!(
        err.contains(&format!(
            "warning: {PLACES} of {} query rows are also database rows (ids 0, 1, 2, 3, 4, ...)",
            2 * PLACES
        )),
        "{err}"
    );
    assert_eq!(r["warnings"].as_array().unwrap().len(), 1);
    let (err, r) = eval("query");
    assert!(!err.contains("database row"), "{err}");
    assert!(r.get("warnings").is_none(), "{r}");
}
