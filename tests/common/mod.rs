//! Fixtures shared by the integration tests (`mod common;` in each test file).
#![allow(dead_code)]

use fpvnet::data::dataset::Normalizer;
use fpvnet::data::Episode;
use fpvnet::model::{Config, Policy};
use fpvnet::train::{load_run, train, TrainArgs, TrainSummary};
use fpvnet::Device;
use std::path::PathBuf;

/// Deterministic values in [-scale, scale) (`fpvnet::testutil`), the same for a given seed.
pub fn rand(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -1.0, 1.0).into_iter().map(|v| scale * v).collect()
}

/// Two short episodes with 3 views of 32x32 and 80-point clouds.
pub fn episodes() -> Vec<Episode> {
    let cams: Vec<String> = ["left_agentview", "right_agentview", "eye_in_hand"].iter().map(|s| s.to_string()).collect();
    (0..2)
        .map(|e| {
            let mut ep = Episode::new(&cams, 32, 32);
            ep.num_points = 80;
            ep.joint_dim = 7;
            ep.state_dim = 3;
            for t in 0..6 {
                let f = (e * 10 + t) as f32;
                ep.actions.extend([0.1 * f, -0.05, 0.0, 0.0, 0.01 * f, 0.0, if t > 2 { 1.0 } else { -1.0 }]);
                for c in 0..3 {
                    ep.images[c].extend((0..32 * 32 * 3).map(|i| ((i + t * 7 + c) % 251) as u8));
                    ep.depths[c].extend(std::iter::repeat(1.0).take(32 * 32));
                }
                ep.point_cloud.extend((0..80 * 6).map(|i| ((i * 37 + t) % 97) as f32 / 97.0 - 0.5));
                ep.eef_pos.extend([0.1 * t as f32, 0.0, 0.9]);
                ep.eef_quat.extend([1.0, 0.0, 0.0, 0.0]);
                ep.gripper_qpos.extend([0.02, -0.02]);
                ep.joint_pos.extend([0.0; 7]);
                ep.states.extend([0.0; 3]);
                ep.rewards.push(0.0);
                ep.dones.push(t == 5);
            }
            ep.lang = if e == 0 { "open the left drawer".into() } else { "close the left drawer".into() };
            ep
        })
        .collect()
}

/// The default text encoder, or `None` (skip) when it is missing and neither `REQUIRE_MODEL=1`
/// nor `CI` asks for a failure.
pub fn text() -> Option<fpvnet::text::TextEncoder> {
    match fpvnet::text::TextEncoder::load_default() {
        Ok(t) => Some(t),
        Err(e) => {
            if std::env::var("REQUIRE_MODEL").as_deref() == Ok("1") || std::env::var("CI").is_ok() {
                panic!("the text model is required here: {e}");
            }
            eprintln!("skipping: {e}");
            None
        }
    }
}

pub use fpvnet::testutil::median_secs;

/// A finished run of `train` on [`episodes`] (CPU, all of `cfg`'s epochs) in a fresh temporary
/// folder, reloaded: its weights, its EMA weights and its normaliser.
pub struct ReloadedRun {
    /// The run folder (removed by the caller).
    pub dir: PathBuf,
    /// What `train` returned.
    pub summary: TrainSummary,
    /// The reloaded weights.
    pub model: Policy,
    /// The reloaded EMA weights.
    pub ema: Policy,
    /// The reloaded normaliser.
    pub norm: Normalizer,
}

/// Trains `cfg` into a fresh folder named after `tag`, reloads it, and checks that the reloaded
/// weights are the trained ones: some trainable parameter differs from a fresh initialisation of
/// the same seed.
pub fn train_and_reload(cfg: &Config, text: &fpvnet::text::TextEncoder, tag: &str) -> ReloadedRun {
    let dir = std::env::temp_dir().join(format!("fpvnet-{tag}-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let args = TrainArgs { config: cfg.clone(), episodes: episodes(), out: dir.clone(), device: Device::Cpu, resume: false, max_steps: None, progress: false };
    let summary = train(args, text).unwrap();
    let (model, norm) = load_run(&dir, Device::Cpu, false).unwrap();
    let fresh = Policy::new(cfg, Device::Cpu).unwrap();
    let changed = model
        .store()
        .trainable()
        .iter()
        .filter(|p| p.value().to_vec_f32().unwrap() != fresh.store().get(p.name()).unwrap().value().to_vec_f32().unwrap())
        .count();
    assert!(changed > 0, "no parameter differs from a fresh initialisation");
    let (ema, _) = load_run(&dir, Device::Cpu, true).unwrap();
    ReloadedRun { dir, summary, model, ema, norm }
}
