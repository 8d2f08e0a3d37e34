//! The voxel pre-filter before the observation FPS (src/sim/pointcloud.rs): which points it keeps,
//! that FPS over its candidates still starts at fused point 0, stays deterministic, stores only
//! real points, and covers a dense cloud about as well as FPS over every point.
#![cfg(feature = "sim")]

use fpvnet::sim::pointcloud::{downsample, downsample_presampled, voxel_filter, voxel_presample, Point};


#[test]
fn voxel_filter_keeps_the_first_point_of_each_cube() {
    // Cubes of 1 m from the lower corner (0.1, 0.1, 0): points 0 and 2 share one, 1 and 3 another.
    let pts = [[0.1, 0.1, 0.1], [1.5, 0.2, 0.2], [0.9, 0.9, 0.9], [1.3, 0.1, 0.0], [f32::NAN, 0.0, 0.0], [2.5, 2.5, 2.5]];
    assert_eq!(voxel_filter(&pts, 1.0), vec![0, 1, 5]);
    assert_eq!(voxel_filter(&pts, 0.01), vec![0, 1, 2, 3, 5]);
    assert!(voxel_filter(&[], 0.1).is_empty());
}

/// Max over `all` of the distance to the nearest of `picked`: how well a sample covers a cloud.
fn covering_radius(all: &[[f32; 3]], picked: &[[f32; 3]]) -> f32 {
    all.iter()
        .map(|p| picked.iter().map(|q| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>()).fold(f32::INFINITY, f32::min))
        .fold(0.0, f32::max)
        .sqrt()
}

#[test]
fn presampled_fps_starts_at_zero_and_covers_like_exact_fps() {
    // A dense "kitchen": a 1.2 x 0.8 m counter sampled at 4 mm plus a 0.3 m box face, 72k points.
    let mut rng = fpvnet::testutil::Rng::from_state(99);
    let mut pts: Vec<Point> = Vec::new();
    for i in 0..300 {
        for j in 0..200 {
            pts.push([i as f32 * 0.004, j as f32 * 0.004, 0.01 * rng.unit(), 0.5, 0.5, 0.5]);
        }
    }
    for i in 0..110 {
        for j in 0..110 {
            pts.push([0.4, 0.2 + i as f32 * 0.0027, j as f32 * 0.0027, 1.0, 0.0, 0.0]);
        }
    }
    let xyz: Vec<[f32; 3]> = pts.iter().map(|p| [p[0], p[1], p[2]]).collect();
    let n = 512;
    let cand = voxel_presample(&xyz, n, 3);
    assert_eq!(cand[0], 0);
    assert!(cand.windows(2).all(|w| w[0] < w[1]), "candidates in fused order");
    assert!(cand.len() >= n && cand.len() <= 3 * n * 2, "{} candidates for n = {n}", cand.len());
    assert_eq!(voxel_presample(&xyz, n, 3), cand, "deterministic");
    let exact = downsample(&pts, n);
    let pre = downsample_presampled(&pts, n, 3);
    assert_eq!((exact.len(), pre.len()), (n * 6, n * 6));
    assert_eq!(&pre[..6], &pts[0][..], "FPS starts at fused point 0");
    let as_xyz = |v: &[f32]| v.chunks(6).map(|p| [p[0], p[1], p[2]]).collect::<Vec<_>>();
    let (r_exact, r_pre) = (covering_radius(&xyz, &as_xyz(&exact)), covering_radius(&xyz, &as_xyz(&pre)));
    assert!(r_pre <= 1.5 * r_exact, "covering radius {r_pre} with the pre-filter vs {r_exact} exact");
    // Every stored point is one of the input points (no averaging).
    assert!(pre.chunks(6).all(|p| pts.iter().any(|q| q[..] == p[..])));
    // Factor 0, or a cloud already small, is plain FPS.
    assert_eq!(downsample_presampled(&pts, n, 0), exact);
    assert_eq!(voxel_presample(&xyz[..1000], n, 3).len(), 1000);
    assert_eq!(downsample_presampled(&[], 4, 3), vec![0.0; 24]);
}
