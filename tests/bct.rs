//! The BC-Transformer baseline: the spatial softmax against a direct loop, the GMM likelihood
//! against a direct f64 computation and finite differences, causality over frames, a few AdamW
//! steps lowering its loss, the dataset's frame history, the shipped configs, the single-frame
//! models refusing a history, and a `train` -> `load_run` round trip.
//!
//! CPU timings (ignored by default): `cargo test --release -p fpvnet --test bct -- --ignored --nocapture`.

use fpvnet::autograd::{backward, gradcheck, no_grad};
use fpvnet::data::dataset::{image_to_chw, Dataset, Normalizer};
use fpvnet::model::bct::{gmm_log_prob, gmm_mode_mean, gmm_nll, spatial_softmax_points, Gmm};
use fpvnet::model::{Architecture, BcTransformer, Config, Observation, Policy};
use fpvnet::ops::elementwise as ew;
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};
use rand::SeedableRng;
use std::collections::HashMap;
use std::path::Path;

mod common;
use common::{episodes, median_secs, rand};

fn config_file(name: &str) -> Config {
    Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(format!("{name}.toml"))).unwrap()
}

fn tensor(shape: &[usize], seed: u64, scale: f32) -> Tensor {
    Tensor::from_vec(rand(shape.iter().product(), seed, scale), shape, Device::Cpu).unwrap()
}

/// bct_tiny shrunk further: 32 px images (the fixtures' size), 3 frames, narrow everything.
fn small() -> Config {
    let mut c = config_file("bct_tiny");
    c.model.image_size = 32;
    let b = &mut c.bct;
    b.resnet_width = 4;
    b.context = 3;
    b.layers = 2;
    b.width = 16;
    b.heads = 2;
    b.modes = 3;
    b.keypoints = 4;
    b.feature_dim = 8;
    c.validate("small").unwrap();
    c
}

/// A `b`-sample, `frames`-frame observation (layout of `Observation`'s doc) and per-frame actions.
fn batch(c: &Config, b: usize, frames: usize) -> (Observation, Tensor) {
    let m = &c.model;
    let (s, rows) = (m.image_size, b * frames);
    let obs = Observation {
        points: None,
        images: Some(tensor(&[rows, m.cameras, 3, s, s], 2, 1.0)),
        lang: tensor(&[b, m.text_dim], 3, 0.1),
        proprio: tensor(&[rows, m.proprio_dim], 4, 1.0),
        goal: None,
    };
    (obs, tensor(&[b, frames, m.action_dim], 5, 1.0))
}

#[test]
fn spatial_softmax_matches_a_direct_loop_and_finds_a_peak() {
    let (n, k, h, w) = (2, 3, 4, 5);
    let maps = tensor(&[n, k, h, w], 1, 2.0);
    let got = spatial_softmax_points(&maps).unwrap();
    assert_eq!(got.shape(), &[n, 2 * k]);
    let (got, v) = (got.to_vec_f32().unwrap(), maps.to_vec_f32().unwrap());
    let coord = |i: usize, len: usize| -1.0 + 2.0 * i as f64 / (len - 1) as f64;
    for nk in 0..n * k {
        let row = &v[nk * h * w..(nk + 1) * h * w];
        let mx = row.iter().cloned().fold(f32::MIN, f32::max) as f64;
        let z: f64 = row.iter().map(|&x| (x as f64 - mx).exp()).sum();
        let (mut ex, mut ey) = (0f64, 0f64);
        for i in 0..h {
            for j in 0..w {
                let p = (row[i * w + j] as f64 - mx).exp() / z;
                ex += p * coord(j, w);
                ey += p * coord(i, h);
            }
        }
        assert!((got[2 * nk] as f64 - ex).abs() < 1e-5 && (got[2 * nk + 1] as f64 - ey).abs() < 1e-5, "map {nk}: ({}, {}) vs ({ex}, {ey})", got[2 * nk], got[2 * nk + 1]);
    }
    // A map peaked at row 1, column 3 gives that position's coordinates: x = 0.5, y = -1/3.
    let mut peak = vec![0f32; h * w];
    peak[w + 3] = 60.0;
    let p = spatial_softmax_points(&Tensor::from_vec(peak, &[1, 1, h, w], Device::Cpu).unwrap()).unwrap().to_vec_f32().unwrap();
    assert!((p[0] - 0.5).abs() < 1e-5 && (p[1] + 1.0 / 3.0).abs() < 1e-5, "{p:?}");
    assert!(spatial_softmax_points(&tensor(&[2, 3, 4], 1, 1.0)).is_err());
}

/// `log p(a)` of one mixture row, in f64.
fn log_prob_f64(means: &[f32], stds: &[f32], logits: &[f32], a: &[f32]) -> f64 {
    let (k, d) = (logits.len(), a.len());
    let lmax = logits.iter().cloned().fold(f32::MIN, f32::max) as f64;
    let lz = lmax + logits.iter().map(|&l| (l as f64 - lmax).exp()).sum::<f64>().ln();
    let terms: Vec<f64> = (0..k)
        .map(|j| {
            let g: f64 = (0..d)
                .map(|i| {
                    let (mu, s) = (means[j * d + i] as f64, stds[j * d + i] as f64);
                    -0.5 * ((a[i] as f64 - mu) / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
                })
                .sum();
            logits[j] as f64 - lz + g
        })
        .collect();
    let m = terms.iter().cloned().fold(f64::MIN, f64::max);
    m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln()
}

#[test]
fn gmm_log_prob_matches_a_direct_f64_computation() {
    let (n, k, d) = (4, 3, 5);
    let means = tensor(&[n, k, d], 1, 1.0);
    let stds = ew::add_scalar(&ew::abs(&tensor(&[n, k, d], 2, 1.0)).unwrap(), 0.2).unwrap();
    let logits = tensor(&[n, k], 3, 2.0);
    // Row 3's action lies far from every mean: the stabilised logsumexp must stay finite.
    let mut a = rand(n * d, 4, 1.0);
    a[3 * d..].iter_mut().for_each(|v| *v += 40.0);
    let actions = Tensor::from_vec(a.clone(), &[n, d], Device::Cpu).unwrap();
    let gmm = Gmm { means: means.clone(), stds: stds.clone(), logits: logits.clone() };
    let lp = gmm_log_prob(&gmm, &actions).unwrap();
    assert_eq!(lp.shape(), &[n]);
    let (mv, sv, lv) = (means.to_vec_f32().unwrap(), stds.to_vec_f32().unwrap(), logits.to_vec_f32().unwrap());
    let mut mean = 0f64;
    for (r, got) in lp.to_vec_f32().unwrap().into_iter().enumerate() {
        let want = log_prob_f64(&mv[r * k * d..(r + 1) * k * d], &sv[r * k * d..(r + 1) * k * d], &lv[r * k..(r + 1) * k], &a[r * d..(r + 1) * d]);
        assert!((got as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()), "row {r}: {got} vs {want}");
        mean += want / n as f64;
    }
    let nll = gmm_nll(&gmm, &actions).unwrap().item().unwrap() as f64;
    assert!((nll + mean).abs() <= 1e-4 * (1.0 + mean.abs()), "nll {nll} vs {}", -mean);
    // The mode mean is the mean of each row's largest-logit component.
    let mode = gmm_mode_mean(&gmm).unwrap();
    for r in 0..n {
        let l = &lv[r * k..(r + 1) * k];
        let best = (0..k).max_by(|&i, &j| l[i].total_cmp(&l[j])).unwrap();
        assert_eq!(&mode[r * d..(r + 1) * d], &mv[(r * k + best) * d..(r * k + best + 1) * d], "row {r}");
    }
    let bad = Gmm { means, stds, logits: tensor(&[n, k + 1], 3, 1.0) };
    let e = gmm_log_prob(&bad, &actions).unwrap_err().to_string();
    assert!(e.contains("logits [4, 4]"), "{e}");
}

#[test]
fn gmm_nll_gradients_match_finite_differences() {
    let (n, k, d) = (3, 2, 3);
    let inputs = [tensor(&[n, k, d], 11, 1.0), tensor(&[n, k, d], 12, 1.0), tensor(&[n, k], 13, 1.0), tensor(&[n, d], 14, 1.0)];
    // Through the head's std parameterisation: softplus(raw) + 0.1.
    gradcheck(
        |t| {
            let stds = ew::add_scalar(&ew::softplus(&t[1])?, 0.1)?;
            gmm_nll(&Gmm { means: t[0].clone(), stds, logits: t[2].clone() }, &t[3])
        },
        &inputs,
        1e-2,
        2e-3,
        1e-2,
    )
    .unwrap();
}

#[test]
fn later_frames_do_not_change_earlier_outputs() {
    let c = small();
    let model = BcTransformer::new(&c, Device::Cpu).unwrap();
    let (obs, _) = batch(&c, 2, 3);
    let h = |o: &Observation| no_grad(|| model.hidden(o, false)).unwrap();
    let base = h(&obs);
    assert_eq!(base.shape(), &[2, 3, c.bct.width]);
    let base = base.to_vec_f32().unwrap();
    // Change frame 2 (the last) of every sample: its images and proprio rows are 2 and 5.
    let m = &c.model;
    let per_img = m.cameras * 3 * m.image_size * m.image_size;
    let mut img = obs.images.as_ref().unwrap().to_vec_f32().unwrap();
    let mut prop = obs.proprio.to_vec_f32().unwrap();
    for row in [2, 5] {
        img[row * per_img..(row + 1) * per_img].iter_mut().for_each(|v| *v = -*v + 0.3);
        prop[row * m.proprio_dim..(row + 1) * m.proprio_dim].iter_mut().for_each(|v| *v += 1.0);
    }
    let mut later = obs.clone();
    later.images = Some(Tensor::from_vec(img, obs.images.as_ref().unwrap().shape(), Device::Cpu).unwrap());
    later.proprio = Tensor::from_vec(prop, obs.proprio.shape(), Device::Cpu).unwrap();
    let changed = h(&later).to_vec_f32().unwrap();
    let w = c.bct.width;
    for s in 0..2 {
        for f in 0..3 {
            let r = (s * 3 + f) * w..(s * 3 + f + 1) * w;
            let diff = base[r.clone()].iter().zip(&changed[r]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            if f < 2 {
                assert!(diff < 1e-6, "sample {s} frame {f} changed by {diff} when only frame 2 changed");
            } else {
                assert!(diff > 1e-3, "sample {s}: the changed frame's own output did not change ({diff})");
            }
        }
    }
    // And the first frame does reach the last one (the mask is causal, not diagonal).
    let mut prop = obs.proprio.to_vec_f32().unwrap();
    prop[..m.proprio_dim].iter_mut().for_each(|v| *v += 1.0);
    let mut earlier = obs.clone();
    earlier.proprio = Tensor::from_vec(prop, obs.proprio.shape(), Device::Cpu).unwrap();
    let e = h(&earlier).to_vec_f32().unwrap();
    let diff = (2 * w..3 * w).map(|i| (e[i] - base[i]).abs()).fold(0f32, f32::max);
    assert!(diff > 1e-4, "frame 0 does not influence frame 2 ({diff})");
}

#[test]
fn bct_trains_and_its_loss_falls() {
    let c = small();
    let model = Policy::new(&c, Device::Cpu).unwrap();
    assert!(matches!(model, Policy::BcTransformer(_)));
    assert_eq!((model.context(), model.actions_per_call()), (3, 1));
    let (obs, actions) = batch(&c, 4, 3);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut opt = AdamW::new(model.store().trainable(), AdamWConfig { lr: 2e-3, weight_decay: 0.0, ..AdamWConfig::default() });
    let first = model.loss(&obs, &actions, &mut rng).unwrap().item().unwrap();
    let mut last = first;
    for i in 0..25 {
        let loss = model.loss(&obs, &actions, &mut rng).unwrap();
        last = loss.item().unwrap();
        let g = backward(&loss).unwrap();
        if i == 0 {
            let missing: Vec<String> = model.store().trainable().iter().filter(|p| g.get(&p.value()).is_none()).map(|p| p.name().to_string()).collect();
            assert!(missing.is_empty(), "parameters without a gradient: {missing:?}");
        }
        opt.step(&g).unwrap();
    }
    eprintln!("bct: loss {first:.4} -> {last:.4}");
    assert!(last.is_finite() && last < first - 1.0, "loss did not fall enough: {first} -> {last}");
    let a = model.sample(&obs, &mut rng).unwrap();
    assert_eq!(a.shape(), &[4, 1, 7]);
    assert!(a.to_vec_f32().unwrap().iter().all(|v| v.is_finite()));
    // Wrong inputs are errors that name the expected and found shapes.
    let e = model.loss(&obs, &tensor(&[4, 2, 7], 1, 1.0), &mut rng).unwrap_err().to_string();
    assert!(e.contains("[4, 3, 7]") && e.contains("[4, 2, 7]"), "{e}");
    let (two, _) = batch(&c, 4, 2);
    let e = model.sample(&two, &mut rng).unwrap_err().to_string();
    assert!(e.contains("3-frame") && e.contains("found 2"), "{e}");
}

#[test]
fn dataset_history_repeats_frame_zero_at_the_episode_start() {
    let eps = episodes();
    let norm = Normalizer::fit(&eps).unwrap();
    let emb: HashMap<String, Vec<f32>> = eps.iter().map(|e| (e.lang.clone(), vec![0.5, -0.5])).collect();
    let ds = Dataset::new(eps.clone(), norm.clone(), emb.clone(), 1, 32, 3).unwrap();
    // Samples 0, 1, 4 are steps 0, 1, 4 of episode 0; sample 7 is step 1 of episode 1.
    let b = ds.batch(&[0, 1, 4, 7]).unwrap();
    assert_eq!((b.size, b.frames, b.horizon), (4, 3, 1));
    assert_eq!((b.lang.len(), b.proprio.len(), b.actions.len()), (4 * 2, 4 * 3 * 9, 4 * 3 * 7));
    let want_steps = [[0, 0, 0], [0, 0, 1], [2, 3, 4], [10, 10, 11]];
    // Action component 0 is 0.1 * (10 e + t); eef x (proprio 0) is 0.1 t.
    for (s, steps) in want_steps.iter().enumerate() {
        for (f, &step) in steps.iter().enumerate() {
            let row = s * 3 + f;
            let a0 = b.actions[row * 7] * norm.action_std[0] + norm.action_mean[0];
            assert!((a0 - 0.1 * step as f32).abs() < 1e-5, "sample {s} frame {f}: action {a0}, expected step {step}");
            let x = b.proprio[row * 9] * norm.proprio_std[0] + norm.proprio_mean[0];
            assert!((x - 0.1 * (step % 10) as f32).abs() < 1e-5, "sample {s} frame {f}: eef x {x}, expected step {step}");
        }
    }
    // Images follow the frames too: row 6 (sample 2, frame 0) is step 2 of episode 0, and
    // sample 1's frames 0 and 1 are both step 0.
    let per = 3 * 3 * 32 * 32;
    let img = |row: usize| &b.images[row * per..(row + 1) * per];
    let mut step2 = Vec::new();
    for v in 0..3 {
        step2.extend(image_to_chw(eps[0].image(v, 2).unwrap(), 32, 32, 32).unwrap());
    }
    assert_eq!(img(6), &step2[..]);
    assert_eq!(img(3), img(4));
    assert_ne!(img(4), img(5));
    // One frame (every other model): the single-step sample with its H-step chunk, as before.
    let one = Dataset::new(eps, norm.clone(), emb, 4, 32, 1).unwrap().batch(&[4]).unwrap();
    assert_eq!((one.frames, one.horizon, one.proprio.len(), one.actions.len()), (1, 4, 9, 4 * 7));
    let steps: Vec<f32> = one.actions.chunks(7).map(|a| (a[0] * norm.action_std[0] + norm.action_mean[0]) / 0.1).collect();
    for (g, w) in steps.iter().zip([4.0, 5.0, 5.0, 5.0]) {
        assert!((g - w).abs() < 1e-4, "{steps:?}");
    }
    assert_eq!(img(8), &one.images[..]);
}

#[test]
fn shipped_bct_configs_build_and_single_frame_models_refuse_a_history() {
    let paper = Policy::new(&config_file("bct"), Device::Cpu).unwrap();
    let n = paper.store().num_weight_elements();
    eprintln!("bct: {n} weights");
    assert!(matches!(paper, Policy::BcTransformer(_)));
    // 3 ResNet-18s (11M each without the head) + 6 blocks of width 512 (3.1M each) + FiLM.
    assert!((45_000_000..70_000_000).contains(&n), "bct: {n} weights");
    let b = &paper.cfg().bct;
    assert_eq!((b.context, b.layers, b.width, b.heads, b.modes, b.keypoints, b.feature_dim, b.min_std), (10, 6, 512, 8, 5, 32, 64, 1e-4));
    assert_eq!((paper.context(), paper.actions_per_call()), (10, 1));
    assert!(paper.edm().is_none());
    let tiny = Policy::new(&config_file("bct_tiny"), Device::Cpu).unwrap();
    let nt = tiny.store().num_weight_elements();
    eprintln!("bct_tiny: {nt} weights");
    assert!(matches!(tiny, Policy::BcTransformer(_)) && nt < 2_000_000, "bct_tiny: {nt} weights");
    // FPV-Net and DP3 keep one frame and a whole chunk per call, and refuse a frame history.
    for name in ["tiny", "dp3_tiny"] {
        let c = config_file(name);
        let model = Policy::new(&c, Device::Cpu).unwrap();
        assert_eq!((model.context(), model.actions_per_call()), (1, c.model.horizon), "{name}");
        assert!(model.edm().is_some());
        let (mut obs, _) = batch(&c, 2, 3);
        obs.points = Some(tensor(&[6, c.model.num_points, 6], 1, 0.5));
        let e = model.sample(&obs, &mut rand::rngs::StdRng::seed_from_u64(0)).unwrap_err().to_string();
        assert!(e.contains("one frame per sample") && e.contains("3-frame"), "{name}: {e}");
    }
}

#[test]
fn bad_bct_configs_name_the_problem() {
    let e = Config::from_toml("[model]\narchitecture = \"bc_transformer\"\n[bct]\nwidth = 100\n", "a.toml").unwrap_err().to_string();
    assert!(e.contains("a.toml") && e.contains("bct.width (100)") && e.contains("bct.heads (8)"), "{e}");
    let e = Config::from_toml("[model]\narchitecture = \"bc_transformer\"\n[bct]\ncontext = 0\n", "b.toml").unwrap_err().to_string();
    assert!(e.contains("bct.context"), "{e}");
    let e = Config::from_toml("[model]\narchitecture = \"bc_transformer\"\n[bct]\nmin_std = 0.0\n", "c.toml").unwrap_err().to_string();
    assert!(e.contains("bct.min_std"), "{e}");
    let e = Config::from_toml("[bct]\ncontexts = 5\n", "d.toml").unwrap_err().to_string();
    assert!(e.contains("contexts"), "{e}");
    let mut c = small();
    c.model.architecture = Architecture::Dp3;
    let e = BcTransformer::new(&c, Device::Cpu).err().expect("a dp3 config must not build the BC-Transformer").to_string();
    assert!(e.contains("architecture") && e.contains("bc_transformer"), "{e}");
    let c = small();
    assert_eq!(Config::from_toml(&c.to_toml(), "<rt>").unwrap(), c);
}

#[test]
fn bct_trains_through_fpvnet_train_and_reloads() {
    let Some(text) = common::text() else { return };
    let mut cfg = small();
    cfg.name = "bct_small".into();
    cfg.model.text_dim = text.dim();
    cfg.train.batch_size = 4;
    cfg.train.epochs = 2;
    let run = common::train_and_reload(&cfg, &text, "bct");
    let s = &run.summary;
    // 12 samples, batch 4 -> 3 steps per epoch.
    assert_eq!((s.steps, s.epochs), (6, 2), "{s:?}");
    assert!(s.first_loss.is_finite() && s.last_loss.is_finite(), "{s:?}");
    assert!(matches!(run.model, Policy::BcTransformer(_)), "the run must reload as the BC-Transformer");
    assert_eq!(run.model.cfg(), &cfg);
    assert_eq!(run.norm.action_mean.len(), 7);
    let ema = run.ema;
    let (obs, _) = batch(&cfg, 1, cfg.bct.context);
    let a = ema.sample(&obs, &mut rand::rngs::StdRng::seed_from_u64(1)).unwrap();
    assert_eq!(a.shape(), &[1, 1, 7]);
    assert!(a.to_vec_f32().unwrap().iter().all(|v| v.is_finite()));
    let _ = std::fs::remove_dir_all(&run.dir);
}

#[test]
#[ignore = "timing on the CPU; run with --ignored --nocapture"]
fn bct_cpu_timings() {
    let c = config_file("bct_tiny");
    let model = Policy::new(&c, Device::Cpu).unwrap();
    let ctx = c.bct.context;
    let (obs32, actions) = batch(&c, 32, ctx);
    let mut opt = AdamW::new(model.store().trainable(), AdamWConfig { lr: 1e-4, ..AdamWConfig::default() });
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut last = f32::NAN;
    let step = median_secs(5, || {
        let loss = model.loss(&obs32, &actions, &mut rng).unwrap();
        last = loss.item().unwrap();
        opt.step(&backward(&loss).unwrap()).unwrap();
    });
    let (obs1, _) = batch(&c, 1, ctx);
    let mut out = None;
    let sample = median_secs(9, || out = Some(model.sample(&obs1, &mut rng).unwrap()));
    println!(
        "bct_tiny: {} weights; train step (b32 x {ctx} frames x 3 views at {} px, fwd+bwd+AdamW) {step:.3} s; sample (b1, {ctx} frames) {sample:.4} s",
        model.store().num_weight_elements(),
        c.model.image_size
    );
    assert!(last.is_finite(), "loss {last}");
    assert!(out.unwrap().to_vec_f32().unwrap().iter().all(|v| v.is_finite()));
}
