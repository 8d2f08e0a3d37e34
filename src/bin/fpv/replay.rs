//! `fpv replay`: loads a demo's stored MJCF, sets each stored state in turn, renders one camera
//! and writes the frames as an animated GIF (a check that states and scene replay faithfully).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};
use mujoco_rs::prelude::*;

use fpvnet::data::hdf5::DemoFile;
use fpvnet::sim::camera::{CameraConfig, Cameras};
use fpvnet::sim::env::STATE_SPEC;
use fpvnet::sim::CONTROL_HZ;

/// Arguments of `fpv replay`.
#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// The HDF5 demo file.
    pub file: PathBuf,
    /// Demo index (0-based, in `data/demo_<i>` order).
    #[arg(long, default_value_t = 0)]
    pub demo: usize,
    /// Output GIF.
    #[arg(long)]
    pub out: PathBuf,
    /// Camera to render.
    #[arg(long, default_value = "left_agentview")]
    pub camera: String,
    /// Frame size in pixels.
    #[arg(long, default_value_t = 128)]
    pub size: usize,
    /// Keep every k-th step (1: all; the GIF plays at 20 / k frames per second of sim time).
    #[arg(long, default_value_t = 2)]
    pub every: usize,
}

/// Runs `fpv replay`.
pub fn run(args: &ReplayArgs) -> Result<()> {
    if args.every == 0 {
        bail!("--every must be at least 1");
    }
    let file = DemoFile::open(&args.file)?;
    let demo = file.read_replay(args.demo)?;
    let model = MjModel::from_xml_string(&demo.model_file)
        .map_err(|e| anyhow::anyhow!("{}: demo {}'s model_file does not compile: {e}", args.file.display(), args.demo))?;
    let mut data = MjData::new(&model);
    let need = model.state_size(STATE_SPEC);
    if demo.state_dim != need {
        bail!(
            "{}: demo {} stores states of width {}, but its model's state (mjSTATE_INTEGRATION) has {need}",
            args.file.display(),
            args.demo,
            demo.state_dim
        );
    }
    let cfg = CameraConfig { names: vec![args.camera.clone()], width: args.size, height: args.size, ..Default::default() };
    let mut cams = Cameras::new(&model, &cfg).context("opening the headless renderer")?;
    let t = demo.states.len() / demo.state_dim.max(1);
    let delay = Delay::from_numer_denom_ms((1000.0 * args.every as f64 / CONTROL_HZ) as u32, 1);
    let mut frames = Vec::new();
    for k in (0..t).step_by(args.every) {
        let s = &demo.states[k * demo.state_dim..(k + 1) * demo.state_dim];
        data.set_state(s, STATE_SPEC).map_err(|e| anyhow::anyhow!("step {k}: setting the stored state: {e}"))?;
        data.forward();
        let v = cams.render_one(&mut data, 0)?;
        let rgba: Vec<u8> = v.rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
        let img = RgbaImage::from_raw(v.width as u32, v.height as u32, rgba).context("frame buffer size")?;
        frames.push(Frame::from_parts(img, 0, 0, delay));
    }
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    // Speed 10 of 30: NeuQuant palette quality is plenty for 128x128 previews and 3x faster than 1.
    let mut bytes = Vec::new();
    let n = frames.len();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(Repeat::Infinite)?;
        enc.encode_frames(frames).with_context(|| format!("encoding {}", args.out.display()))?;
    }
    fpvnet::fsio::atomic_write(&args.out, &bytes)?;
    println!("demo {} ({} steps, \"{}\"): {n} frames of {} -> {}", args.demo, t, demo.lang, args.camera, args.out.display());
    Ok(())
}
