//! `fpv train`'s loop end to end on tiny synthetic demos: checkpoints, `--resume` continuing the
//! step count and the loss curve, a run of another config refused, and a finished run reloading.

use fpvnet::data::Episode;
use fpvnet::model::Config;
use fpvnet::train::{load_run, train, TrainArgs};
use fpvnet::Device;

fn tiny_config() -> Config {
    let mut c = Config::load(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml"))).unwrap();
    let m = &mut c.model;
    m.num_points = 64;
    m.num_groups = 8;
    m.group_size = 8;
    m.point_mlp = vec![16, 32];
    m.embed_dim = 32;
    m.blocks = 1;
    m.heads = 2;
    m.image_size = 32;
    m.resnet_width = 4;
    m.cond_layers = 1;
    c.train.batch_size = 4;
    c.train.epochs = 3;
    c
}

/// Two short episodes with 3 views of 32x32 and 80-point clouds.
fn episodes() -> Vec<Episode> {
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

fn text() -> Option<fpvnet::text::TextEncoder> {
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

#[test]
fn resume_continues_and_other_configs_are_refused() {
    let Some(text) = text() else { return };
    let dir = std::env::temp_dir().join(format!("fpvnet-train-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let args = |cfg: Config, resume: bool, max_steps: Option<u64>| TrainArgs {
        config: cfg,
        episodes: episodes(),
        out: dir.clone(),
        device: Device::Cpu,
        resume,
        max_steps,
        progress: false,
    };
    // 12 samples, batch 4 -> 3 steps per epoch. Stop mid-epoch 2 (as Ctrl-C would).
    let first = train(args(tiny_config(), false, Some(4)), &text).unwrap();
    assert_eq!((first.steps, first.epochs), (4, 1), "{first:?}");
    for f in ["config.toml", "model.safetensors", "model.optim.safetensors", "ema.safetensors", "metrics.jsonl"] {
        assert!(dir.join(f).exists(), "{f} missing after the first run");
    }
    // A second fresh run into the same folder must not overwrite it.
    let e = train(args(tiny_config(), false, None), &text).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");
    // Another config is refused with both names.
    let mut other = tiny_config();
    other.name = "other".into();
    other.model.embed_dim = 16;
    let e = train(args(other, true, None), &text).unwrap_err().to_string();
    assert!(e.contains("\"tiny\"") && e.contains("\"other\""), "{e}");
    // Resume: the step count goes on from the checkpoint and all 3 epochs finish.
    let second = train(args(tiny_config(), true, None), &text).unwrap();
    assert_eq!(second.epochs, 3, "{second:?}");
    assert!(second.steps > first.steps, "{second:?}");
    let steps: Vec<u64> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("step")?.as_u64())
        .collect();
    assert!(steps.windows(2).all(|w| w[1] > w[0]), "steps must continue after the resume: {steps:?}");
    assert!(dir.join("loss.png").exists());
    let (model, norm) = load_run(&dir, Device::Cpu, true).unwrap();
    assert_eq!(model.cfg.name, "tiny");
    assert_eq!(norm.action_mean.len(), 7);
    let _ = std::fs::remove_dir_all(&dir);
}
