//! The SUGAR point encoder: shapes and parameter names, the weights file (save -> load gives
//! bit-identical tokens; mismatched files are refused naming the tensors), freezing, config
//! validation, and (ignored, run by hand) its forward time at the paper's size.

use fpvnet::autograd::{backward, no_grad};
use fpvnet::model::sugar::SugarEncoder;
use fpvnet::model::{Config, FpvNetConfig, ModelConfig, PointEncoderKind};
use fpvnet::nn::{Builder, ParamStore};
use fpvnet::ops::{elementwise as ew, reduce};
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};
use std::path::PathBuf;

mod common;

/// A tiny SUGAR config: 16 groups of 8, 2 blocks of width 32 with 2 heads (on 128 points, [`points`]).
fn tiny() -> FpvNetConfig {
    FpvNetConfig {
        point_encoder: PointEncoderKind::Sugar,
        num_groups: 16,
        group_size: 8,
        embed_dim: 24,
        sugar_layers: 2,
        sugar_width: 32,
        sugar_heads: 2,
        ..FpvNetConfig::default()
    }
}

/// The shared sizes of the tiny tests: clouds down-sampled to 128 points.
fn points() -> ModelConfig {
    ModelConfig { num_points: 128, ..ModelConfig::default() }
}

fn build(f: &FpvNetConfig, seed: u64) -> fpvnet::Result<(ParamStore, SugarEncoder)> {
    build_with(&points(), f, seed)
}

fn build_with(m: &ModelConfig, f: &FpvNetConfig, seed: u64) -> fpvnet::Result<(ParamStore, SugarEncoder)> {
    let store = ParamStore::new();
    let b = Builder::new(&store, Device::Cpu, seed);
    let enc = SugarEncoder::new(&b.pp("point_encoder"), m, f, f.embed_dim)?;
    Ok((store, enc))
}

/// `[b, n, c]` uniform in [-0.5, 0.5), deterministic.
fn cloud(b: usize, n: usize, c: usize, seed: u64) -> Tensor {
    Tensor::from_vec(common::rand(b * n * c, seed, 0.5), &[b, n, c], Device::Cpu).unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.to_vec_f32().unwrap().iter().map(|x| x.to_bits()).collect()
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpvnet-sugar-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn tokens_have_the_policy_width_and_names_are_documented() {
    let m = tiny();
    let (store, enc) = build(&m, 0).unwrap();
    for train in [true, false] {
        let y = enc.forward(&cloud(2, 200, 6, 1), train).unwrap();
        assert_eq!(y.shape(), &[2, 16, 24]);
        assert!(y.to_vec_f32().unwrap().iter().all(|v| v.is_finite()));
    }
    // The names the module doc lists (block 1 as block 0).
    let names: Vec<String> = store.all().iter().map(|p| p.name().to_string()).filter(|n| !n.contains(".blocks.1.")).collect();
    let mut want: Vec<String> = Vec::new();
    for conv in ["first_conv", "second_conv"] {
        for l in ["0.weight", "0.bias", "1.weight", "1.bias", "1.running_mean", "1.running_var", "3.weight", "3.bias"] {
            want.push(format!("point_encoder.encoder.{conv}.{l}"));
        }
    }
    for l in ["pos_embed.0.weight", "pos_embed.0.bias", "pos_embed.2.weight", "pos_embed.2.bias"] {
        want.push(format!("point_encoder.{l}"));
    }
    for l in ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias", "norm2.weight", "norm2.bias"] {
        want.push(format!("point_encoder.blocks.0.{l}"));
    }
    for l in ["mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias"] {
        want.push(format!("point_encoder.blocks.0.{l}"));
    }
    for l in ["norm.weight", "norm.bias", "out_proj.weight", "out_proj.bias"] {
        want.push(format!("point_encoder.{l}"));
    }
    assert_eq!(names, want);
    let shape = |n: &str| store.get(n).unwrap().shape();
    assert_eq!(shape("point_encoder.encoder.first_conv.0.weight"), [128, 3]);
    assert_eq!(shape("point_encoder.encoder.second_conv.0.weight"), [512, 512]);
    assert_eq!(shape("point_encoder.encoder.second_conv.3.weight"), [32, 512]);
    assert_eq!(shape("point_encoder.blocks.1.mlp.fc1.weight"), [128, 32]);
    assert_eq!(shape("point_encoder.out_proj.weight"), [24, 32]);
    // A cloud with too few channels or points is an error, not a panic.
    let e = enc.forward(&cloud(1, 200, 2, 1), false).unwrap_err().to_string();
    assert!(e.contains("sugar_encoder") && e.contains("C >= 3"), "{e}");
    assert!(enc.forward(&cloud(1, 10, 3, 1), false).is_err());
}

#[test]
fn saved_weights_load_into_a_differently_seeded_model_bit_for_bit() {
    let dir = tmp("rt");
    let path = dir.join("sugar.safetensors");
    let m = tiny();
    let (_, a) = build(&m, 1).unwrap();
    let x = cloud(2, 160, 3, 9);
    // One training forward moves the BatchNorm running statistics off their defaults, so the
    // buffers must travel too for the evaluation tokens to agree.
    a.forward(&x, true).unwrap();
    a.save_weights(&path).unwrap();
    let want = no_grad(|| a.forward(&x, false)).unwrap();

    let (_, fresh) = build(&m, 2).unwrap();
    assert_ne!(bits(&no_grad(|| fresh.forward(&x, false)).unwrap()), bits(&want), "seeds 1 and 2 must differ");
    let (_, b) = build(&FpvNetConfig { sugar_weights: Some(path.display().to_string()), ..m.clone() }, 2).unwrap();
    assert_eq!(bits(&no_grad(|| b.forward(&x, false)).unwrap()), bits(&want));
    // load_weights on a built encoder does the same.
    fresh.load_weights(&path).unwrap();
    assert_eq!(bits(&no_grad(|| fresh.forward(&x, false)).unwrap()), bits(&want));

    // The file names the tensors without the model's prefix.
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::tensor::SafeTensors::deserialize(&bytes).unwrap();
    let names = st.names();
    assert!(names.contains(&"blocks.0.attn.qkv.weight") && names.contains(&"encoder.first_conv.1.running_mean"), "{names:?}");
    assert!(names.iter().all(|n| !n.starts_with("point_encoder")), "{names:?}");
    assert_eq!(names.len(), 2 * 8 + 4 + 2 * 12 + 4);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn mismatched_weight_files_are_refused_naming_the_tensors() {
    let dir = tmp("mm");
    let path = dir.join("two_blocks.safetensors");
    let m = tiny();
    build(&m, 1).unwrap().1.save_weights(&path).unwrap();
    let with = |m: FpvNetConfig| FpvNetConfig { sugar_weights: Some(path.display().to_string()), ..m };

    // A third block: its tensors are missing from the file.
    let e = build(&with(FpvNetConfig { sugar_layers: 3, ..m.clone() }), 2).unwrap_err().to_string();
    assert!(e.contains("blocks.2.attn.qkv.weight: missing from the file") && e.contains("12 problems"), "{e}");
    // One block: the file's second block is unexpected.
    let e = build(&with(FpvNetConfig { sugar_layers: 1, ..m.clone() }), 2).unwrap_err().to_string();
    assert!(e.contains("blocks.1.norm1.weight: in the file but not in the model"), "{e}");
    // xyz + rgb input: the first layer's shape differs, and nothing else.
    let e = build(&with(FpvNetConfig { point_channels: 6, ..m.clone() }), 2).unwrap_err().to_string();
    assert!(e.contains("encoder.first_conv.0.weight: shape [128, 3] in file, model expects [128, 6]") && e.contains("(1 problems)"), "{e}");
    // A missing file names the path.
    let e = build(&FpvNetConfig { sugar_weights: Some(dir.join("nope.safetensors").display().to_string()), ..m.clone() }, 2).unwrap_err().to_string();
    assert!(e.contains("nope.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every entry's bits by name.
fn snapshot(store: &ParamStore) -> Vec<(String, Vec<u32>)> {
    store.all().iter().map(|p| (p.name().to_string(), bits(&p.value()))).collect()
}

/// Takes `steps` AdamW steps on `sum(tokens^2)` in training mode; returns the store before and after.
fn train_steps(m: &FpvNetConfig, steps: usize) -> (ParamStore, Vec<(String, Vec<u32>)>, Vec<(String, Vec<u32>)>) {
    let (store, enc) = build(m, 3).unwrap();
    let before = snapshot(&store);
    let mut opt = AdamW::new(store.trainable(), AdamWConfig { lr: 1e-2, ..AdamWConfig::default() });
    let x = cloud(2, 128, 3, 4);
    for _ in 0..steps {
        let loss = reduce::sum_all(&ew::square(&enc.forward(&x, true).unwrap()).unwrap()).unwrap();
        opt.step(&backward(&loss).unwrap()).unwrap();
    }
    let after = snapshot(&store);
    (store, before, after)
}

#[test]
fn frozen_layers_are_not_trained_and_frozen_batch_norms_keep_their_statistics() {
    let m = FpvNetConfig { sugar_frozen_layers: 1, ..tiny() };
    let (store, before, after) = train_steps(&m, 3);
    let frozen = |n: &str| n.starts_with("point_encoder.encoder.") || n.starts_with("point_encoder.pos_embed.") || n.starts_with("point_encoder.blocks.0.");
    let trainable: Vec<String> = store.trainable().iter().map(|p| p.name().to_string()).collect();
    assert!(trainable.iter().all(|n| !frozen(n)), "{trainable:?}");
    assert!(trainable.contains(&"point_encoder.blocks.1.attn.qkv.weight".to_string()));
    assert!(trainable.contains(&"point_encoder.out_proj.weight".to_string()));
    assert_eq!(store.weights().iter().filter(|p| frozen(p.name())).count(), 12 + 4 + 12);
    for ((name, b), (_, a)) in before.iter().zip(&after) {
        if frozen(name) {
            assert_eq!(a, b, "{name} changed although frozen");
        } else if !store.get(name).unwrap().is_buffer() {
            assert_ne!(a, b, "{name} did not change although trainable");
        }
    }
    // Unfrozen, the same steps move the group encoder and its BatchNorm statistics.
    let (_, before, after) = train_steps(&tiny(), 1);
    for name in ["point_encoder.encoder.first_conv.0.weight", "point_encoder.encoder.second_conv.1.running_mean", "point_encoder.blocks.0.attn.qkv.weight"] {
        let (b, a) = (&before.iter().find(|(n, _)| n == name).unwrap().1, &after.iter().find(|(n, _)| n == name).unwrap().1);
        assert_ne!(a, b, "{name} did not change with nothing frozen");
    }
}

#[test]
fn config_validation_names_the_sugar_problem() {
    let e = Config::from_toml("[fpvnet]\npoint_encoder = \"sugar\"\nsugar_frozen_layers = 13\n", "s.toml").unwrap_err().to_string();
    assert!(e.contains("s.toml") && e.contains("sugar_frozen_layers (13)") && e.contains("sugar_layers (12)"), "{e}");
    let e = Config::from_toml("[fpvnet]\npoint_encoder = \"sugar\"\nsugar_width = 100\n", "w.toml").unwrap_err().to_string();
    assert!(e.contains("sugar_width (100)") && e.contains("sugar_heads (6)"), "{e}");
    // The sugar fields do not matter to the MLP encoder.
    Config::from_toml("[fpvnet]\nsugar_width = 100\n", "mlp.toml").unwrap();
    let c = Config::from_toml("[fpvnet]\npoint_encoder = \"sugar\"\nsugar_frozen_layers = 12\n", "ok.toml").unwrap();
    assert_eq!(c.fpvnet.sugar_frozen_layers, 12);
}

/// The paper-size encoder's forward time on this machine (median of 10, batch 1, 4096 points):
/// `cargo test --release -p fpvnet --test sugar -- --ignored --nocapture`.
#[test]
#[ignore]
fn paper_size_forward_time() {
    let (shared, m) = (ModelConfig::default(), FpvNetConfig { point_encoder: PointEncoderKind::Sugar, ..FpvNetConfig::default() });
    assert_eq!((m.sugar_layers, m.sugar_width, m.sugar_heads, m.num_groups, m.group_size, shared.num_points), (12, 384, 6, 256, 32, 4096));
    let (store, enc) = build_with(&shared, &m, 0).unwrap();
    eprintln!("SUGAR encoder: {} weights", store.num_weight_elements());
    let x = cloud(1, 4096, 3, 5);
    for (label, train) in [("eval, no_grad", false), ("train mode, recording autograd", true)] {
        let mut times = Vec::new();
        for i in 0..11 {
            let t = std::time::Instant::now();
            let y = if train { enc.forward(&x, true).unwrap() } else { no_grad(|| enc.forward(&x, false)).unwrap() };
            let dt = t.elapsed().as_secs_f64() * 1e3;
            assert_eq!(y.shape(), &[1, 256, m.embed_dim]);
            if i > 0 {
                times.push(dt); // the first run warms caches and the thread pool
            }
        }
        times.sort_by(|a, b| a.partial_cmp(b).unwrap());
        eprintln!("SUGAR forward ({label}): median {:.1} ms, min {:.1} ms, max {:.1} ms over {} runs", times[times.len() / 2], times[0], times[times.len() - 1], times.len());
    }
}
