//! `fpv train`'s loop end to end on tiny synthetic demos: checkpoints, `--resume` continuing the
//! step count and the loss curve, a run of another config refused, and a finished run reloading.

mod common;

use common::{episodes, text};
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
    assert_eq!(model.cfg().name, "tiny");
    // The run remembers which text encoder it was trained with (fpv eval refuses another).
    let (_, _, trained_text) = fpvnet::train::load_run_with_text(&dir, Device::Cpu, true).unwrap();
    assert_eq!(trained_text, text.fingerprint());
    assert_eq!(norm.action_mean.len(), 7);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run that started from a SUGAR weights file keeps every weight in its own checkpoint: it
/// resumes and reloads after that file is gone, with the weights it trained, not fresh ones.
#[test]
fn sugar_run_reloads_without_its_pretrained_weights_file() {
    let Some(text) = text() else { return };
    let dir = std::env::temp_dir().join(format!("fpvnet-train-sugar-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let weights = dir.join("sugar-pretrained.safetensors");
    let mut cfg = tiny_config();
    cfg.name = "tiny_sugar".into();
    let m = &mut cfg.model;
    m.point_encoder = fpvnet::model::PointEncoderKind::Sugar;
    (m.sugar_layers, m.sugar_width, m.sugar_heads, m.sugar_frozen_layers) = (2, 16, 2, 1);
    // Write a "pretrained" file from a model of another seed, then train from it.
    let mut donor_cfg = cfg.clone();
    donor_cfg.train.seed = 7;
    let donor = fpvnet::model::FpvNet::new(&donor_cfg, Device::Cpu).unwrap();
    donor.sugar_encoder().expect("a SUGAR model has a SUGAR encoder").save_weights(&weights).unwrap();
    cfg.model.sugar_weights = Some(weights.to_string_lossy().into_owned());
    let run = dir.join("run");
    let args = |resume: bool, max_steps: u64| TrainArgs {
        config: cfg.clone(),
        episodes: episodes(),
        out: run.clone(),
        device: Device::Cpu,
        resume,
        max_steps: Some(max_steps),
        progress: false,
    };
    train(args(false, 2), &text).unwrap();
    std::fs::remove_file(&weights).unwrap();
    let s = train(args(true, 4), &text).unwrap();
    assert_eq!(s.steps, 4);
    let (model, _) = load_run(&run, Device::Cpu, false).unwrap();
    // The frozen first block still holds the donor's weights (it never trains).
    let name = "point_encoder.blocks.0.attn.qkv.weight";
    let got = model.store().get(name).unwrap().value().to_vec_f32().unwrap();
    let want = donor.store.get(name).unwrap().value().to_vec_f32().unwrap();
    assert_eq!(got, want, "{name} must come from the pretrained file via the checkpoint");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A config whose text width differs from the encoder's is refused before anything is written.
#[test]
fn text_width_mismatch_is_refused_up_front() {
    let Some(text) = text() else { return };
    let dir = std::env::temp_dir().join(format!("fpvnet-train-textdim-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg = tiny_config();
    cfg.model.text_dim = 512;
    let args = TrainArgs { config: cfg, episodes: episodes(), out: dir.clone(), device: Device::Cpu, resume: false, max_steps: Some(1), progress: false };
    let e = train(args, &text).unwrap_err().to_string();
    assert!(e.contains("text_dim = 512") && e.contains("gives 384"), "{e}");
    assert!(!dir.exists(), "nothing may be written for a refused config");
}
