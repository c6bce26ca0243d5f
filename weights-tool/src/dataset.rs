//! A localization data set on disk: `poses.csv` (header
//! `id,x,y,heading,traversal,split`, then optional columns, of which
//! `odometry_m` is read), `images/<id>.png`, `submaps/<id>.bin` (KITTI
//! float32 x, y, z, intensity) and an optional `world.json` whose
//! `positive_radius_m` is the positive radius and whose `kidnap_index` says
//! where drives were carried elsewhere.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};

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

/// Reads `poses.csv`.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, header) = lines
        .next()
        .with_context(|| format!("{}: empty", path.display()))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    ensure!(
        cols.len() >= POSES_HEADER.len() && cols[..POSES_HEADER.len()] == POSES_HEADER,
        "{}: header must be `{}`, found `{header}`",
        path.display(),
        POSES_HEADER.join(",")
    );
    let odometry_col = cols.iter().position(|c| *c == "odometry_m");
    let mut poses = Vec::new();
    for (n, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let at = || format!("{} line {}", path.display(), n + 1);
        if f.len() < POSES_HEADER.len() {
            bail!(
                "{}: expected {} fields, found {}",
                at(),
                POSES_HEADER.len(),
                f.len()
            );
        }
        let num = |i: usize| -> Result<f32> {
            let field = f.get(i).copied().unwrap_or("");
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
        poses.push(Pose {
            id: f[0]
                .parse()
                .with_context(|| format!("{}: id `{}`", at(), f[0]))?,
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

/// `positive_radius_m` of `world.json` in `dir`, if the file exists.
pub fn world_radius(dir: &Path) -> Result<Option<f32>> {
    let path = dir.join("world.json");
    if !path.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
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
    let path = dir.join("world.json");
    if !path.exists() {
        return Ok(Default::default());
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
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
}
