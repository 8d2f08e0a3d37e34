//! Fused point clouds: back-projects the cameras' depth images into the robot base frame, crops to
//! a workspace box, and down-samples to a fixed N with farthest point sampling (FPS).
//!
//! Semantics of the FPS match docs/DESIGN.md §3 (and `fpvnet::ops::fps`): start at index 0, each next
//! point is the one farthest (squared Euclidean) from the chosen set, ties go to the lowest index.
//! Index order of the fused cloud is camera order, then row-major pixel order.
//!
//! FPS runs over candidates: with `PointCloudConfig::presample = k > 0` (the default, 3) a voxel
//! pre-filter first keeps the lowest-index point of each occupied cube, the cube side chosen so
//! that about `k * num_points` candidates remain ([`voxel_presample`]); FPS then runs exactly, on
//! the candidates in their fused order. Point 0 always survives the filter, so the FPS still starts
//! at fused point 0, and every stored point is a real back-projected pixel. The filter costs the
//! cloud at most one cube diagonal of coverage; it makes the FPS of a 128 px, 3-camera kitchen
//! step (~38k cropped points) about 3x cheaper. `presample = 0` gives FPS over every point.

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use super::camera::{CameraConfig, CameraError, CameraImage, Cameras, Pose};
use super::spec::POINT_DIM;

/// An axis-aligned box in the robot base frame (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Lower corner.
    pub min: [f32; 3],
    /// Upper corner.
    pub max: [f32; 3],
}

impl Aabb {
    /// Whether `p` lies inside (bounds included).
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] && p[k] <= self.max[k])
    }
}

impl std::str::FromStr for Aabb {
    type Err = String;

    /// Parses `xmin,ymin,zmin,xmax,ymax,zmax`.
    fn from_str(s: &str) -> Result<Self, String> {
        let v: Vec<f32> = s
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("crop box `{s}`: expected six numbers xmin,ymin,zmin,xmax,ymax,zmax: {e}"))?;
        if v.len() != 6 {
            return Err(format!("crop box `{s}`: expected six numbers xmin,ymin,zmin,xmax,ymax,zmax, found {}", v.len()));
        }
        let b = Aabb { min: [v[0], v[1], v[2]], max: [v[3], v[4], v[5]] };
        if (0..3).any(|k| b.min[k] > b.max[k]) {
            return Err(format!("crop box `{s}`: a minimum is above its maximum"));
        }
        Ok(b)
    }
}

/// The kitchen's workspace in the robot base frame (base at world `spec::ROBOT_BASE_POS`, unrotated):
/// the counter run (world x ±0.85), fixtures below and wall cabinets above it, the arm; it drops
/// the floor (world z < 0.05) and the back wall (world y >= 0.63), which carry no task information.
pub const KITCHEN_WORKSPACE: Aabb = Aabb { min: [-0.9, -0.7, -0.75], max: [0.9, 0.88, 1.3] };

/// The counter front in the robot base frame (`fpv collect --crop counter`): the drawers and cabinet
/// fronts (world x ±0.9, z 0.45-1.25), the front 23 cm of the counter top and the 30 cm an open
/// drawer travels towards the robot (world y -0.65 to 0.25), and the hand's home pose above it. It
/// drops what stands behind the counter front: most of the sink basin and the stove, the
/// microwave but for its door's handle bar, the coffee machine, the wall cabinets and the back
/// wall, which tell the fixture order apart but not where a drawer is. `make demo`'s recipe on
/// the Drawer group: 79.25% of 800 eval episodes against 74.1% with the kitchen crop, four
/// training seeds each (EXPERIMENTS.md, session 27).
pub const COUNTER_FRONT: Aabb = Aabb { min: [-0.9, -0.45, -0.35], max: [0.9, 0.45, 0.45] };

/// How to build the stored point cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloudConfig {
    /// Points kept per step (after FPS, padded by repetition when fewer are valid).
    pub num_points: usize,
    /// Optional workspace crop in the base frame.
    pub crop: Option<Aabb>,
    /// Body whose frame the cloud is expressed in.
    pub base_body: String,
    /// Voxel pre-filter before FPS: keep about `presample * num_points` candidates (0: FPS over
    /// every cropped point; see the module doc).
    pub presample: usize,
    /// Black out every image pixel the cloud drops (nothing hit, or outside `crop`), so the
    /// images show only what the cloud holds: with the counter-front crop the agent views no
    /// longer show the fixtures behind the counter ([`back_project_masking`]). Off by default.
    pub mask_images: bool,
    /// Of the `num_points`, this many are sampled among the cropped points within
    /// [`HAND_RADIUS`] of the hand (site `robot0_eef`) and stored after the others, so the
    /// geometry a grasp depends on is dense; the first `num_points - hand_points` cover the whole
    /// crop as before ([`sample_cloud`]). 0 (the default): every point covers the crop.
    pub hand_points: usize,
}

/// The radius around the hand that [`PointCloudConfig::hand_points`] samples in, metres: the
/// fingers and what is within a hand's reach of them (a drawer handle bar is 18 mm thick).
pub const HAND_RADIUS: f32 = 0.12;

/// The site whose position [`PointCloudConfig::hand_points`] samples around.
pub const HAND_SITE: &str = "robot0_eef";

/// The default [`PointCloudConfig::presample`]: FPS over about 3x as many candidates as it keeps.
pub const PRESAMPLE: usize = 3;

impl Default for PointCloudConfig {
    fn default() -> Self {
        PointCloudConfig { num_points: 4096, crop: None, base_body: "robot0_base".into(), presample: PRESAMPLE, mask_images: false, hand_points: 0 }
    }
}

/// A point: xyz, then rgb in [0, 1].
pub type Point = [f32; POINT_DIM];

/// Back-projects one view into the frame `frame_from_world` maps to, appending valid points.
///
/// Pixels at or beyond the far plane (nothing hit), non-finite or non-positive depths are dropped,
/// as are points outside `crop`.
pub fn back_project(view: &CameraImage, frame_from_world: &Pose, crop: Option<&Aabb>, out: &mut Vec<Point>) {
    for_each_pixel(view, frame_from_world, crop, |i, p| {
        if let Some(p) = p {
            out.push(colour_point(p, &view.rgb, i));
        }
    });
}

/// [`back_project`], and in the same pass blacks out (rgb 0) every pixel of `view` that it drops
/// (nothing hit, or a point outside `crop`), so the image shows what the cloud holds
/// (`PointCloudConfig::mask_images`). The points are those of [`back_project`]: a kept pixel keeps
/// its colour.
pub fn back_project_masking(view: &mut CameraImage, frame_from_world: &Pose, crop: Option<&Aabb>, out: &mut Vec<Point>) {
    // The colours move out while the loop reads the depth and the camera, and come back masked.
    let mut rgb = std::mem::take(&mut view.rgb);
    for_each_pixel(view, frame_from_world, crop, |i, p| match p {
        Some(p) => out.push(colour_point(p, &rgb, i)),
        None => rgb[i * 3..i * 3 + 3].fill(0),
    });
    view.rgb = rgb;
}

/// The point `p` with the colour of pixel `i` of `rgb`, in [0, 1].
fn colour_point(p: [f32; 3], rgb: &[u8], i: usize) -> Point {
    let c = &rgb[i * 3..i * 3 + 3];
    [p[0], p[1], p[2], c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0]
}

/// Calls `f(pixel index, point)` for every pixel of `view` in row-major order: the point in the
/// frame when the depth hit something (finite, positive, before the far plane) inside `crop`,
/// `None` when the cloud drops the pixel.
fn for_each_pixel(view: &CameraImage, frame_from_world: &Pose, crop: Option<&Aabb>, mut f: impl FnMut(usize, Option<[f32; 3]>)) {
    let (w, h) = (view.width, view.height);
    let k = view.intrinsics;
    // One transform per view: camera -> world -> frame.
    let t = frame_from_world.compose(&view.extrinsics);
    let r: [f32; 9] = t.rot.map(|x| x as f32);
    let p0: [f32; 3] = t.pos.map(|x| x as f32);
    // 1e-4 relative margin: the renderer's linearisation returns exactly `far` for an empty pixel,
    // but float noise can put it a hair below.
    let far = view.far * (1.0 - 1e-4);
    let (ifx, ify) = (1.0 / k.fx, 1.0 / k.fy);
    for v in 0..h {
        // MuJoCo cameras look along -z with +y up; image rows grow downwards.
        let yn = -((v as f32 + 0.5) - k.cy) * ify;
        for u in 0..w {
            let i = v * w + u;
            let d = view.depth[i];
            if !(d > 0.0 && d < far) {
                f(i, None);
                continue;
            }
            let xn = ((u as f32 + 0.5) - k.cx) * ifx;
            let c = [xn * d, yn * d, -d];
            let p = [
                r[0] * c[0] + r[1] * c[1] + r[2] * c[2] + p0[0],
                r[3] * c[0] + r[4] * c[1] + r[5] * c[2] + p0[1],
                r[6] * c[0] + r[7] * c[1] + r[8] * c[2] + p0[2],
            ];
            f(i, crop.is_none_or(|b| b.contains(p)).then_some(p));
        }
    }
}

/// Fuses all views into one cloud in the base frame (`base` is the base body's world pose).
pub fn fuse(views: &[CameraImage], base: &Pose, crop: Option<&Aabb>) -> Vec<Point> {
    let inv = base.inverse();
    let mut out = Vec::with_capacity(views.iter().map(|v| v.width * v.height).sum());
    for v in views {
        back_project(v, &inv, crop, &mut out);
    }
    out
}

/// Reference FPS, O(n * M): the definition the fast one is tested against.
pub fn farthest_point_sampling_naive(xyz: &[[f32; 3]], n: usize) -> Vec<usize> {
    let m = xyz.len();
    let n = n.min(m);
    let mut dist = vec![f32::INFINITY; m];
    let mut out = Vec::with_capacity(n);
    let mut cur = 0usize;
    for _ in 0..n {
        out.push(cur);
        let p = xyz[cur];
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (i, q) in xyz.iter().enumerate() {
            let (dx, dy, dz) = (q[0] - p[0], q[1] - p[1], q[2] - p[2]);
            let d = dx * dx + dy * dy + dz * dz;
            if d < dist[i] {
                dist[i] = d;
            }
            if dist[i] > best.0 {
                best = (dist[i], i);
            }
        }
        cur = best.1;
    }
    out
}

/// Farthest point sampling of `min(n, M)` indices: the compute core's CPU FPS
/// (`backend::cpu::fps::fps_one`, Morton-ordered blocks with exact box bounds; 1.3-2x faster
/// than the grid FPS this module had, and the same picks). It equals the naive definition
/// whenever a point at a positive distance is left; once only duplicates of chosen points
/// remain, it picks the remaining duplicates (lowest index first) instead of choosing a point
/// again, so `n = M` is always a permutation.
pub fn farthest_point_sampling(xyz: &[[f32; 3]], n: usize) -> Vec<usize> {
    let n = n.min(xyz.len());
    if n == 0 {
        return Vec::new();
    }
    if !xyz.iter().all(|p| p.iter().all(|v| v.is_finite())) {
        // The blocks need finite coordinates; the definition does not.
        return farthest_point_sampling_naive(xyz, n);
    }
    let flat: Vec<f32> = xyz.iter().flatten().copied().collect();
    let mut out = vec![0u32; n];
    crate::backend::cpu::fps::fps_one(&flat, xyz.len(), 3, 0, &mut out);
    out.into_iter().map(|i| i as usize).collect()
}

/// Voxel pre-filter: indices (increasing) of the lowest-index point of each occupied cube of side
/// `cell` metres, the grid anchored at the cloud's lower corner. Non-finite points are dropped.
pub fn voxel_filter(xyz: &[[f32; 3]], cell: f32) -> Vec<u32> {
    VoxelCloud::new(xyz).filter(cell)
}

/// The finite points of a cloud as offsets from its lower corner, with their indices: what every
/// [`voxel_filter`] pass of [`voxel_presample`] reads, computed once instead of once per pass.
struct VoxelCloud {
    /// The cloud's box: `hi - lo` per axis (lower corner at the origin of `pts`).
    extent: [f32; 3],
    /// (index, point - lower corner) of each finite point, in index order.
    pts: Vec<(u32, [f32; 3])>,
}

impl VoxelCloud {
    fn new(xyz: &[[f32; 3]]) -> VoxelCloud {
        let mut pts: Vec<(u32, [f32; 3])> =
            xyz.iter().enumerate().filter(|(_, p)| p.iter().all(|v| v.is_finite())).map(|(i, &p)| (i as u32, p)).collect();
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for (_, p) in &pts {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        for (_, p) in &mut pts {
            for k in 0..3 {
                p[k] -= lo[k];
            }
        }
        VoxelCloud { extent: std::array::from_fn(|k| hi[k] - lo[k]), pts }
    }

    /// [`voxel_filter`] at side `cell`.
    fn filter(&self, cell: f32) -> Vec<u32> {
        if self.pts.is_empty() {
            return Vec::new();
        }
        // A dense occupancy bitmap over the cloud's box: one bit a cell, at most 2^27 cells
        // (16 MiB); a coarser cell where the box would need more.
        let need = |c: f32| -> [usize; 3] { std::array::from_fn(|k| (self.extent[k] / c) as usize + 1) };
        let mut cell = cell.max(1e-6);
        while need(cell).iter().map(|&g| g as f64).product::<f64>() > (1u64 << 27) as f64 {
            cell *= 1.25;
        }
        let g = need(cell);
        let inv = 1.0 / cell;
        let mut bits = vec![0u64; (g[0] * g[1] * g[2]).div_ceil(64)];
        let mut out = Vec::new();
        for &(i, d) in &self.pts {
            let ix: [usize; 3] = std::array::from_fn(|k| ((d[k] * inv) as usize).min(g[k] - 1));
            let c = (ix[2] * g[1] + ix[1]) * g[0] + ix[0];
            let (w, b) = (c / 64, 1u64 << (c % 64));
            if bits[w] & b == 0 {
                bits[w] |= b;
                out.push(i);
            }
        }
        out
    }
}

/// The FPS candidates for keeping `n` of `xyz`: every index when `factor` is 0 or the cloud has at
/// most `factor * n * 4 / 3` points, else [`voxel_filter`] at the cube side that leaves about
/// `factor * n` (at least `n`) candidates, increasing, always with index 0 when point 0 is finite.
///
/// The side comes from a few secant steps on count ~ side^-2 (points lie on surfaces), starting
/// at 2 cm; the result is a pure function of the input, so observations stay deterministic.
pub fn voxel_presample(xyz: &[[f32; 3]], n: usize, factor: usize) -> Vec<u32> {
    let m = xyz.len();
    let target = factor.saturating_mul(n);
    let all = || (0..m as u32).collect::<Vec<u32>>();
    if factor == 0 || n == 0 || m <= target + target / 3 {
        return all();
    }
    let cloud = VoxelCloud::new(xyz);
    let mut cell = 0.02f32;
    let mut best: Option<Vec<u32>> = None;
    for _ in 0..6 {
        let kept = cloud.filter(cell);
        let c = kept.len();
        let good = c >= n;
        if good && (c as f64) <= 1.5 * target as f64 && (c as f64) >= target as f64 / 1.5 {
            return kept;
        }
        if good && best.as_ref().map_or(true, |b| c.abs_diff(target) < b.len().abs_diff(target)) {
            best = Some(kept);
        }
        // count ~ side^-2 on surfaces; halve the side at most once per step when nothing is hit.
        let ratio = (c.max(1) as f32 / target as f32).sqrt().clamp(0.5, 4.0);
        cell *= ratio;
    }
    best.unwrap_or_else(all)
}

/// Down-samples to exactly `n` points, flat `[n * 6]`: FPS over every point.
///
/// FPS picks `min(n, M)` points; when fewer than `n` are valid the picks are repeated cyclically
/// (pick 0, 1, ..., M-1, 0, 1, ...) so every step stores the same shape and the duplicates carry
/// no new geometry. With no valid point at all the result is `n` zeros.
pub fn downsample(points: &[Point], n: usize) -> Vec<f32> {
    downsample_presampled(points, n, 0)
}

/// [`downsample`] with FPS over the [`voxel_presample`] candidates (`factor` 0: every point).
pub fn downsample_presampled(points: &[Point], n: usize, factor: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * POINT_DIM);
    let xyz: Vec<[f32; 3]> = points.iter().map(|p| [p[0], p[1], p[2]]).collect();
    let cand = voxel_presample(&xyz, n, factor);
    if cand.is_empty() {
        out.resize(n * POINT_DIM, 0.0);
        return out;
    }
    let idx = if cand.len() == xyz.len() {
        farthest_point_sampling(&xyz, n)
    } else {
        let sub: Vec<[f32; 3]> = cand.iter().map(|&i| xyz[i as usize]).collect();
        farthest_point_sampling(&sub, n).into_iter().map(|j| cand[j] as usize).collect()
    };
    for k in 0..n {
        out.extend_from_slice(&points[idx[k % idx.len()]]);
    }
    out
}

/// The stored cloud from the fused, cropped points: `num_points - hand_points` by
/// [`downsample_presampled`] over all of them, then (with `hand_points > 0` and the hand's base-frame
/// position `hand`) `hand_points` by the same sampling over those within [`HAND_RADIUS`] of the
/// hand. With no point that near (the hand out of every view) the hand part samples the whole
/// cloud instead, so a step never stores made-up points. Flat `[num_points * 6]`.
pub fn sample_cloud(fused: &[Point], config: &PointCloudConfig, hand: Option<[f32; 3]>) -> Vec<f32> {
    let hand = hand.filter(|_| config.hand_points > 0);
    let k = if hand.is_some() { config.hand_points.min(config.num_points) } else { 0 };
    let mut out = downsample_presampled(fused, config.num_points - k, config.presample);
    if let Some(h) = hand {
        let r2 = HAND_RADIUS * HAND_RADIUS;
        let near: Vec<Point> = fused.iter().filter(|p| (0..3).map(|j| (p[j] - h[j]).powi(2)).sum::<f32>() <= r2).copied().collect();
        let src = if near.is_empty() { fused } else { &near[..] };
        out.extend(downsample_presampled(src, k, config.presample));
    }
    out
}

/// Cameras plus point-cloud settings: one call per control step gives every stored observation
/// that comes from rendering.
#[derive(Debug)]
pub struct Observer {
    /// The renderer and camera set-up.
    pub cameras: Cameras,
    /// Point cloud settings.
    pub config: PointCloudConfig,
    base_id: usize,
    /// The [`HAND_SITE`] when `config.hand_points > 0`.
    hand_site: Option<usize>,
}

/// What [`Observer::observe`] returns for one step.
#[derive(Debug, Clone)]
pub struct Observation {
    /// One view per camera, in configuration order.
    pub views: Vec<CameraImage>,
    /// `[N * 6]` cloud in the base frame.
    pub point_cloud: Vec<f32>,
}

impl Observer {
    /// Opens the renderer for `model`; fails when a camera or the base body is missing.
    pub fn new(model: &MjModel, cameras: &CameraConfig, config: &PointCloudConfig) -> Result<Self, CameraError> {
        let base_id = model.name_to_id(MjtObjBase::mjOBJ_BODY, &config.base_body).ok_or_else(|| {
            CameraError::Render(format!("the model has no body `{}` to express the point cloud in", config.base_body))
        })?;
        if config.num_points == 0 {
            return Err(CameraError::Render("point cloud size must be > 0".into()));
        }
        if config.hand_points >= config.num_points {
            return Err(CameraError::Render(format!(
                "hand points must be fewer than the cloud's {} points (the rest cover the crop), found {}",
                config.num_points, config.hand_points
            )));
        }
        let hand_site = match config.hand_points {
            0 => None,
            _ => Some(model.name_to_id(MjtObjBase::mjOBJ_SITE, HAND_SITE).ok_or_else(|| {
                CameraError::Render(format!("the model has no site `{HAND_SITE}` to sample hand points around"))
            })?),
        };
        Ok(Observer { cameras: Cameras::new(model, cameras)?, config: config.clone(), base_id, hand_site })
    }

    /// Renders all cameras and builds the point cloud at the current state of `data`.
    pub fn observe<M: ModelType>(&mut self, data: &mut MjData<M>) -> Result<Observation, CameraError> {
        let mut views = self.cameras.render(data)?;
        let base = Pose { pos: data.xpos()[self.base_id], rot: data.xmat()[self.base_id] };
        let c = &self.config;
        let inv = base.inverse();
        let hand = self.hand_site.map(|s| inv.apply(data.site_xpos()[s]).map(|x| x as f32));
        // As `fuse`, with the masked pass (one per view builds the cloud and masks the image).
        let mut fused = Vec::with_capacity(views.iter().map(|v| v.width * v.height).sum());
        for v in &mut views {
            if c.mask_images {
                back_project_masking(v, &inv, c.crop.as_ref(), &mut fused);
            } else {
                back_project(v, &inv, c.crop.as_ref(), &mut fused);
            }
        }
        Ok(Observation { views, point_cloud: sample_cloud(&fused, c, hand) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::camera::{body_pose, Intrinsics};

    fn view(depth: Vec<f32>, w: usize, h: usize, fovy: f64, pose: Pose) -> CameraImage {
        CameraImage {
            name: "cam".into(),
            width: w,
            height: h,
            rgb: vec![255; w * h * 3],
            depth,
            intrinsics: Intrinsics::from_fovy(fovy, w, h),
            extrinsics: pose,
            near: 0.01,
            far: 10.0,
        }
    }

    #[test]
    fn plane_back_projects_onto_plane() {
        // Camera at (0, 0, 2) looking down (-z world) with identity rotation: camera -z = world -z.
        let (w, h) = (16, 12);
        let pose = Pose { pos: [0.0, 0.0, 2.0], rot: Pose::IDENTITY.rot };
        let mut depth = vec![1.5f32; w * h];
        depth[5] = 10.0; // far plane: must be dropped
        let v = view(depth, w, h, 90.0, pose);
        let mut pts = Vec::new();
        back_project(&v, &Pose::IDENTITY, None, &mut pts);
        assert_eq!(pts.len(), w * h - 1);
        for p in &pts {
            assert!((p[2] - 0.5).abs() < 1e-6, "z {}", p[2]);
            assert_eq!(&p[3..], &[1.0, 1.0, 1.0]);
        }
        // fovy 90 at depth 1.5: the image spans y in [-1.5, 1.5]; pixel row 0 (top) is +y.
        let f = (h as f32 / 2.0) / 1.0;
        let first = pts[0]; // pixel (0, 0)
        assert!((first[0] - (0.5 - w as f32 / 2.0) / f * 1.5).abs() < 1e-5);
        assert!((first[1] - (h as f32 / 2.0 - 0.5) / f * 1.5).abs() < 1e-5);
        // Crop keeps only x > 0.
        let crop = Aabb { min: [0.0, -9.0, -9.0], max: [9.0, 9.0, 9.0] };
        let mut c = Vec::new();
        back_project(&v, &Pose::IDENTITY, Some(&crop), &mut c);
        assert!(!c.is_empty() && c.len() < pts.len() && c.iter().all(|p| p[0] >= 0.0));
    }

    #[test]
    fn world_camera_world_round_trip() {
        // A tilted camera; project known world points into it, then back.
        let (a, b) = (0.4f64, -0.7f64);
        let rz = [a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0];
        let rx = [1.0, 0.0, 0.0, 0.0, b.cos(), -b.sin(), 0.0, b.sin(), b.cos()];
        let pose = Pose { pos: [0.3, -0.2, 1.4], rot: [0.0; 9] };
        let pose = Pose { rot: Pose { pos: [0.0; 3], rot: rz }.compose(&Pose { pos: [0.0; 3], rot: rx }).rot, ..pose };
        let (w, h) = (40, 30);
        let k = Intrinsics::from_fovy(60.0, w, h);
        let inv = pose.inverse();
        let mut depth = vec![10.0f32; w * h];
        let mut expect = Vec::new();
        let mut seed = crate::testutil::Rng::from_state(7);
        for _ in 0..50 {
            let (u, v) = ((seed.unit() * w as f32) as usize, (seed.unit() * h as f32) as usize);
            let d = 0.5 + 2.0 * seed.unit();
            if depth[v * w + u] < 10.0 {
                continue;
            }
            depth[v * w + u] = d;
            // The world point that pixel centre sees at depth d, via the camera model directly.
            let c = [((u as f32 + 0.5 - k.cx) / k.fx * d) as f64, (-(v as f32 + 0.5 - k.cy) / k.fy * d) as f64, -d as f64];
            let wp = pose.apply(c);
            // world -> camera must give back (c): a check of the inverse and the convention.
            let back = inv.apply(wp);
            assert!((0..3).all(|j| (back[j] - c[j]).abs() < 1e-9));
            expect.push((v * w + u, wp));
        }
        expect.sort_by_key(|e| e.0);
        let mut pts = Vec::new();
        back_project(&view(depth, w, h, 60.0, pose), &Pose::IDENTITY, None, &mut pts);
        assert_eq!(pts.len(), expect.len());
        for (p, (_, wp)) in pts.iter().zip(&expect) {
            assert!((0..3).all(|j| (p[j] as f64 - wp[j]).abs() < 1e-5), "{p:?} vs {wp:?}");
        }
        // Into a base frame: base pose B, points must equal B^-1 * world.
        let base = Pose { pos: [1.0, 2.0, 0.0], rot: rz };
        let fused = fuse(&[view(vec![1.0; 4], 2, 2, 60.0, pose)], &base, None);
        let mut raw = Vec::new();
        back_project(&view(vec![1.0; 4], 2, 2, 60.0, pose), &Pose::IDENTITY, None, &mut raw);
        for (f, r) in fused.iter().zip(&raw) {
            let e = base.inverse().apply([r[0] as f64, r[1] as f64, r[2] as f64]);
            assert!((0..3).all(|j| (f[j] as f64 - e[j]).abs() < 1e-5));
        }
    }

    #[test]
    fn back_project_masking_blacks_out_exactly_the_pixels_the_cloud_drops() {
        // Camera at z = 2 looking down; depth 1.5 (world z 0.5, inside the crop), 0.5 (z 1.5,
        // outside), 10 (the far plane: nothing hit), NaN and 0 (invalid).
        let (w, h) = (8, 6);
        let pose = Pose { pos: [0.0, 0.0, 2.0], rot: Pose::IDENTITY.rot };
        let depth: Vec<f32> = (0..w * h).map(|i| [1.5, 0.5, 10.0, 1.5, f32::NAN, 0.0][i % 6]).collect();
        let crop = Aabb { min: [-9.0, -9.0, 0.0], max: [9.0, 9.0, 1.0] };
        let mut v = view(depth.clone(), w, h, 90.0, pose);
        v.rgb = (0..w * h * 3).map(|i| 1 + (i % 250) as u8).collect();
        let before = v.rgb.clone();
        let mut pts = Vec::new();
        back_project(&v, &Pose::IDENTITY, Some(&crop), &mut pts);
        let mut masked_pts = Vec::new();
        back_project_masking(&mut v, &Pose::IDENTITY, Some(&crop), &mut masked_pts);
        assert_eq!(masked_pts, pts, "the masking pass keeps back_project's points");
        for i in 0..w * h {
            let (now, was) = (&v.rgb[i * 3..i * 3 + 3], &before[i * 3..i * 3 + 3]);
            if depth[i] == 1.5 {
                assert_eq!(now, was, "pixel {i} (inside the crop) changed");
            } else {
                assert_eq!(now, [0, 0, 0], "pixel {i} (depth {}) is not black", depth[i]);
            }
        }
        assert_eq!(pts.len(), v.rgb.chunks_exact(3).filter(|p| p != &[0, 0, 0]).count());
        // Without a crop only the pixels that hit nothing (or have no valid depth) go black.
        let mut u = view(depth.clone(), w, h, 90.0, pose);
        back_project_masking(&mut u, &Pose::IDENTITY, None, &mut Vec::new());
        let black = u.rgb.chunks_exact(3).filter(|p| p == &[0, 0, 0]).count();
        assert_eq!(black, depth.iter().filter(|d| !(**d > 0.0 && **d < 10.0 * (1.0 - 1e-4))).count());
    }

    #[test]
    fn fast_fps_equals_naive() {
        let mut seed = crate::testutil::Rng::from_state(12345);
        for (m, n) in [(1usize, 1usize), (10, 4), (500, 64), (3000, 700), (2000, 2000)] {
            let mut pts: Vec<[f32; 3]> = (0..m).map(|_| [seed.unit(), seed.unit() * 0.3, seed.unit() * 2.0]).collect();
            // Duplicates and a flat slab exercise ties and degenerate cells.
            for i in (0..m).step_by(7) {
                pts[i] = pts[i / 2];
            }
            for p in pts.iter_mut().take(m / 3) {
                p[2] = 0.25;
            }
            let fast = farthest_point_sampling(&pts, n);
            if n < m {
                assert_eq!(fast, farthest_point_sampling_naive(&pts, n), "m={m} n={n}");
            } else {
                // Only duplicates of chosen points left at the end: every point exactly once.
                let mut sorted = fast.clone();
                sorted.sort_unstable();
                assert_eq!(sorted, (0..m).collect::<Vec<_>>(), "m={m} n={n}: not a permutation");
            }
        }
        // Starts at 0; the farthest of a line is its far end.
        let line: Vec<[f32; 3]> = (0..11).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert_eq!(farthest_point_sampling(&line, 3), vec![0, 10, 5]);
    }

    /// End to end on the tiny scene: the cloud is in the base frame and the cube's red shows up.
    #[test]
    fn observer_on_test_scene() {
        let model = MjModel::from_xml_string(crate::sim::camera::TEST_SCENE).unwrap();
        let mut data = MjData::new(&model);
        data.forward();
        let cfg = PointCloudConfig { num_points: 512, ..Default::default() };
        let mut obs = Observer::new(&model, &CameraConfig::square(64), &cfg).unwrap();
        let o = obs.observe(&mut data).unwrap();
        assert_eq!(o.views.len(), 3);
        assert_eq!(o.point_cloud.len(), 512 * 6);
        // The base sits at z = 0.4 in the world, so the floor (world z = 0) is at base z = -0.4.
        let zs: Vec<f32> = o.point_cloud.chunks(6).map(|p| p[2]).collect();
        let zmin = zs.iter().cloned().fold(f32::INFINITY, f32::min);
        assert!((zmin + 0.4).abs() < 0.01, "lowest point at base z {zmin}");
        let red = o.point_cloud.chunks(6).filter(|p| p[3] > 0.5 && p[4] < 0.2 && p[5] < 0.2).count();
        assert!(red > 0, "no red cube point among {} points", zs.len());
        // Masked to a crop that drops the floor: the same views, black where the cloud drops a
        // pixel, and the same cloud.
        let crop = Aabb { min: [-9.0, -9.0, -0.39], max: [9.0, 9.0, 9.0] };
        let plain = Observer::new(&model, &CameraConfig::square(64), &PointCloudConfig { crop: Some(crop), ..cfg.clone() }).unwrap().observe(&mut data).unwrap();
        let masked = Observer::new(&model, &CameraConfig::square(64), &PointCloudConfig { crop: Some(crop), mask_images: true, ..cfg.clone() })
            .unwrap()
            .observe(&mut data)
            .unwrap();
        assert_eq!(plain.point_cloud, masked.point_cloud);
        let (mut changed, mut kept) = (0, 0);
        for (a, b) in plain.views.iter().zip(&masked.views) {
            for (pa, pb) in a.rgb.chunks_exact(3).zip(b.rgb.chunks_exact(3)) {
                if pa != pb {
                    assert_eq!(pb, [0, 0, 0]);
                    changed += 1;
                } else if pb != [0, 0, 0] {
                    kept += 1;
                }
            }
        }
        assert!(changed > 0 && kept > 0, "{changed} pixels masked, {kept} kept");
        let bad = PointCloudConfig { base_body: "nobody".into(), ..Default::default() };
        assert!(Observer::new(&model, &CameraConfig::square(32), &bad).unwrap_err().to_string().contains("nobody"));
    }

    /// `hand_points`: the cloud's tail is sampled within `HAND_RADIUS` of the hand, its head is
    /// the crop's own sampling at the smaller count, and a hand with nothing near falls back to
    /// the whole cloud.
    #[test]
    fn hand_points_sample_around_the_hand() {
        let model = MjModel::from_xml_string(crate::sim::camera::TEST_SCENE).unwrap();
        let mut data = MjData::new(&model);
        data.forward();
        let cfg = PointCloudConfig { num_points: 512, hand_points: 128, ..Default::default() };
        let o = Observer::new(&model, &CameraConfig::square(64), &cfg).unwrap().observe(&mut data).unwrap();
        assert_eq!(o.point_cloud.len(), 512 * 6);
        // The hand body sits at (0.3, 0, 0.4) in the base frame (its site at the body origin).
        let hand = [0.3f32, 0.0, 0.4];
        let d = |p: &[f32]| (0..3).map(|j| (p[j] - hand[j]).powi(2)).sum::<f32>().sqrt();
        let tail: Vec<f32> = o.point_cloud[384 * 6..].chunks(6).map(d).collect();
        assert!(tail.iter().all(|&x| x <= HAND_RADIUS + 1e-5), "a hand point {:?} m from the hand", tail.iter().cloned().fold(0.0, f32::max));
        // The hand box is 6 cm wide: its own surface, not one repeated point.
        let distinct = o.point_cloud[384 * 6..].chunks(6).map(|p| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()]).collect::<std::collections::HashSet<_>>();
        assert!(distinct.len() > 32, "{} distinct hand points", distinct.len());
        let head: Vec<f32> = o.point_cloud[..384 * 6].chunks(6).map(d).collect();
        assert!(head.iter().filter(|&&x| x > HAND_RADIUS).count() > 300, "the crop part should cover the scene");
        let base = body_pose(&data, "robot0_base").unwrap();
        let fused = fuse(&o.views, &base, None);
        assert_eq!(&o.point_cloud[..384 * 6], &downsample_presampled(&fused, 384, PRESAMPLE)[..]);
        // No point near a far-away hand: the tail samples the whole cloud.
        let far = sample_cloud(&fused, &cfg, Some([50.0, 0.0, 0.0]));
        assert_eq!(&far[384 * 6..], &downsample_presampled(&fused, 128, PRESAMPLE)[..]);
        // Without a hand position the option is off.
        assert_eq!(sample_cloud(&fused, &cfg, None), downsample_presampled(&fused, 512, PRESAMPLE));
        let bad = PointCloudConfig { num_points: 64, hand_points: 64, ..Default::default() };
        let e = Observer::new(&model, &CameraConfig::square(32), &bad).unwrap_err().to_string();
        assert!(e.contains("fewer than the cloud's 64 points") && e.contains("found 64"), "{e}");
    }

    #[test]
    fn downsample_pads_by_repeating() {
        let pts: Vec<Point> = (0..3).map(|i| [i as f32, 0.0, 0.0, 0.1, 0.2, 0.3]).collect();
        let d = downsample(&pts, 7);
        assert_eq!(d.len(), 7 * 6);
        let xs: Vec<f32> = d.chunks(6).map(|p| p[0]).collect();
        assert_eq!(xs, vec![0.0, 2.0, 1.0, 0.0, 2.0, 1.0, 0.0]);
        assert_eq!(downsample(&[], 4), vec![0.0; 24]);
        assert!("1,2,3,4,5".parse::<Aabb>().is_err());
        assert!("0,0,0,1,1,1".parse::<Aabb>().unwrap().contains([0.5, 1.0, 0.0]));
    }
}
