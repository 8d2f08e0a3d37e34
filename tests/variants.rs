//! Every fusion variant and ablation at tiny sizes: the forward pass and the sampler give finite
//! outputs of the right shapes, and a few AdamW steps on a fixed batch lower the EDM loss.

use fpvnet::autograd::{backward, no_grad};
use fpvnet::model::{CondVector, Config, FpvNet, ImageTokens, Observation, Variant};
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};
use rand::SeedableRng;

fn tiny(variant: Variant, tokens: ImageTokens, cond: CondVector) -> Config {
    let mut c = Config::from_toml(&std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml")).unwrap(), "tiny").unwrap();
    let m = &mut c.model;
    m.variant = variant;
    m.image_tokens = tokens;
    m.cond_vector = cond;
    m.num_points = 128;
    m.num_groups = 16;
    m.group_size = 8;
    m.point_mlp = vec![16, 32];
    m.embed_dim = 32;
    m.blocks = 2;
    m.heads = 2;
    m.image_size = 32;
    m.resnet_width = 4;
    m.cameras = 2;
    c.train.lr = 1e-3;
    c.validate("tiny-test").unwrap();
    c
}

fn rand(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            scale * (((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0)
        })
        .collect()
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
    v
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
fn sugar_encoder_is_refused_until_it_exists() {
    let mut c = tiny(Variant::CondOnRgb, ImageTokens::Local4x4, CondVector::Cls);
    c.model.point_encoder = fpvnet::model::PointEncoderKind::Sugar;
    let e = FpvNet::new(&c, Device::Cpu).err().expect("a SUGAR config must not build the MLP encoder silently").to_string();
    assert!(e.contains("SUGAR") && e.contains("mlp"), "{e}");
}
