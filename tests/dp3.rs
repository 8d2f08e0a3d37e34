//! The DP3 baseline and the `Policy` type: the channels-last Conv1d against a direct loop and
//! finite differences, DP3's shapes and finite outputs at tiny sizes (including horizons the UNet
//! must pad), a few AdamW steps lowering its EDM loss, the shipped configs building, config errors,
//! and a `train` -> `load_run` round trip.
//!
//! CPU timings (ignored by default): `cargo test --release -p fpvnet --test dp3 -- --ignored --nocapture`.

use fpvnet::autograd::{backward, gradcheck, no_grad};
use fpvnet::model::{Architecture, Config, Dp3, Observation, Policy};
use fpvnet::nn::conv1d;
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};
use rand::SeedableRng;
use std::path::Path;

mod common;
use common::{median_secs, rand};

fn config_file(name: &str) -> Config {
    Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(format!("{name}.toml"))).unwrap()
}

/// dp3_tiny shrunk further, with three UNet levels so that H = 10 is padded to 12.
fn small() -> Config {
    let mut c = config_file("dp3_tiny");
    c.model.num_points = 48;
    let d = &mut c.dp3;
    d.point_mlp = vec![16, 32];
    d.down_dims = vec![16, 32, 64];
    d.groups = 4;
    d.kernel = 3;
    d.encoder_dim = 16;
    d.state_dim = 8;
    d.lang_dim = 8;
    d.step_embed_dim = 16;
    c.validate("small").unwrap();
    c
}


fn tensor(shape: &[usize], seed: u64, scale: f32) -> Tensor {
    Tensor::from_vec(rand(shape.iter().product(), seed, scale), shape, Device::Cpu).unwrap()
}

/// An observation with `n` points of 6 channels (more than the model keeps) and no images.
fn batch(c: &Config, b: usize, n: usize) -> (Observation, Tensor) {
    let m = &c.model;
    let obs = Observation {
        points: Some(tensor(&[b, n, 6], 1, 0.5)),
        images: None,
        lang: tensor(&[b, m.text_dim], 3, 0.1),
        proprio: tensor(&[b, m.proprio_dim], 4, 1.0),
        goal: None,
    };
    (obs, tensor(&[b, m.horizon, m.action_dim], 5, 1.0))
}

/// `out[b, i, o] = bias[o] + sum_{j, c} xpad[b, i s + j, c] w[j Cin + c, o]`, by loops.
fn conv1d_loop(x: &[f32], (b, l, cin): (usize, usize, usize), w: &[f32], cout: usize, bias: &[f32], stride: usize, pad: usize) -> (Vec<f32>, usize) {
    let k = w.len() / (cin * cout);
    let lout = (l + 2 * pad - k) / stride + 1;
    let mut out = vec![0f32; b * lout * cout];
    for bi in 0..b {
        for i in 0..lout {
            for o in 0..cout {
                let mut acc = bias[o] as f64;
                for j in 0..k {
                    let pos = (i * stride + j) as isize - pad as isize;
                    if pos < 0 || pos >= l as isize {
                        continue;
                    }
                    for c in 0..cin {
                        acc += x[(bi * l + pos as usize) * cin + c] as f64 * w[(j * cin + c) * cout + o] as f64;
                    }
                }
                out[(bi * lout + i) * cout + o] = acc as f32;
            }
        }
    }
    (out, lout)
}

#[test]
fn conv1d_matches_a_direct_loop_for_stride_1_and_2() {
    let (b, cin, cout) = (2, 3, 4);
    // (L, k, stride, padding): same-length, DP's down-sample (k3 s2 p1) at even and odd L, 1x1, no padding.
    for (case, &(l, k, stride, pad)) in [(7, 5, 1, 2), (8, 3, 2, 1), (7, 3, 2, 1), (6, 1, 1, 0), (9, 4, 2, 0), (5, 3, 1, 0), (6, 1, 2, 0)].iter().enumerate() {
        let seed = 10 * case as u64;
        let x = tensor(&[b, l, cin], seed + 1, 1.0);
        let w = tensor(&[k * cin, cout], seed + 2, 1.0);
        let bias = tensor(&[cout], seed + 3, 1.0);
        let y = conv1d(&x, &w, Some(&bias), stride, pad).unwrap();
        let (want, lout) = conv1d_loop(&x.to_vec_f32().unwrap(), (b, l, cin), &w.to_vec_f32().unwrap(), cout, &bias.to_vec_f32().unwrap(), stride, pad);
        assert_eq!(y.shape(), &[b, lout, cout], "case {case}: L {l} k {k} s {stride} p {pad}");
        let got = y.to_vec_f32().unwrap();
        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!((g - e).abs() <= 1e-5 * (1.0 + e.abs()), "case {case} (L {l} k {k} s {stride} p {pad}) element {i}: {g} vs {e}");
        }
    }
}

#[test]
fn conv1d_gradients_match_finite_differences() {
    for &(l, k, stride, pad) in &[(5, 3, 1, 1), (6, 3, 2, 1), (5, 2, 2, 0)] {
        let x = tensor(&[2, l, 3], 21, 1.0);
        let w = tensor(&[k * 3, 2], 22, 1.0);
        let bias = tensor(&[2], 23, 1.0);
        gradcheck(|t| conv1d(&t[0], &t[1], Some(&t[2]), stride, pad), &[x, w, bias], 1e-2, 1e-3, 1e-2)
            .unwrap_or_else(|e| panic!("L {l} k {k} s {stride} p {pad}: {e}"));
    }
}

#[test]
fn conv1d_rejects_bad_shapes_with_both_shapes_named() {
    let x = tensor(&[1, 4, 3], 1, 1.0);
    let e = conv1d(&x, &tensor(&[7, 2], 2, 1.0), None, 1, 0).unwrap_err().to_string();
    assert!(e.contains("[7, 2]") && e.contains("Cin = 3"), "{e}");
    let e = conv1d(&x, &tensor(&[15, 2], 2, 1.0), None, 1, 0).unwrap_err().to_string();
    assert!(e.contains("kernel 5") && e.contains("[1, 4, 3]"), "{e}");
    assert!(conv1d(&x, &tensor(&[9, 2], 2, 1.0), None, 0, 1).is_err());
}

#[test]
fn dp3_samples_finite_chunks_at_horizons_the_unet_must_pad() {
    // 3 levels need a multiple of 4: 10 and 3 are padded inside the network, 12 is not. One level never pads.
    for (levels, horizon) in [(3, 10), (3, 12), (3, 3), (1, 10)] {
        let mut c = small();
        c.model.horizon = horizon;
        c.dp3.down_dims.truncate(levels);
        let model = Policy::new(&c, Device::Cpu).unwrap();
        assert!(matches!(model, Policy::Dp3(_)));
        let (obs, actions) = batch(&c, 2, 100);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let out = model.sample(&obs, &mut rng).unwrap_or_else(|e| panic!("{levels} levels, H {horizon}: {e}"));
        assert_eq!(out.shape(), &[2, horizon, c.model.action_dim], "{levels} levels, H {horizon}");
        assert!(out.to_vec_f32().unwrap().iter().all(|v| v.is_finite()), "{levels} levels, H {horizon}: non-finite sample");
        let loss = model.loss(&obs, &actions, &mut rng).unwrap().item().unwrap();
        assert!(loss.is_finite() && loss > 0.0, "{levels} levels, H {horizon}: loss {loss}");
    }
}

#[test]
fn dp3_rejects_observations_it_cannot_use() {
    let c = small();
    let model = Dp3::new(&c, Device::Cpu).unwrap();
    let (mut obs, _) = batch(&c, 2, 100);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    obs.proprio = tensor(&[2, 5], 1, 1.0);
    let e = model.sample(&obs, &mut rng).unwrap_err().to_string();
    assert!(e.contains("proprio") && e.contains("[2, 9]") && e.contains("[2, 5]"), "{e}");
    obs.points = None;
    let e = model.sample(&obs, &mut rng).unwrap_err().to_string();
    assert!(e.contains("points"), "{e}");
    let wrong = tensor(&[2, 10, 6], 1, 1.0);
    let (obs, _) = batch(&c, 2, 100);
    let e = model.loss(&obs, &wrong, &mut rng).unwrap_err().to_string();
    assert!(e.contains("[2, 10, 6]"), "{e}");
}

#[test]
fn dp3_trains_and_its_loss_falls() {
    let c = small();
    let model = Policy::new(&c, Device::Cpu).unwrap();
    let (obs, actions) = batch(&c, 4, 100);
    let mut opt = AdamW::new(model.store().trainable(), AdamWConfig { lr: 2e-3, weight_decay: 0.0, ..AdamWConfig::default() });
    // A fixed noise draw each step isolates the optimisation from the loss's sampling noise.
    let loss_at = |model: &Policy| {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        model.loss(&obs, &actions, &mut rng).unwrap()
    };
    let first = no_grad(|| loss_at(&model)).item().unwrap();
    for _ in 0..30 {
        let loss = loss_at(&model);
        let g = backward(&loss).unwrap();
        // Every trainable parameter (encoder, projections, UNet) receives a gradient.
        let missing: Vec<String> = model.store().trainable().iter().filter(|p| g.get(&p.value()).is_none()).map(|p| p.name().to_string()).collect();
        assert!(missing.is_empty(), "parameters without a gradient: {missing:?}");
        opt.step(&g).unwrap();
    }
    let last = no_grad(|| loss_at(&model)).item().unwrap();
    eprintln!("dp3: loss {first:.4} -> {last:.4}");
    assert!(last.is_finite() && last < 0.8 * first, "loss did not fall enough: {first} -> {last}");
}

#[test]
fn shipped_dp3_configs_build_at_their_sizes() {
    let tiny = Policy::new(&config_file("dp3_tiny"), Device::Cpu).unwrap();
    let n_tiny = tiny.store().num_weight_elements();
    assert!(matches!(tiny, Policy::Dp3(_)) && (1_000_000..3_000_000).contains(&n_tiny), "dp3_tiny: {n_tiny} weights");
    // The paper's DP3 policy has about 255M parameters, nearly all in the UNet.
    let paper = Policy::new(&config_file("dp3"), Device::Cpu).unwrap();
    let n = paper.store().num_weight_elements();
    assert!(matches!(paper, Policy::Dp3(_)) && (240_000_000..270_000_000).contains(&n), "dp3: {n} weights");
    assert_eq!(paper.cfg().dp3.down_dims, vec![512, 1024, 2048]);
    // The FPV-Net configs still build FPV-Net.
    assert!(matches!(Policy::new(&config_file("tiny"), Device::Cpu).unwrap(), Policy::FpvNet(_)));
}

#[test]
fn bad_dp3_configs_name_the_problem() {
    let e = Config::from_toml("[model]\narchitecture = \"dp3\"\n[dp3]\ndown_dims = [64, 100]\n", "a.toml").unwrap_err().to_string();
    assert!(e.contains("a.toml") && e.contains("dp3.groups (8)") && e.contains("100"), "{e}");
    let e = Config::from_toml("[model]\narchitecture = \"dp3\"\n[dp3]\nkernel = 4\n", "b.toml").unwrap_err().to_string();
    assert!(e.contains("dp3.kernel") && e.contains('4'), "{e}");
    let e = Config::from_toml("[model]\narchitecture = \"dp3\"\n[dp3]\ndown_dims = []\n", "c.toml").unwrap_err().to_string();
    assert!(e.contains("dp3.down_dims"), "{e}");
    let e = Config::from_toml("[dp3]\nkernels = 5\n", "d.toml").unwrap_err().to_string();
    assert!(e.contains("kernels"), "{e}");
    let e = Config::from_toml("[model]\narchitecture = \"dp4\"\n", "e.toml").unwrap_err().to_string();
    assert!(e.contains("dp4"), "{e}");
    // Dp3::new refuses a config that would be recorded (and reloaded) as FPV-Net.
    let mut c = small();
    c.model.architecture = Architecture::FpvNet;
    let e = Dp3::new(&c, Device::Cpu).err().expect("an fpvnet config must not build DP3").to_string();
    assert!(e.contains("architecture") && e.contains("dp3"), "{e}");
    // The default stays FPV-Net, and the field round-trips through TOML.
    assert_eq!(Config::default().model.architecture, Architecture::FpvNet);
    let c = small();
    assert_eq!(Config::from_toml(&c.to_toml(), "<rt>").unwrap(), c);
}


#[test]
fn dp3_trains_through_fpvnet_train_and_reloads() {
    let Some(text) = common::text() else { return };
    let mut cfg = small();
    cfg.name = "dp3_small".into();
    cfg.train.batch_size = 4;
    cfg.train.epochs = 2;
    let run = common::train_and_reload(&cfg, &text, "dp3");
    let s = &run.summary;
    // 12 samples, batch 4 -> 3 steps per epoch.
    assert_eq!((s.steps, s.epochs), (6, 2), "{s:?}");
    assert!(s.first_loss.is_finite() && s.last_loss.is_finite(), "{s:?}");
    assert!(matches!(run.model, Policy::Dp3(_)), "the run must reload as DP3");
    assert_eq!(run.model.cfg(), &cfg);
    assert_eq!(run.norm.action_mean.len(), 7);
    let ema = run.ema;
    let (obs, _) = batch(&cfg, 1, 80);
    let a = ema.sample(&obs, &mut rand::rngs::StdRng::seed_from_u64(1)).unwrap();
    assert_eq!(a.shape(), &[1, cfg.model.horizon, 7]);
    assert!(a.to_vec_f32().unwrap().iter().all(|v| v.is_finite()));
    let _ = std::fs::remove_dir_all(&run.dir);
}

#[test]
#[ignore = "timing on the CPU; run with --ignored --nocapture"]
fn dp3_cpu_timings() {
    for (name, runs) in [("dp3_tiny", 5), ("dp3", 3)] {
        let c = config_file(name);
        let model = Policy::new(&c, Device::Cpu).unwrap();
        let (obs32, actions) = batch(&c, 32, 4096);
        let mut opt = AdamW::new(model.store().trainable(), AdamWConfig { lr: 1e-4, ..AdamWConfig::default() });
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut last = f32::NAN;
        let step = median_secs(runs, || {
            let loss = model.loss(&obs32, &actions, &mut rng).unwrap();
            last = loss.item().unwrap();
            opt.step(&backward(&loss).unwrap()).unwrap();
        });
        let (obs1, _) = batch(&c, 1, 4096);
        let mut out = None;
        let sample = median_secs(runs.max(5), || out = Some(model.sample(&obs1, &mut rng).unwrap()));
        println!("{name}: {} weights; train step (b32, 4096-point clouds, fwd+bwd+AdamW) {step:.3} s; sample (b1, 4 DDIM) {sample:.3} s", model.store().num_weight_elements());
        assert!(last.is_finite(), "{name}: loss {last}");
        assert!(out.unwrap().to_vec_f32().unwrap().iter().all(|v| v.is_finite()), "{name}: non-finite sample");
    }
}
