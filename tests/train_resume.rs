//! `fpv train`'s loop end to end on tiny synthetic demos: checkpoints, `--resume` continuing the
//! step count and the loss curve, a run of another config refused, and a finished run reloading.

mod common;

use common::{assert_same_checkpoints, episodes, metrics_of, text};
use fpvnet::model::Config;
use fpvnet::train::{load_run, train, TrainArgs};
use fpvnet::Device;

fn tiny_config() -> Config {
    let mut c = Config::load(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml"))).unwrap();
    c.model.num_points = 64;
    c.model.image_size = 32;
    let f = &mut c.fpvnet;
    f.num_groups = 8;
    f.group_size = 8;
    f.point_mlp = vec![16, 32];
    f.embed_dim = 32;
    f.blocks = 1;
    f.heads = 2;
    f.resnet_width = 4;
    f.cond_layers = 1;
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
        init: None,
        progress: false,
        profile_steps: 0,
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
    // Another model is refused, naming the field that differs (not only the config names).
    let mut other = tiny_config();
    other.name = "other".into();
    other.fpvnet.embed_dim = 16;
    let e = train(args(other, true, None), &text).unwrap_err().to_string();
    assert!(e.contains("fpvnet.embed_dim: 32 in the run, 16 now") && e.contains("1 field differ"), "{e}");
    // So is another seed (a different run), naming it.
    let mut seeded = tiny_config();
    seeded.train.seed = 9;
    let e = train(args(seeded, true, None), &text).unwrap_err().to_string();
    assert!(e.contains("train.seed: 0 in the run, 9 now"), "{e}");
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
    let f = &mut cfg.fpvnet;
    f.point_encoder = fpvnet::model::PointEncoderKind::Sugar;
    (f.sugar_layers, f.sugar_width, f.sugar_heads, f.sugar_frozen_layers) = (2, 16, 2, 1);
    // Write a "pretrained" file from a model of another seed, then train from it.
    let mut donor_cfg = cfg.clone();
    donor_cfg.train.seed = 7;
    let donor = fpvnet::model::FpvNet::new(&donor_cfg, Device::Cpu).unwrap();
    donor.sugar_encoder().expect("a SUGAR model has a SUGAR encoder").save_weights(&weights).unwrap();
    cfg.fpvnet.sugar_weights = Some(weights.to_string_lossy().into_owned());
    let run = dir.join("run");
    let args = |resume: bool, max_steps: u64| TrainArgs {
        config: cfg.clone(),
        episodes: episodes(),
        out: run.clone(),
        device: Device::Cpu,
        resume,
        max_steps: Some(max_steps),
        init: None,
        progress: false,
        profile_steps: 0,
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
    let args = TrainArgs { config: cfg, episodes: episodes(), out: dir.clone(), device: Device::Cpu, resume: false, max_steps: Some(1), init: None, progress: false, profile_steps: 0 };
    let e = train(args, &text).unwrap_err().to_string();
    assert!(e.contains("text_dim = 512") && e.contains("gives 384"), "{e}");
    assert!(!dir.exists(), "nothing may be written for a refused config");
}

fn run_args(dir: &std::path::Path, cfg: Config, resume: bool, max_steps: Option<u64>) -> TrainArgs {
    TrainArgs { config: cfg, episodes: episodes(), out: dir.to_path_buf(), device: Device::Cpu, resume, max_steps, init: None, progress: false, profile_steps: 0 }
}

fn fresh_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("fpvnet-train-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Stopped at any step (mid-epoch, at an epoch's end, after a crash that logged steps past its
/// checkpoint) and resumed, a run ends bit-identical to one never interrupted, with every step
/// and every epoch end logged once.
#[test]
fn resume_is_bit_exact_and_logs_every_step_once() {
    let Some(text) = text() else { return };
    let reference = fresh_dir("exact-ref");
    let s = train(run_args(&reference, tiny_config(), false, None), &text).unwrap();
    assert_eq!((s.steps, s.epochs, s.new_steps), (9, 3, 9), "{s:?}");
    let (ref_steps, ref_ends) = metrics_of(&reference);
    assert_eq!(ref_steps.iter().map(|x| x.0).collect::<Vec<_>>(), (1..=9).collect::<Vec<u64>>());
    assert_eq!(ref_ends, [1, 2, 3]);
    for stops in [vec![1u64], vec![4], vec![3], vec![2, 5, 7], vec![8]] {
        let dir = fresh_dir(&format!("exact-{stops:?}").replace([' ', ',', '[', ']'], "_"));
        for (i, &m) in stops.iter().enumerate() {
            let s = train(run_args(&dir, tiny_config(), i > 0, Some(m)), &text).unwrap();
            // The summary counts finished epochs (a stop at step 3 has finished the first).
            assert_eq!((s.steps, s.epochs), (m, (m / 3) as usize), "{s:?}");
            // A crash after the checkpoint, before the next: steps logged that the checkpoint
            // does not hold, and a torn last line. The resume must drop them.
            let mut f = std::fs::OpenOptions::new().append(true).open(dir.join("metrics.jsonl")).unwrap();
            use std::io::Write;
            writeln!(f, "{{\"step\": {}, \"epoch\": 9, \"loss\": 123.0}}", m + 1).unwrap();
            writeln!(f, "{{\"epoch_end\": 3, \"mean_loss\": 1.0}}").unwrap();
            write!(f, "{{\"step\": {}, \"lo", m + 2).unwrap();
        }
        let s = train(run_args(&dir, tiny_config(), true, None), &text).unwrap();
        assert_eq!((s.steps, s.epochs), (9, 3), "{stops:?}: {s:?}");
        assert_same_checkpoints(&reference, &dir);
        assert_eq!(metrics_of(&dir), (ref_steps.clone(), ref_ends.clone()), "{stops:?}: metrics differ from the uninterrupted run");
        let _ = std::fs::remove_dir_all(&dir);
    }
    let _ = std::fs::remove_dir_all(&reference);
}

/// `--max-steps 0` and `--epochs 0` train and write nothing; a run already at its limit is left
/// untouched; `--epochs N` on a finished run trains it longer.
#[test]
fn max_steps_and_epochs_limits() {
    let Some(text) = text() else { return };
    let dir = fresh_dir("limits");
    let s = train(run_args(&dir, tiny_config(), false, Some(0)), &text).unwrap();
    assert_eq!((s.steps, s.new_steps), (0, 0));
    assert!(!dir.exists(), "--max-steps 0 must write nothing");
    let mut zero = tiny_config();
    zero.train.epochs = 0;
    let s = train(run_args(&dir, zero, false, None), &text).unwrap();
    assert_eq!((s.steps, s.new_steps), (0, 0));
    assert!(!dir.exists(), "--epochs 0 must write nothing");
    let s = train(run_args(&dir, tiny_config(), false, Some(5)), &text).unwrap();
    assert_eq!((s.steps, s.new_steps), (5, 5));
    let snapshot = |d: &std::path::Path| {
        let mut v: Vec<(String, Vec<u8>)> =
            std::fs::read_dir(d).unwrap().map(|e| e.unwrap().path()).map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap())).collect();
        v.sort();
        v
    };
    let before = snapshot(&dir);
    for m in [5u64, 3, 0] {
        let s = train(run_args(&dir, tiny_config(), true, Some(m)), &text).unwrap();
        assert_eq!((s.steps, s.new_steps), (5, 0), "--max-steps {m} on a run at step 5");
        assert!(snapshot(&dir) == before, "--max-steps {m} on a run at step 5 changed its files");
    }
    // Finish it, then extend it by one epoch: the step count goes on, config.toml records it.
    let s = train(run_args(&dir, tiny_config(), true, None), &text).unwrap();
    assert_eq!((s.steps, s.epochs), (9, 3));
    let finished = snapshot(&dir);
    let s = train(run_args(&dir, tiny_config(), true, None), &text).unwrap();
    assert_eq!(s.new_steps, 0);
    assert!(snapshot(&dir) == finished, "resuming a finished run changed it");
    let mut longer = tiny_config();
    longer.train.epochs = 4;
    let s = train(run_args(&dir, longer, true, None), &text).unwrap();
    assert_eq!((s.steps, s.epochs, s.new_steps), (12, 4, 3), "{s:?}");
    assert!(std::fs::read_to_string(dir.join("config.toml")).unwrap().contains("epochs = 4"));
    let (steps, ends) = metrics_of(&dir);
    assert_eq!(steps.iter().map(|x| x.0).collect::<Vec<_>>(), (1..=12).collect::<Vec<u64>>());
    assert_eq!(ends, [1, 2, 3, 4]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A resume on other demos (another sample count, so another epoch layout) is refused; a model
/// that needs point clouds refuses demos without any; a run whose EMA weights are NaN does not load.
#[test]
fn resume_on_other_data_nan_weights_and_missing_points_are_refused() {
    let Some(text) = text() else { return };
    let dir = fresh_dir("otherdata");
    train(run_args(&dir, tiny_config(), false, Some(2)), &text).unwrap();
    let mut args = run_args(&dir, tiny_config(), true, None);
    args.episodes.truncate(1);
    let e = train(args, &text).unwrap_err().to_string();
    assert!(e.contains("trained on 12 samples") && e.contains("holds 6"), "{e}");
    let mut args = run_args(&fresh_dir("nopoints"), tiny_config(), false, None);
    for ep in &mut args.episodes {
        ep.num_points = 0;
        ep.point_cloud.clear();
    }
    let e = train(args, &text).unwrap_err().to_string();
    assert!(e.contains("reads point clouds") && e.contains("no obs/point_cloud"), "{e}");
    // Poison one EMA weight: evaluation must refuse the run, naming the tensor.
    let (model, _) = load_run(&dir, Device::Cpu, true).unwrap();
    let p = model.store().trainable()[0].clone();
    let mut v = p.value().to_vec_f32().unwrap();
    v[0] = f32::NAN;
    p.set(fpvnet::Tensor::from_vec(v, &p.shape(), Device::Cpu).unwrap()).unwrap();
    let meta = fpvnet::nn::checkpoint::read_checkpoint_meta(&dir.join("ema.safetensors")).unwrap();
    fpvnet::nn::checkpoint::save_checkpoint(&dir.join("ema.safetensors"), model.store(), &meta).unwrap();
    let e = format!("{:#}", load_run(&dir, Device::Cpu, true).err().expect("NaN weights must not load"));
    assert!(e.contains(p.name()) && e.contains("non-finite"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `init`: a run fine-tuned from another starts from that run's EMA weights and normaliser (so
/// zero steps of it give the same network), records where it came from, and resumes from its own
/// checkpoint; a run with another network, or no run at all, is refused with the field named.
#[test]
fn init_starts_from_another_runs_ema_weights() {
    let Some(text) = text() else { return };
    // The base run starts from another seed's network, so a fresh run of `cfg` starts far from it.
    let base = fresh_dir("init-base");
    let mut base_cfg = tiny_config();
    base_cfg.train.seed = 7;
    train(run_args(&base, base_cfg, false, Some(3)), &text).unwrap();
    let weights = |dir: &std::path::Path, ema: bool| {
        let (model, norm) = load_run(dir, Device::Cpu, ema).unwrap();
        let mut names: Vec<String> = model.store().trainable().iter().map(|p| p.name().to_string()).collect();
        names.sort();
        let w: Vec<Vec<f32>> = names.iter().map(|n| model.store().get(n).unwrap().value().to_vec_f32().unwrap()).collect();
        (w, serde_json::to_string(&norm).unwrap())
    };
    let (base_ema, base_norm) = weights(&base, true);

    // A fine-tune with another [train] section (lr, epochs) and 1 step: the checkpoint's
    // weights moved from the base's EMA weights by one step, the normaliser is the base's.
    let tuned = fresh_dir("init-tuned");
    let mut cfg = tiny_config();
    cfg.train.lr *= 0.5;
    cfg.train.epochs += 1;
    cfg.train.warmup_steps = 0; // (a warm-up's first step has lr 0)
    let mut a = run_args(&tuned, cfg.clone(), false, Some(1));
    a.init = Some(base.clone());
    let s = train(a, &text).unwrap();
    assert_eq!(s.steps, 1, "a fine-tune counts its own steps from 0: {s:?}");
    let (tuned_w, tuned_norm) = weights(&tuned, false);
    assert_eq!(tuned_norm, base_norm, "the normaliser must be the base run's");
    let moved: f32 = tuned_w.iter().zip(&base_ema).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0.0, f32::max);
    assert!(moved > 0.0 && moved < 0.05, "one step from the base's EMA weights moves them a little, got max |diff| {moved}");
    // Without --init the same run's first step lands far from the base's weights.
    let fresh = fresh_dir("init-fresh");
    train(run_args(&fresh, cfg.clone(), false, Some(1)), &text).unwrap();
    let (fresh_w, _) = weights(&fresh, false);
    let far: f32 = fresh_w.iter().zip(&base_ema).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0.0, f32::max);
    assert!(far > moved, "a fresh network ({far}) must differ from the base more than a fine-tune ({moved})");
    let meta = fpvnet::nn::checkpoint::read_checkpoint_meta(&tuned.join("model.safetensors")).unwrap();
    let init = &meta.config["init"];
    assert_eq!(init[0].as_str().unwrap(), base.display().to_string(), "{init}");
    assert_eq!(init[1].as_u64().unwrap(), 3, "{init}");

    // Resume: continues from the run's own checkpoint and keeps the record.
    let mut a = run_args(&tuned, cfg.clone(), true, Some(2));
    a.init = Some(base.clone());
    assert_eq!(train(a, &text).unwrap().steps, 2);
    let meta = fpvnet::nn::checkpoint::read_checkpoint_meta(&tuned.join("model.safetensors")).unwrap();
    assert_eq!(meta.config["init"][1].as_u64(), Some(3));

    // Another network: refused, the field named, nothing written.
    let other = fresh_dir("init-other");
    let mut bad = tiny_config();
    bad.fpvnet.embed_dim *= 2;
    let mut a = run_args(&other, bad, false, Some(1));
    a.init = Some(base.clone());
    let e = train(a, &text).unwrap_err().to_string();
    assert!(e.contains("fpvnet.embed_dim") && e.contains("--init"), "{e}");
    assert!(!other.join("model.safetensors").exists(), "a refused fine-tune writes no checkpoint");
    // No run there.
    let mut a = run_args(&other, tiny_config(), false, Some(1));
    a.init = Some(other.join("nothing"));
    let e = train(a, &text).unwrap_err().to_string();
    assert!(e.contains("expected a training run"), "{e}");
    for d in [base, tuned, fresh, other] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// Clouds down-sampled once by the dataset (`Dataset::with_points`, what `train` does) give the
/// model exactly the input its own FPS would pick from the stored clouds: the same loss, bit for
/// bit, from the same noise. Clouds at or below the size are kept as they are.
#[test]
fn clouds_sampled_at_load_match_the_models_own_fps() {
    use fpvnet::data::dataset::{Dataset, Normalizer};
    use rand::SeedableRng;
    let cfg = tiny_config();
    let eps = episodes();
    assert!(eps[0].num_points > cfg.model.num_points, "the fixture must hold more points than the model reads");
    let emb: std::collections::HashMap<String, Vec<f32>> =
        eps.iter().enumerate().map(|(i, e)| (e.lang.clone(), common::rand(cfg.model.text_dim, 40 + i as u64, 1.0))).collect();
    let mut norm = Normalizer::fit(&eps).unwrap();
    norm.fit_lang(&emb).unwrap();
    let model = fpvnet::model::Policy::new(&cfg, Device::Cpu).unwrap();
    // Random weights everywhere: at its initialisation (AdaLN-zero) the network ignores its
    // tokens, and the check would hold for any choice of points.
    for (i, p) in model.store().trainable().iter().enumerate() {
        let n: usize = p.shape().iter().product();
        p.set(fpvnet::Tensor::from_vec(common::rand(n, 1000 + i as u64, 0.3), &p.shape(), Device::Cpu).unwrap()).unwrap();
    }
    let ds = |points: usize| {
        Dataset::new(eps.clone(), norm.clone(), emb.clone(), model.actions_per_call(), cfg.model.image_size, model.context()).unwrap().with_points(points)
    };
    let (full, reduced) = (ds(0), ds(cfg.model.num_points));
    assert_eq!((full.episodes()[0].num_points, reduced.episodes()[0].num_points), (80, cfg.model.num_points));
    assert_eq!(reduced.episodes()[0].file_points(), 80, "the collected count stays known (what eval renders)");
    assert_eq!(reduced.episodes()[1].point_cloud.len(), eps[1].len() * cfg.model.num_points * fpvnet::data::POINT_DIM);
    assert_eq!(ds(500).episodes()[0].point_cloud, eps[0].point_cloud, "a cloud below the size is kept");
    let ids = [0, 3, 5, 7];
    let loss = |d: &Dataset| {
        let (obs, actions) = fpvnet::train::batch_to_observation(&d.batch(&ids).unwrap(), Device::Cpu).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        model.loss(&obs, &actions, &mut rng).unwrap().item().unwrap()
    };
    let (a, b) = (loss(&full), loss(&reduced));
    assert!(a.is_finite());
    // The points do reach the loss: another choice of 64 points (the first ones) changes it.
    let mut first = eps.clone();
    for e in &mut first {
        let n = e.num_points;
        e.point_cloud = e.point_cloud.chunks(n * fpvnet::data::POINT_DIM).flat_map(|c| c[..cfg.model.num_points * fpvnet::data::POINT_DIM].to_vec()).collect();
        e.num_points = cfg.model.num_points;
    }
    let other = Dataset::new(first, norm.clone(), emb.clone(), model.actions_per_call(), cfg.model.image_size, model.context()).unwrap();
    assert_ne!(loss(&other).to_bits(), a.to_bits(), "the loss must depend on which points the model sees");
    assert_eq!(a.to_bits(), b.to_bits(), "loss on the stored clouds {a} vs on the clouds sampled at load {b}");
}

/// `profile_steps` (`fpv train --profile N`) writes an op table of those steps, and training
/// itself is unchanged by it: the same losses as a run without the profile.
#[test]
fn profile_writes_an_op_table_and_changes_nothing() {
    let Some(text) = text() else { return };
    let (a, b) = (fresh_dir("profile-on"), fresh_dir("profile-off"));
    let mut args = run_args(&a, tiny_config(), false, Some(5));
    args.profile_steps = 2;
    train(args, &text).unwrap();
    train(run_args(&b, tiny_config(), false, Some(5)), &text).unwrap();
    let table = std::fs::read_to_string(a.join("profile.md")).unwrap();
    assert!(table.contains("Op profile of 2 training steps"), "{table}");
    for row in ["| conv2d | fwd |", "| conv2d | bwd |", "| matmul | bwd |", "| (not in an op) |"] {
        assert!(table.contains(row), "no {row:?} row in\n{table}");
    }
    assert!(!b.join("profile.md").exists(), "no profile unless asked for");
    // (step, loss bits) of every step, and the epoch ends: identical.
    let (on, off) = (metrics_of(&a), metrics_of(&b));
    assert_eq!(on.0.len(), 5, "{on:?}");
    assert_eq!(on, off, "the profile must not change training");
    let _ = (std::fs::remove_dir_all(&a), std::fs::remove_dir_all(&b));
}
