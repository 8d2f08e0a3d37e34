//! `fpv render`: pictures of one kitchen scene as the policy sees it: each camera's RGB, its depth
//! as a grey image, and the fused point cloud drawn from above and from the side.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use image::{GrayImage, Rgb, RgbImage};

use fpvnet::sim::camera::{CameraConfig, CameraImage};
use fpvnet::sim::pointcloud::{Observer, PointCloudConfig};

use crate::collect::{parse_crop, Crop};

/// Arguments of `fpv render`.
#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Task name (see `fpv tasks`).
    #[arg(long)]
    pub task: String,
    /// Scene seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scene split: train or eval.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Image width and height.
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    /// Points in the point cloud picture.
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Workspace crop in the robot base frame: `kitchen`, `counter` (see `fpv collect --crop`),
    /// xmin,ymin,zmin,xmax,ymax,zmax (metres), or `none`.
    #[arg(long, default_value = "kitchen", value_parser = parse_crop)]
    pub crop: Crop,
    /// Black out the image pixels outside the crop, as `fpv collect --mask-images` stores them.
    #[arg(long)]
    pub mask_images: bool,
    /// Of the --points, this many sampled near the hand, as `fpv collect --hand-points` stores them.
    #[arg(long, default_value_t = 0)]
    pub hand_points: usize,
    /// Expert steps to run before rendering (0: the initial state).
    #[arg(long, default_value_t = 0)]
    pub steps: usize,
}

/// Runs `fpv render`.
pub fn run(args: &RenderArgs) -> Result<()> {
    let mut env = crate::collect::make_env(&args.task, args.seed, &args.split, 0)?;
    let pc = PointCloudConfig { num_points: args.points, crop: args.crop.0, mask_images: args.mask_images, hand_points: args.hand_points, ..Default::default() };
    let mut observer = Observer::new(env.model(), &CameraConfig::square(args.image_size), &pc)
        .context("opening the headless renderer")?;
    let mut expert = crate::collect::make_expert(&env)?;
    for _ in 0..args.steps {
        let a = expert.act(&env);
        if env.step(&a).done {
            break;
        }
    }
    let obs = observer.observe(env.data_mut()).context("rendering")?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    for v in &obs.views {
        save_rgb(v, &args.out.join(format!("{}.png", v.name)))?;
        let p = args.out.join(format!("{}_depth.png", v.name));
        fpvnet::fsio::atomic_write_with(&p, |tmp| depth_image(v).save(tmp).map_err(std::io::Error::other))?;
    }
    let p = args.out.join("point_cloud.png");
    fpvnet::fsio::atomic_write_with(&p, |tmp| point_cloud_image(&obs.point_cloud, 256).save(tmp).map_err(std::io::Error::other))?;
    println!("{}: {}", args.task, env.instruction());
    // Bounds of the stored cloud, to help choose a --crop box.
    let axis = |k: usize| {
        let v = obs.point_cloud.chunks_exact(6).map(|p| p[k]);
        v.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)))
    };
    let (x, y, z) = (axis(0), axis(1), axis(2));
    println!(
        "point cloud (robot base frame): x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2} m",
        x.0, x.1, y.0, y.1, z.0, z.1
    );
    println!("wrote {} camera images, depths and point_cloud.png to {}", obs.views.len(), args.out.display());
    Ok(())
}

/// Saves a view's RGB as PNG.
pub fn save_rgb(v: &CameraImage, path: &Path) -> Result<()> {
    let img = RgbImage::from_raw(v.width as u32, v.height as u32, v.rgb.clone())
        .with_context(|| format!("{}: {} RGB bytes for {}x{}", v.name, v.rgb.len(), v.width, v.height))?;
    fpvnet::fsio::atomic_write_with(path, |tmp| img.save(tmp).map_err(std::io::Error::other)).with_context(|| format!("writing {}", path.display()))
}

/// Depth as grey: near is white, far is dark, pixels with no surface are black; the range is the
/// view's own 2nd..98th percentile of valid depth, so a far wall does not wash out the scene.
pub fn depth_image(v: &CameraImage) -> GrayImage {
    let far = v.far * (1.0 - 1e-4);
    let mut valid: Vec<f32> = v.depth.iter().cloned().filter(|d| *d > 0.0 && *d < far).collect();
    valid.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f32| valid.get(((valid.len() as f32 - 1.0) * q) as usize).copied().unwrap_or(0.0);
    let (lo, hi) = (pick(0.02), pick(0.98));
    let span = (hi - lo).max(1e-6);
    GrayImage::from_fn(v.width as u32, v.height as u32, |x, y| {
        let d = v.depth[y as usize * v.width + x as usize];
        if !(d > 0.0 && d < far) {
            return image::Luma([0]);
        }
        image::Luma([(255.0 - 215.0 * ((d - lo) / span).clamp(0.0, 1.0)) as u8])
    })
}

/// The point cloud (flat `[N * 6]`) drawn twice, orthographically: from above (x right, y up)
/// and from the side (x right, z up), each `size` x `size`, on a dark background, in the points'
/// own colours; higher (resp. nearer) points are drawn last so they stay visible.
pub fn point_cloud_image(points: &[f32], size: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(2 * size + 4, size, Rgb([24, 24, 32]));
    for y in 0..size {
        for x in size..size + 4 {
            img.put_pixel(x, y, Rgb([80, 80, 80]));
        }
    }
    let pts: Vec<&[f32]> = points.chunks_exact(6).collect();
    if pts.is_empty() {
        return img;
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in &pts {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // One scale for both views so distances compare; 5% margin.
    let span = (0..3).map(|k| hi[k] - lo[k]).fold(1e-6f32, f32::max) * 1.1;
    let mid: [f32; 3] = std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0);
    let to_px = |a: f32, k: usize| ((a - mid[k]) / span + 0.5) * (size as f32 - 1.0);
    let colour = |p: &[f32]| Rgb([(p[3] * 255.0) as u8, (p[4] * 255.0) as u8, (p[5] * 255.0) as u8]);
    let dot = |img: &mut RgbImage, x: f32, y: f32, off: u32, c: Rgb<u8>| {
        for dy in 0..2 {
            for dx in 0..2 {
                let (px, py) = (x as i64 + dx, (size as f32 - 1.0 - y) as i64 + dy);
                if px >= 0 && py >= 0 && (px as u32) < size && (py as u32) < size {
                    img.put_pixel(px as u32 + off, py as u32, c);
                }
            }
        }
    };
    let mut by_z = pts.clone();
    by_z.sort_by(|a, b| a[2].total_cmp(&b[2]));
    for p in &by_z {
        dot(&mut img, to_px(p[0], 0), to_px(p[1], 1), 0, colour(p));
    }
    // Side view looks along +y (from the robot's side): nearer means smaller y, drawn last.
    let mut by_y = pts;
    by_y.sort_by(|a, b| b[1].total_cmp(&a[1]));
    for p in &by_y {
        dot(&mut img, to_px(p[0], 0), to_px(p[2], 2), size + 4, colour(p));
    }
    img
}
