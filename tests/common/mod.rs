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

#[allow(unused_imports)]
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
    let args = TrainArgs { config: cfg.clone(), episodes: episodes(), out: dir.clone(), device: Device::Cpu, resume: false, max_steps: None, init: None, progress: false, profile_steps: 0 };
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

/// Every tensor of a safetensors file (dtype, shape and raw bytes by name) and its `step`
/// metadata: what "bit-identical checkpoints" compares (the metadata map's order is not fixed,
/// so whole files are not compared byte by byte).
pub fn tensors_of(path: &std::path::Path) -> (Option<String>, std::collections::BTreeMap<String, (String, Vec<usize>, Vec<u8>)>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let step = meta.metadata().as_ref().and_then(|m| m.get("step").or_else(|| m.get("steps")).cloned());
    let map = st.tensors().into_iter().map(|(n, v)| (n, (format!("{:?}", v.dtype()), v.shape().to_vec(), v.data().to_vec()))).collect();
    (step, map)
}

/// The `(step, loss bits)` lines and the `epoch_end` numbers of a run's `metrics.jsonl`, in order.
pub fn metrics_of(dir: &std::path::Path) -> (Vec<(u64, u64)>, Vec<u64>) {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap_or_default();
    let (mut steps, mut ends) = (Vec::new(), Vec::new());
    for l in text.lines() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("metrics line {l:?}: {e}"));
        if let Some(s) = v.get("step").and_then(|x| x.as_u64()) {
            steps.push((s, v["loss"].as_f64().unwrap().to_bits()));
        } else if let Some(e) = v.get("epoch_end").and_then(|x| x.as_u64()) {
            ends.push(e);
        }
    }
    (steps, ends)
}

/// Asserts that the checkpoint sets of two run folders hold bit-identical tensors and steps.
pub fn assert_same_checkpoints(a: &std::path::Path, b: &std::path::Path) {
    for f in fpvnet::train::CHECKPOINT_SET {
        let (sa, ta) = tensors_of(&a.join(f));
        let (sb, tb) = tensors_of(&b.join(f));
        assert_eq!(sa, sb, "{f}: step differs between {} and {}", a.display(), b.display());
        assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>(), "{f}: tensor names differ");
        for (name, x) in &ta {
            assert!(x == &tb[name], "{f}: tensor {name} differs between {} and {}", a.display(), b.display());
        }
    }
}

/// A tiny FPV-Net config for tests that run the `fpv` binary (32 px images, 64 points, 1 block).
pub const TINY_CLI_CONFIG: &str = r#"
name = "tiny_cli"
[model]
num_points = 64
image_size = 32
[fpvnet]
variant = "cond_on_rgb"
image_tokens = "local8x8"
num_groups = 8
group_size = 8
point_mlp = [16, 32]
embed_dim = 32
blocks = 1
heads = 2
resnet_width = 4
cond_layers = 1
[train]
batch_size = 16
epochs = 3
lr = 1e-3
warmup_steps = 2
"#;
