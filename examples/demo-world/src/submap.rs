//! LiDAR sub-maps as PointNetVLAD builds them: scans of one drive accumulated with their known
//! poses, cut to a disc around a pose, ground removed, voxel-downsampled, reduced to exactly
//! `points` records, expressed in the pose's vehicle frame and normalised.

use rand::seq::SliceRandom;
use rand::Rng;

/// Sub-map parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SubmapConfig {
    /// Radius of the disc kept around the pose, metres; also the normalisation scale.
    pub radius_m: f32,
    /// Points below this world height are ground and dropped, metres.
    pub ground_z_m: f32,
    /// Edge of the downsampling voxels, metres.
    pub voxel_m: f32,
    /// Exact number of records in a sub-map.
    pub points: usize,
}

/// What a world-frame scan taken at (x, y) contributes to sub-maps: its points above the ground
/// and within 2 radii of (x, y). Every point of a sub-map whose pose lies within `radius_m`
/// of the scan's pose is among them; a source pose can lie farther in the plane (a query drive
/// offset to the outside of a turn covers more than `radius_m` over `radius_m` of the route),
/// and then this bound, part of the sub-map's definition, drops points at the far edge.
pub fn prefilter(scan: Vec<[f32; 4]>, x: f32, y: f32, cfg: &SubmapConfig) -> Vec<[f32; 4]> {
    let r2 = (2.0 * cfg.radius_m).powi(2);
    scan.into_iter()
        .filter(|p| p[2] >= cfg.ground_z_m && (p[0] - x).powi(2) + (p[1] - y).powi(2) <= r2)
        .collect()
}

/// Builds a sub-map around the pose (x, y, heading) from world-frame scans.
///
/// Steps: keep points within `radius_m` (plan-view distance) and above `ground_z_m`; average
/// the points of each voxel (voxels in sorted key order, points in input order); choose
/// `points` voxels at random without replacement, or if there are fewer, all of them followed
/// by repeats in a random order; rotate into the vehicle frame (x forward, y left, z up,
/// origin on the ground under the pose); subtract the centroid of x, y, z and divide them by
/// `radius_m`. Intensity passes through. An area with no points at all gives `points` zero
/// records.
pub fn build<'a, R: Rng>(
    scans: impl IntoIterator<Item = &'a [[f32; 4]]>,
    x: f32,
    y: f32,
    heading: f32,
    cfg: &SubmapConfig,
    rng: &mut R,
) -> Vec<[f32; 4]> {
    let r2 = cfg.radius_m * cfg.radius_m;
    let inv_voxel = 1.0 / cfg.voxel_m;
    let mut kept: Vec<[f32; 4]> = Vec::new();
    for scan in scans {
        kept.extend(
            scan.iter().filter(|p| {
                p[2] >= cfg.ground_z_m && (p[0] - x).powi(2) + (p[1] - y).powi(2) <= r2
            }),
        );
    }
    // Voxel keys packed into 21 bits per axis; sorting (key, input index) keeps the points of
    // a voxel in input order, so the sums are reproducible.
    let pack = |v: f32| ((v * inv_voxel).floor() as i64 + (1 << 20)).clamp(0, (1 << 21) - 1) as u64;
    let mut keyed: Vec<(u64, u32)> = kept
        .iter()
        .enumerate()
        .map(|(i, p)| (pack(p[0]) << 42 | pack(p[1]) << 21 | pack(p[2]), i as u32))
        .collect();
    keyed.sort_unstable();
    let mut voxels: Vec<[f32; 4]> = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let mut j = i;
        let mut sum = [0.0f32; 4];
        while j < keyed.len() && keyed[j].0 == keyed[i].0 {
            let p = kept[keyed[j].1 as usize];
            for k in 0..4 {
                sum[k] += p[k];
            }
            j += 1;
        }
        let n = (j - i) as f32;
        voxels.push(sum.map(|s| s / n));
        i = j;
    }
    if voxels.is_empty() {
        return vec![[0.0; 4]; cfg.points];
    }
    let chosen: Vec<[f32; 4]> = if voxels.len() >= cfg.points {
        let mut idx = rand::seq::index::sample(rng, voxels.len(), cfg.points).into_vec();
        idx.sort_unstable();
        idx.into_iter().map(|i| voxels[i]).collect()
    } else {
        let mut extra: Vec<usize> = (0..voxels.len()).collect();
        extra.shuffle(rng);
        let mut out = voxels.clone();
        out.extend((0..cfg.points - voxels.len()).map(|k| voxels[extra[k % extra.len()]]));
        out
    };
    let (s, c) = heading.sin_cos();
    let local: Vec<[f32; 4]> = chosen
        .iter()
        .map(|p| {
            let (dx, dy) = (p[0] - x, p[1] - y);
            [dx * c + dy * s, -dx * s + dy * c, p[2], p[3]]
        })
        .collect();
    let n = local.len() as f64;
    let mut mean = [0.0f64; 3];
    for p in &local {
        for k in 0..3 {
            mean[k] += p[k] as f64;
        }
    }
    let mean = mean.map(|m| (m / n) as f32);
    let inv_r = 1.0 / cfg.radius_m;
    local
        .into_iter()
        .map(|p| {
            [
                (p[0] - mean[0]) * inv_r,
                (p[1] - mean[1]) * inv_r,
                (p[2] - mean[2]) * inv_r,
                p[3],
            ]
        })
        .collect()
}

/// KITTI-style bytes: little-endian float32 records (x, y, z, intensity).
pub fn to_bin(points: &[[f32; 4]]) -> Vec<u8> {
    points
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn cfg(points: usize) -> SubmapConfig {
        SubmapConfig {
            radius_m: 20.0,
            ground_z_m: 0.25,
            voxel_m: 0.3,
            points,
        }
    }

    #[test]
    fn frame_cut_and_normalisation() {
        // A wall 5 m ahead of a pose heading north, a wall 30 m away, and ground points.
        let mut scan = Vec::new();
        for i in 0..200 {
            let u = i as f32 * 0.1 - 10.0;
            for k in 0..10 {
                scan.push([u, 5.0, 0.3 + k as f32 * 0.3, 0.5]);
                scan.push([u, 35.0, 0.3 + k as f32 * 0.3, 0.5]);
                scan.push([u, k as f32, 0.05, 0.1]);
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts = build(
            [scan.as_slice()],
            0.0,
            0.0,
            std::f32::consts::FRAC_PI_2,
            &cfg(256),
            &mut rng,
        );
        assert_eq!(pts.len(), 256);
        // All points are on the near wall: forward (x) constant, so x is 0 after centring.
        assert!(pts.iter().all(|p| p[0].abs() < 1e-4 && p[3] == 0.5));
        // The wall spans 20 m of the vehicle's y (left) axis: 20 / 20 = 1 after scaling.
        let (lo, hi) = pts
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p[1]), b.max(p[1])));
        assert!(hi - lo > 0.9 && hi - lo <= 1.0, "{lo} {hi}");
        assert_eq!(to_bin(&pts).len(), 256 * 16);
    }

    #[test]
    fn too_few_points_are_repeated() {
        let scan = vec![[1.0, 0.0, 1.0, 0.2], [2.0, 0.0, 1.0, 0.3]];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pts = build([scan.as_slice()], 0.0, 0.0, 0.0, &cfg(7), &mut rng);
        assert_eq!(pts.len(), 7);
        // Centred, and every record is one of the two points (1 m apart = 0.05 after scaling).
        assert!(pts.iter().map(|p| p[0]).sum::<f32>().abs() < 1e-5);
        let lo = pts.iter().map(|p| p[0]).fold(f32::MAX, f32::min);
        assert!(pts
            .iter()
            .all(|p| p[0] == lo || (p[0] - lo - 0.05).abs() < 1e-6));
        assert!(pts.iter().any(|p| p[0] != lo));
        let empty = build(std::iter::empty(), 0.0, 0.0, 0.0, &cfg(5), &mut rng);
        assert_eq!(empty, vec![[0.0; 4]; 5]);
    }
}
