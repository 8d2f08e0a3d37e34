//! Every fusion variant and ablation at tiny sizes: the forward pass and the sampler give finite
//! outputs of the right shapes, and a few AdamW steps on a fixed batch lower the EDM loss.

use fpvnet::autograd::{backward, no_grad};
use fpvnet::model::{CondVector, Config, FpvNet, ImageTokens, Observation, PointEncoderKind, Variant};
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};
use rand::SeedableRng;

mod common;
use common::rand;

fn tiny(variant: Variant, tokens: ImageTokens, cond: CondVector) -> Config {
    let mut c = Config::from_toml(&std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml")).unwrap(), "tiny").unwrap();
    let m = &mut c.model;
    m.num_points = 128;
    m.image_size = 32;
    m.cameras = 2;
    let f = &mut c.fpvnet;
    f.variant = variant;
    f.image_tokens = tokens;
    f.cond_vector = cond;
    f.num_groups = 16;
    f.group_size = 8;
    f.point_mlp = vec![16, 32];
    f.embed_dim = 32;
    f.blocks = 2;
    f.heads = 2;
    f.resnet_width = 4;
    c.train.lr = 1e-3;
    c.validate("tiny-test").unwrap();
    c
}


fn batch(c: &Config, b: usize) -> (Observation, Tensor) {
    let m = &c.model;
    let dev = Device::Cpu;
    let n = 200; // more points than the model keeps: exercises its own FPS down-sampling
    let obs = Observation {
        points: Some(Tensor::from_vec(rand(b * n * 6, 1, 0.5), &[b, n, 6], dev).unwrap()),
        images: Some(Tensor::from_vec(rand(b * m.cameras * 3 * m.image_size * m.image_size, 2, 1.0), &[b, m.cameras, 3, m.image_size, m.image_size], dev).unwrap()),
        lang: Tensor::from_vec(rand(b * m.text_dim, 3, 0.1), &[b, m.text_dim], dev).unwrap(),
        proprio: Tensor::from_vec(rand(b * m.proprio_dim, 4, 1.0), &[b, m.proprio_dim], dev).unwrap(),
        goal: None,
    };
    let actions = Tensor::from_vec(rand(b * m.horizon * m.action_dim, 5, 1.0), &[b, m.horizon, m.action_dim], dev).unwrap();
    (obs, actions)
}

fn all_configs() -> Vec<(String, Config)> {
    let mut v = Vec::new();
    for variant in [Variant::PcOnly, Variant::RgbOnly, Variant::Concat, Variant::CondOnPc, Variant::CondOnRgb] {
        v.push((format!("{variant:?}"), tiny(variant, ImageTokens::Local8x8, CondVector::Cls)));
    }
    for tokens in [ImageTokens::Global, ImageTokens::Local4x4] {
        v.push((format!("CondOnRgb/{tokens:?}"), tiny(Variant::CondOnRgb, tokens, CondVector::Cls)));
    }
    v.push(("CondOnRgb/Maxpool".into(), tiny(Variant::CondOnRgb, ImageTokens::Local8x8, CondVector::Maxpool)));
    v.push(("CondOnRgb/Sugar".into(), tiny_sugar(Variant::CondOnRgb)));
    let mut film = tiny(Variant::CondOnRgb, ImageTokens::Local8x8, CondVector::Cls);
    film.fpvnet.point_lang_film = true;
    v.push(("CondOnRgb/PointLangFilm".into(), film));
    for variant in [Variant::CondOnPc, Variant::Concat] {
        let mut lc = tiny(variant, ImageTokens::Local8x8, CondVector::Cls);
        lc.fpvnet.lang_cond = true;
        v.push((format!("{variant:?}/LangCond"), lc));
    }
    v
}

/// The tiny model with a 2-block, 32-wide SUGAR point encoder.
fn tiny_sugar(variant: Variant) -> Config {
    let mut c = tiny(variant, ImageTokens::Local4x4, CondVector::Cls);
    let f = &mut c.fpvnet;
    f.point_encoder = PointEncoderKind::Sugar;
    f.sugar_layers = 2;
    f.sugar_width = 32;
    f.sugar_heads = 2;
    c.validate("tiny-sugar").unwrap();
    c
}

#[test]
fn every_variant_samples_finite_chunks() {
    for (name, c) in all_configs() {
        let model = FpvNet::new(&c, Device::Cpu).unwrap();
        let (obs, _) = batch(&c, 2);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let out = model.sample(&obs, &mut rng).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(out.shape(), &[2, c.model.horizon, c.model.action_dim], "{name}");
        let v = out.to_vec_f32().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{name}: non-finite sample");
    }
}

#[test]
fn every_variant_trains_and_its_loss_falls() {
    for (name, c) in all_configs() {
        let model = FpvNet::new(&c, Device::Cpu).unwrap();
        let (obs, actions) = batch(&c, 4);
        let mut opt = AdamW::new(model.store.trainable(), AdamWConfig { lr: 2e-3, weight_decay: 0.0, ..AdamWConfig::default() });
        // A fixed noise draw each step isolates the optimisation from the loss's sampling noise.
        let loss_at = |model: &FpvNet| {
            let mut rng = rand::rngs::StdRng::seed_from_u64(7);
            model.loss(&obs, &actions, &mut rng).unwrap()
        };
        let first = no_grad(|| loss_at(&model)).item().unwrap();
        for _ in 0..30 {
            let loss = loss_at(&model);
            let g = backward(&loss).unwrap_or_else(|e| panic!("{name}: backward: {e}"));
            opt.step(&g).unwrap();
        }
        let last = no_grad(|| loss_at(&model)).item().unwrap();
        eprintln!("{name}: loss {first:.4} -> {last:.4}");
        assert!(last.is_finite() && last < 0.8 * first, "{name}: loss did not fall enough: {first} -> {last}");
    }
}

#[test]
fn sugar_config_builds_the_sugar_encoder() {
    // Not the MLP encoder under a SUGAR config: the parameters are the transformer's.
    let model = FpvNet::new(&tiny_sugar(Variant::PcOnly), Device::Cpu).unwrap();
    assert!(model.store.get("point_encoder.blocks.1.attn.qkv.weight").is_some());
    assert!(model.store.get("point_encoder.encoder.second_conv.1.running_var").is_some());
    assert!(model.store.all().iter().all(|p| !p.name().starts_with("point_encoder.psi")));
}

/// `n` AdamW steps (lr 1e-3, no weight decay, noise seed 1) of `m` on one batch.
fn train_steps(m: &FpvNet, obs: &Observation, actions: &Tensor, n: usize) {
    let mut opt = AdamW::new(m.store.trainable(), AdamWConfig { lr: 1e-3, weight_decay: 0.0, ..AdamWConfig::default() });
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    for _ in 0..n {
        opt.step(&backward(&m.loss(obs, actions, &mut rng).unwrap()).unwrap()).unwrap();
    }
}

/// Parameter `name` of `m` holds a non-zero value and only finite ones (a zero-initialised
/// parameter the loss reached).
fn assert_moved(m: &FpvNet, name: &str) {
    let w = m.store.get(name).unwrap().value().to_vec_f32().unwrap();
    assert!(w.iter().any(|x| *x != 0.0) && w.iter().all(|x| x.is_finite()), "{name} did not move");
}

#[test]
fn point_lang_film_starts_as_the_identity_and_learns() {
    let plain = tiny(Variant::CondOnRgb, ImageTokens::Local8x8, CondVector::Cls);
    let mut c = plain.clone();
    c.fpvnet.point_lang_film = true;
    // Off: not in a saved config (so existing configs and study fingerprints are unchanged).
    assert!(!plain.to_toml().contains("point_lang_film"));
    assert!(c.to_toml().contains("point_lang_film = true"));
    let (a, b) = (FpvNet::new(&plain, Device::Cpu).unwrap(), FpvNet::new(&c, Device::Cpu).unwrap());
    assert!(a.store.get("point_film.weight").is_none());
    assert!(b.store.get("point_film.weight").is_some());
    // Zero-initialised and built last: the same context and condition as without it, bit for bit.
    let (obs, actions) = batch(&c, 2);
    let (ca, _) = no_grad(|| a.encode(&obs, false)).unwrap();
    let (cb, _) = no_grad(|| b.encode(&obs, false)).unwrap();
    assert_eq!(ca.to_vec_f32().unwrap(), cb.to_vec_f32().unwrap());
    // The loss reaches its weights (from the second step: the zero-initialised action head
    // passes no gradient to anything before it at the first).
    train_steps(&b, &obs, &actions, 3);
    assert_moved(&b, "point_film.weight");
    // Only where there are point tokens.
    let mut bad = tiny(Variant::RgbOnly, ImageTokens::Local8x8, CondVector::Cls);
    bad.fpvnet.point_lang_film = true;
    let e = bad.validate("bad").unwrap_err().to_string();
    assert!(e.contains("point_lang_film") && e.contains("rgb_only"), "{e}");
}

#[test]
fn lang_cond_starts_as_the_identity_and_learns() {
    // A variant with a condition vector and one without: the language term adds to the first
    // and becomes the second's only condition.
    for variant in [Variant::CondOnPc, Variant::Concat] {
        let plain = tiny(variant, ImageTokens::Local8x8, CondVector::Cls);
        let mut c = plain.clone();
        c.fpvnet.lang_cond = true;
        assert!(!plain.to_toml().contains("lang_cond"));
        assert!(c.to_toml().contains("lang_cond = true"));
        let (a, b) = (FpvNet::new(&plain, Device::Cpu).unwrap(), FpvNet::new(&c, Device::Cpu).unwrap());
        assert!(a.store.get("lang_cond.weight").is_none());
        assert!(b.store.get("lang_cond.weight").is_some());
        // Zero-initialised and built last: the same context as without it, and the same
        // condition (zeros where the plain variant has none), bit for bit.
        let (obs, actions) = batch(&c, 2);
        let (ca, qa) = no_grad(|| a.encode(&obs, false)).unwrap();
        let (cb, qb) = no_grad(|| b.encode(&obs, false)).unwrap();
        assert_eq!(ca.to_vec_f32().unwrap(), cb.to_vec_f32().unwrap());
        let qb = qb.expect("lang_cond gives every variant a condition").to_vec_f32().unwrap();
        match qa {
            Some(qa) => assert_eq!(qa.to_vec_f32().unwrap(), qb, "{variant:?}"),
            None => assert!(qb.iter().all(|x| *x == 0.0), "{variant:?}: {qb:?}"),
        }
        // The same samples from the same noise at initialisation.
        let sa = a.sample(&obs, &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap().to_vec_f32().unwrap();
        let sb = b.sample(&obs, &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap().to_vec_f32().unwrap();
        assert_eq!(sa, sb, "{variant:?}");
        train_steps(&b, &obs, &actions, 3);
        assert_moved(&b, "lang_cond.weight");
    }
}

#[test]
fn aux_goal_adds_its_weighted_error_and_the_head_learns_the_goal() {
    let plain = tiny(Variant::CondOnPc, ImageTokens::Local8x8, CondVector::Cls);
    let mut c = plain.clone();
    c.fpvnet.aux_goal = 0.5;
    assert!(!plain.to_toml().contains("aux_goal"));
    assert!(c.to_toml().contains("aux_goal = 0.5"));
    let (a, b) = (FpvNet::new(&plain, Device::Cpu).unwrap(), FpvNet::new(&c, Device::Cpu).unwrap());
    assert!(a.store.get("goal_head.0.weight").is_none() && b.store.get("goal_head.2.weight").is_some());
    // Goals for 3 samples: the third has weight 0 (a policy-driven episode).
    let (mut obs, actions) = batch(&c, 3);
    let goal = vec![0.5, -1.0, 0.25, 1.0, -0.5, 1.0, 0.0, 1.0, 9.0, 9.0, 9.0, 0.0];
    obs.goal = Some(Tensor::from_vec(goal.clone(), &[3, 4], Device::Cpu).unwrap());
    // Built last: the EDM part of the loss is the plain model's, bit for bit; the total adds
    // 0.5 times the weighted mean squared error of the head's prediction.
    let loss = |m: &FpvNet| no_grad(|| m.loss(&obs, &actions, &mut rand::rngs::StdRng::seed_from_u64(7))).unwrap().item().unwrap();
    let (la, lb) = (loss(&a), loss(&b));
    let (ctx, cond) = no_grad(|| b.encode(&obs, true)).unwrap();
    let pred = no_grad(|| b.goal_prediction(&ctx, cond.as_ref())).unwrap().to_vec_f32().unwrap();
    assert_eq!(pred.len(), 9);
    let err: f32 = (0..2).map(|i| (0..3).map(|k| (pred[3 * i + k] - goal[4 * i + k]).powi(2)).sum::<f32>()).sum::<f32>() / 9.0;
    assert!((lb - (la + 0.5 * err)).abs() < 1e-5 * (1.0 + lb.abs()), "{lb} vs {la} + 0.5 * {err}");
    // A model with aux_goal needs the goals; the others ignore them.
    let mut no_goal = obs.clone();
    no_goal.goal = None;
    let e = b.loss(&no_goal, &actions, &mut rand::rngs::StdRng::seed_from_u64(7)).err().expect("goals required").to_string();
    assert!(e.contains("aux_goal"), "{e}");
    assert!(a.loss(&no_goal, &actions, &mut rand::rngs::StdRng::seed_from_u64(7)).is_ok());
    // Training lowers the head's error (the weight-0 sample is not fitted).
    let goal_err = |m: &FpvNet| {
        no_grad(|| {
            let (ctx, cond) = m.encode(&obs, true)?;
            m.goal_loss(&ctx, cond.as_ref(), obs.goal.as_ref().unwrap())
        })
        .unwrap()
        .item()
        .unwrap()
    };
    let before = goal_err(&b);
    train_steps(&b, &obs, &actions, 20);
    let after = goal_err(&b);
    assert!(after < 0.5 * before, "goal error {before} -> {after}");
    // Only variants with a condition vector; a negative weight is refused.
    let mut bad = tiny(Variant::Concat, ImageTokens::Local8x8, CondVector::Cls);
    bad.fpvnet.aux_goal = 1.0;
    assert!(bad.validate("bad").unwrap_err().to_string().contains("aux_goal"));
    let mut neg = plain.clone();
    neg.fpvnet.aux_goal = -1.0;
    assert!(neg.validate("neg").unwrap_err().to_string().contains("aux_goal"));
}

#[test]
fn lang_guidance_combines_the_instructed_and_the_null_denoiser() {
    let plain = tiny(Variant::CondOnPc, ImageTokens::Local8x8, CondVector::Cls);
    let mut c = plain.clone();
    c.fpvnet.lang_dropout = 0.5;
    // Defaults are absent from saved configs (existing fingerprints unchanged); set, they round trip.
    let t = plain.to_toml();
    assert!(!t.contains("lang_dropout") && !t.contains("lang_guidance"), "{t}");
    assert!(c.to_toml().contains("lang_dropout = 0.5"));
    assert_eq!(Config::from_toml(&c.to_toml(), "c").unwrap().fpvnet.lang_dropout, 0.5);
    let (obs, actions) = batch(&c, 2);
    // Some samples train on the null instruction: the loss differs from the plain model's (same
    // weights, same noise) and stays finite.
    let (a, b) = (FpvNet::new(&plain, Device::Cpu).unwrap(), FpvNet::new(&c, Device::Cpu).unwrap());
    let la = a.loss(&obs, &actions, &mut rand::rngs::StdRng::seed_from_u64(5)).unwrap().to_vec_f32().unwrap()[0];
    let lb = b.loss(&obs, &actions, &mut rand::rngs::StdRng::seed_from_u64(5)).unwrap().to_vec_f32().unwrap()[0];
    assert!(la.is_finite() && lb.is_finite() && la != lb, "{la} {lb}");
    // Train a few steps so that the instruction changes the output, then check the guidance
    // formula at w = 0 (the null instruction's samples exactly) and w = 1 (the plain sampler).
    train_steps(&b, &obs, &actions, 4);
    let mut b = b;
    let draw = |m: &FpvNet, o: &Observation| m.sample(o, &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap().to_vec_f32().unwrap();
    let null = Observation { lang: Tensor::zeros(obs.lang.shape(), Device::Cpu).unwrap(), ..obs.clone() };
    let (cond, uncond) = (draw(&b, &obs), draw(&b, &null));
    assert_ne!(cond, uncond, "the instruction does not change the samples: the check below would be empty");
    b.set_lang_guidance(0.0).unwrap();
    assert_eq!(draw(&b, &obs), uncond);
    b.set_lang_guidance(2.0).unwrap();
    let g2 = draw(&b, &obs);
    assert!(g2.iter().all(|x| x.is_finite()) && g2 != cond && g2 != uncond);
    b.set_lang_guidance(1.0).unwrap();
    assert_eq!(draw(&b, &obs), cond);
    // Refused: guidance without a null-instruction model, a negative weight, dropout 1.
    let mut p = FpvNet::new(&plain, Device::Cpu).unwrap();
    let e = p.set_lang_guidance(2.0).unwrap_err().to_string();
    assert!(e.contains("lang_dropout") && e.contains("lang_guidance = 2"), "{e}");
    assert!(b.set_lang_guidance(-1.0).unwrap_err().to_string().contains("lang_guidance"));
    let mut bad = plain.clone();
    bad.fpvnet.lang_dropout = 1.0;
    assert!(bad.validate("bad").unwrap_err().to_string().contains("lang_dropout must be in [0, 1)"));
}

#[test]
fn an_ensemble_averages_its_members_denoisers() {
    use fpvnet::model::Policy;
    let c = tiny(Variant::CondOnPc, ImageTokens::Local8x8, CondVector::Cls);
    let mut c2 = c.clone();
    c2.train.seed = 7;
    let (obs, actions) = batch(&c, 2);
    // The action head starts at zero (every untrained model denoises alike): train each first.
    let trained = |cfg: &Config| {
        let m = FpvNet::new(cfg, Device::Cpu).unwrap();
        train_steps(&m, &obs, &actions, 3);
        m
    };
    let draw = |p: &Policy| p.sample(&obs, &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap().to_vec_f32().unwrap();
    let alone = draw(&Policy::from(trained(&c)));
    let other = draw(&Policy::from(trained(&c2)));
    assert_ne!(alone, other, "the two members sample alike: the checks below would be empty");
    // One member is that member; two identical members sample exactly as one.
    let one = Policy::ensemble(vec![Policy::from(trained(&c))]).unwrap();
    assert!(matches!(one, Policy::FpvNet(_)));
    assert_eq!(draw(&one), alone);
    let twins = Policy::ensemble(vec![Policy::from(trained(&c)), Policy::from(trained(&c))]).unwrap();
    assert!(matches!(twins, Policy::Ensemble(_)));
    assert_eq!(draw(&twins), alone);
    // Two different members give a third chunk, finite.
    let pair = Policy::ensemble(vec![Policy::from(trained(&c)), Policy::from(trained(&c2))]).unwrap();
    let mixed = draw(&pair);
    assert!(mixed.iter().all(|x| x.is_finite()) && mixed != alone && mixed != other);
    // It only samples; members of another interface are refused by name.
    assert!(pair.loss(&obs, &actions, &mut rand::rngs::StdRng::seed_from_u64(1)).unwrap_err().to_string().contains("only samples"));
    let mut longer = c.clone();
    longer.model.horizon = c.model.horizon + 2;
    let e = Policy::ensemble(vec![Policy::from(trained(&c)), Policy::from(FpvNet::new(&longer, Device::Cpu).unwrap())]).err().expect("refused").to_string();
    assert!(e.contains("member 1") && e.contains("[model]"), "{e}");
    assert!(Policy::ensemble(vec![]).err().expect("refused").to_string().contains("at least one member"));
}

#[test]
fn image_views_reads_only_the_named_views() {
    let mut c = tiny(Variant::CondOnPc, ImageTokens::Local8x8, CondVector::Cls);
    assert!(!c.to_toml().contains("image_views"), "the default is absent from saved configs");
    c.fpvnet.image_views = Some(vec![1]);
    c.validate("views").unwrap();
    assert!(Config::from_toml(&c.to_toml(), "c").unwrap().fpvnet.image_views == Some(vec![1]));
    let model = FpvNet::new(&c, Device::Cpu).unwrap();
    // One FiLM-ResNet, named by the stored view it reads.
    let names: Vec<String> = model.store.all().iter().map(|p| p.name().to_string()).collect();
    assert!(names.iter().any(|n| n.starts_with("image_encoder.views.1.")), "{names:?}");
    assert!(!names.iter().any(|n| n.starts_with("image_encoder.views.0.")), "{names:?}");
    let (obs, actions) = batch(&c, 2);
    // AdaLN-zero blocks ignore the context at initialisation: train a few steps first.
    train_steps(&model, &obs, &actions, 4);
    let draw = |o: &Observation| model.sample(o, &mut rand::rngs::StdRng::seed_from_u64(3)).unwrap().to_vec_f32().unwrap();
    let base = draw(&obs);
    // Changing view 0 changes nothing; changing view 1 changes the samples.
    let m = &c.model;
    let per_view = 3 * m.image_size * m.image_size;
    let with_view = |v: usize| {
        let mut px = obs.images.as_ref().unwrap().to_vec_f32().unwrap();
        for b in 0..2 {
            let at = (b * m.cameras + v) * per_view;
            for x in &mut px[at..at + per_view] {
                *x = -*x + 0.3;
            }
        }
        Observation { images: Some(Tensor::from_vec(px, obs.images.as_ref().unwrap().shape(), Device::Cpu).unwrap()), ..obs.clone() }
    };
    assert_eq!(draw(&with_view(0)), base);
    assert_ne!(draw(&with_view(1)), base);
    // Out of range, repeated, unordered or empty lists are refused with what was found.
    for bad in [vec![2], vec![1, 1], vec![1, 0], vec![]] {
        let mut b = c.clone();
        b.fpvnet.image_views = Some(bad.clone());
        let e = b.validate("bad").unwrap_err().to_string();
        assert!(e.contains("fpvnet.image_views") && e.contains(&format!("{bad:?}")), "{e}");
    }
}
