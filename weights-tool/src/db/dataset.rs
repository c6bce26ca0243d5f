//! A localization data set on disk: `poses.csv` (header
//! `id,x,y,heading,traversal,split`, then optional columns, of which
//! `odometry_m` is read), `images/<id>.png`, `submaps/<id>.bin` (KITTI
//! float32 x, y, z, intensity) and an optional `world.json` whose
//! `positive_radius_m` is the positive radius and whose `kidnap_index` says
//! where drives were carried elsewhere.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};

/// One row of `poses.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    /// Place id (the file stem of its image and sub-map).
    pub id: u32,
    /// Position x, metres.
    pub x: f32,
    /// Position y, metres.
    pub y: f32,
    /// Heading, radians.
    pub heading: f32,
    /// Traversal name (e.g. `map`, `query`).
    pub traversal: String,
    /// Split name (`train`, `test`).
    pub split: String,
    /// The distance the wheels report since the drive's previous row,
    /// metres (the `odometry_m` column, if there is one).
    pub odometry_m: Option<f32>,
}

/// The columns `poses.csv` must start with.
pub const POSES_HEADER: [&str; 6] = ["id", "x", "y", "heading", "traversal", "split"];

/// Reads `poses.csv` (a regular file of at most
/// [`MAX_POSES_BYTES`](crate::io::limited_read::MAX_POSES_BYTES)): comma-separated,
/// with optional quotes, a UTF-8 byte-order mark and CRLF line endings
/// accepted, blank lines skipped, fields trimmed. Ids must be unique.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>> {
    let bytes =
        crate::io::limited_read::read_limited(path, crate::io::limited_read::MAX_POSES_BYTES)?;
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(&bytes);
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(bytes);
    // The records that are not blank lines, with their line numbers.
    let mut records = Vec::new();
    let mut lines = LineCounter::default();
    for r in reader.byte_records() {
        let r = r.with_context(|| format!("{}: not CSV", path.display()))?;
        // A record's position is where the reader stood before it skipped
        // empty lines and the rest of a CRLF: its line is counted here.
        let mut start = r.position().map_or(0, |p| p.byte() as usize);
        while matches!(bytes.get(start), Some(b'\r' | b'\n')) {
            start += 1;
        }
        let line = lines.line_at(bytes, start);
        let mut r = csv::StringRecord::from_byte_record(r)
            .map_err(|_| anyhow!("{} line {line}: not UTF-8", path.display()))?;
        r.trim();
        if !(r.len() == 1 && r[0].is_empty()) {
            records.push((line, r));
        }
    }
    let mut records = records.into_iter();
    let (_, header) = records
        .next()
        .with_context(|| format!("{}: empty", path.display()))?;
    let cols: Vec<&str> = header.iter().collect();
    ensure!(
        cols.len() >= POSES_HEADER.len() && cols[..POSES_HEADER.len()] == POSES_HEADER,
        "{}: header must be `{}`, found `{}`",
        path.display(),
        POSES_HEADER.join(","),
        cols.join(",")
    );
    let odometry_col = cols.iter().position(|c| *c == "odometry_m");
    let mut poses = Vec::new();
    let mut first_line: HashMap<u32, u64> = HashMap::new();
    for record in records {
        let (n, f) = record;
        let at = || format!("{} line {n}", path.display());
        if f.len() < POSES_HEADER.len() {
            bail!(
                "{}: expected {} fields, found {}",
                at(),
                POSES_HEADER.len(),
                f.len()
            );
        }
        let num = |i: usize| -> Result<f32> {
            let field = f.get(i).unwrap_or("");
            let v: f32 = field
                .parse()
                .with_context(|| format!("{}: {} `{field}`", at(), cols[i]))?;
            ensure!(v.is_finite(), "{}: {} is not finite", at(), cols[i]);
            Ok(v)
        };
        let odometry_m = odometry_col.map(num).transpose()?;
        if let Some(d) = odometry_m {
            ensure!(d >= 0.0, "{}: odometry_m is negative", at());
        }
        let id: u32 = f[0]
            .parse()
            .with_context(|| format!("{}: id `{}`", at(), &f[0]))?;
        if let Some(first) = first_line.insert(id, n) {
            bail!("{}: id {id} repeats line {first}", at());
        }
        poses.push(Pose {
            id,
            x: num(1)?,
            y: num(2)?,
            heading: num(3)?,
            traversal: f[4].to_string(),
            split: f[5].to_string(),
            odometry_m,
        });
    }
    Ok(poses)
}

/// Line numbers of byte offsets asked in increasing order: `\n`, `\r\n` and
/// a lone `\r` each end a line, as for the `csv` reader.
#[derive(Default)]
struct LineCounter {
    offset: usize,
    line: u64,
}

impl LineCounter {
    /// The line (from 1) of byte `offset` of `text`.
    fn line_at(&mut self, text: &[u8], offset: usize) -> u64 {
        let end = offset.min(text.len());
        for i in self.offset..end {
            if text[i] == b'\n' || (text[i] == b'\r' && text.get(i + 1) != Some(&b'\n')) {
                self.line += 1;
            }
        }
        self.offset = self.offset.max(end);
        self.line + 1
    }
}

/// The rows of `traversals` (one name, or several separated by commas; a name ending in
/// `*` stands for every traversal it starts, e.g. `query*`) in `split` (`all` for every
/// split), in file order.
pub fn select<'p>(poses: &'p [Pose], traversals: &str, split: &str) -> Vec<&'p Pose> {
    let matches = |name: &str, t: &str| match name.strip_suffix('*') {
        Some(prefix) => t.starts_with(prefix),
        None => t == name,
    };
    poses
        .iter()
        .filter(|p| traversals.split(',').any(|t| matches(t, &p.traversal)))
        .filter(|p| split == "all" || p.split == split)
        .collect()
}

/// `world.json` in `dir`.
pub fn world_path(dir: &Path) -> PathBuf {
    dir.join("world.json")
}

/// `world.json` in `dir` (a regular file of at most
/// [`MAX_WORLD_BYTES`](crate::io::limited_read::MAX_WORLD_BYTES)) and its path, if
/// the file exists.
fn read_world(dir: &Path) -> Result<Option<(PathBuf, serde_json::Value)>> {
    let path = world_path(dir);
    if !path.exists() {
        return Ok(None);
    }
    let bytes =
        crate::io::limited_read::read_limited(&path, crate::io::limited_read::MAX_WORLD_BYTES)?;
    let v =
        serde_json::from_slice(&bytes).with_context(|| format!("{}: not JSON", path.display()))?;
    Ok(Some((path, v)))
}

/// `positive_radius_m` of `world.json` in `dir`, if the file exists.
pub fn world_radius(dir: &Path) -> Result<Option<f32>> {
    let Some((path, v)) = read_world(dir)? else {
        return Ok(None);
    };
    match v.get("positive_radius_m") {
        None => Ok(None),
        Some(r) => {
            let r = r.as_f64().with_context(|| {
                format!("{}: positive_radius_m is not a number", path.display())
            })?;
            ensure!(
                r.is_finite() && r > 0.0,
                "{}: positive_radius_m must be positive",
                path.display()
            );
            Ok(Some(r as f32))
        }
    }
}

/// `kidnap_index` of `world.json` in `dir`: per drive, the index (within
/// the drive) of its first row after a kidnapping. Empty without the file or
/// the field.
pub fn world_kidnaps(dir: &Path) -> Result<std::collections::BTreeMap<String, usize>> {
    let Some((path, v)) = read_world(dir)? else {
        return Ok(Default::default());
    };
    let Some(map) = v.get("kidnap_index").and_then(|k| k.as_object()) else {
        return Ok(Default::default());
    };
    map.iter()
        .map(|(drive, k)| {
            let k = k
                .as_u64()
                .with_context(|| format!("{}: kidnap_index of {drive}", path.display()))?;
            Ok((drive.clone(), k as usize))
        })
        .collect()
}

/// The image of row `id`: `images/<id>.png` (or `.jpg`).
pub fn image_path(dir: &Path, id: u32) -> PathBuf {
    let png = dir.join("images").join(format!("{id}.png"));
    if png.exists() {
        return png;
    }
    let jpg = dir.join("images").join(format!("{id}.jpg"));
    if jpg.exists() {
        jpg
    } else {
        png
    }
}

/// The sub-map of row `id` in `submaps`: `<id>.bin`.
pub fn submap_path(submaps: &Path, id: u32) -> PathBuf {
    submaps.join(format!("{id}.bin"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("poses.csv");
        std::fs::write(
            &p,
            "id,x,y,heading,traversal,split\n3,1.5,-2,0.25,map,test\n4,2,3,0,query,train\n\n",
        )
        .unwrap();
        let poses = read_poses(&p).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(
            poses[0],
            Pose {
                id: 3,
                x: 1.5,
                y: -2.0,
                heading: 0.25,
                traversal: "map".into(),
                split: "test".into(),
                odometry_m: None,
            }
        );
        assert_eq!(select(&poses, "map", "all").len(), 1);
        assert_eq!(select(&poses, "query", "test").len(), 0);
        assert_eq!(select(&poses, "query,map", "all").len(), 2);
        assert_eq!(select(&poses, "query,map", "train")[0].id, 4);
        assert_eq!(select(&poses, "q*", "all")[0].id, 4);
        assert_eq!(select(&poses, "*", "all").len(), 2);
        assert_eq!(select(&poses, "query2*", "all").len(), 0);
        std::fs::write(&p, "id,x,y\n1,2,3\n").unwrap();
        assert!(read_poses(&p).unwrap_err().to_string().contains("header"));
        std::fs::write(&p, "id,x,y,heading,traversal,split\n1,nan,0,0,map,test\n").unwrap();
        assert!(read_poses(&p).is_err());
        std::fs::write(&p, "id,x,y,heading,traversal,split\n1,0,0,map,test\n").unwrap();
        assert!(read_poses(&p).unwrap_err().to_string().contains("fields"));
        assert_eq!(world_radius(dir.path()).unwrap(), None);
        std::fs::write(
            dir.path().join("world.json"),
            r#"{"positive_radius_m": 12.5}"#,
        )
        .unwrap();
        assert_eq!(world_radius(dir.path()).unwrap(), Some(12.5));
        std::fs::write(
            dir.path().join("world.json"),
            r#"{"positive_radius_m": -1}"#,
        )
        .unwrap();
        assert!(world_radius(dir.path()).is_err());
    }

    /// `read_poses` of `text` written to a temporary `poses.csv`.
    fn poses_of(text: &[u8]) -> Result<Vec<Pose>> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("poses.csv");
        std::fs::write(&p, text).unwrap();
        read_poses(&p)
    }

    fn error_of(text: &[u8]) -> String {
        format!("{:#}", poses_of(text).unwrap_err())
    }

    const PLAIN: &str =
        "id,x,y,heading,traversal,split\n3,1.5,-2,0.25,map,test\n4,2,3,0,query,train\n";

    #[test]
    fn poses_accept_a_bom_quotes_and_crlf() {
        let plain = poses_of(PLAIN.as_bytes()).unwrap();
        assert_eq!(plain.len(), 2);
        let mut bom = b"\xEF\xBB\xBF".to_vec();
        bom.extend_from_slice(PLAIN.as_bytes());
        assert_eq!(poses_of(&bom).unwrap(), plain);
        let quoted = "\"id\",\"x\",y,heading,traversal,\"split\"\n\
                      \"3\",1.5,\"-2\",0.25,\"map\",test\n4, 2 ,3,0,\" query \",\"train\"\n";
        assert_eq!(poses_of(quoted.as_bytes()).unwrap(), plain);
        let crlf = PLAIN.replace('\n', "\r\n");
        assert_eq!(poses_of(crlf.as_bytes()).unwrap(), plain);
        // All three, with blank and whitespace-only lines.
        let mut all = b"\xEF\xBB\xBF".to_vec();
        all.extend_from_slice(
            "id,x,y,heading,traversal,split,odometry_m\r\n\r\n  \r\n\
             \"3\",1.5,-2,0.25,\"map\",test,0\r\n4,2,3,0,query,train,\"1.25\"\r\n\r\n"
                .as_bytes(),
        );
        let poses = poses_of(&all).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[0].traversal, "map");
        assert_eq!(poses[1].odometry_m, Some(1.25));
        // Line numbers count the blank lines, with CRLF too.
        let e = error_of(
            b"\xEF\xBB\xBFid,x,y,heading,traversal,split\r\n\r\n1,0,0,0,map,test\r\n2,x,0,0,map,test\r\n",
        );
        assert!(
            e.ends_with("poses.csv line 4: x `x`: invalid float literal"),
            "{e}"
        );
    }

    #[test]
    fn poses_refuse_repeated_ids_naming_both_lines() {
        let e = error_of(
            b"id,x,y,heading,traversal,split\n12,0,0,0,map,test\n\n3,0,0,0,map,test\n\
              4,0,0,0,map,test\n5,0,0,0,map,test\n12,1,1,0,query,test\n",
        );
        assert!(e.ends_with("poses.csv line 7: id 12 repeats line 2"), "{e}");
        let e = error_of(
            b"id,x,y,heading,traversal,split\n\"7\",0,0,0,map,test\r\n7,0,0,0,map,test\r\n",
        );
        assert!(e.ends_with("poses.csv line 3: id 7 repeats line 2"), "{e}");
        // A quoted field may span lines.
        let e =
            error_of(b"id,x,y,heading,traversal,split\n5,0,0,0,\"ma\np\",test\n5,0,0,0,map,test\n");
        assert!(e.ends_with("poses.csv line 4: id 5 repeats line 2"), "{e}");
    }

    #[test]
    fn poses_errors_name_the_file_and_line() {
        let e = error_of(b"");
        assert!(e.ends_with("poses.csv: empty"), "{e}");
        let e = error_of(b"\n  \n");
        assert!(e.ends_with("poses.csv: empty"), "{e}");
        let e = error_of(b"id;x;y;heading;traversal;split\n");
        assert!(
            e.ends_with("header must be `id,x,y,heading,traversal,split`, found `id;x;y;heading;traversal;split`"),
            "{e}"
        );
        let head = "id,x,y,heading,traversal,split,odometry_m\n";
        let e = error_of(format!("{head}1,0,0,0,map,test,-1\n").as_bytes());
        assert!(
            e.ends_with("poses.csv line 2: odometry_m is negative"),
            "{e}"
        );
        let e = error_of(format!("{head}1,0,0,inf,map,test,0\n").as_bytes());
        assert!(
            e.ends_with("poses.csv line 2: heading is not finite"),
            "{e}"
        );
        let e = error_of(format!("{head}1,0,0,0,map,test\n").as_bytes());
        assert!(e.contains("poses.csv line 2: odometry_m ``"), "{e}");
        let e = error_of(format!("{head}\n-1,0,0,0,map,test,0\n").as_bytes());
        assert!(e.contains("poses.csv line 3: id `-1`"), "{e}");
        let e = error_of(format!("{head}1,0,0,0,map\n").as_bytes());
        assert!(
            e.ends_with("poses.csv line 2: expected 6 fields, found 5"),
            "{e}"
        );
        let e = error_of(b"id,x,y,heading,traversal,split\n1,0,0,0,m\xFFp,test\n");
        assert!(e.ends_with("poses.csv line 2: not UTF-8"), "{e}");
    }
}
