//! Policy benchmarks (criterion): inference latency for one observation (encoders + 4 DDIM
//! steps) for the `tiny` and paper-size `fpv_mlp` configs, and the training step (forward,
//! backward, AdamW) of `tiny` at batch 32 and `fpv_mlp` at batch 8, on the CPU (and a hardware GPU when one exists, or
//! BENCH_GPU=1 for a software adapter). The point-only variant of `tiny` is timed too, to show
//! what the image encoder costs.

use criterion::{criterion_group, criterion_main, Criterion};
use fpvnet::autograd::backward;
use fpvnet::model::{Config, Observation, Policy, Variant};
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};
use rand::SeedableRng;
use std::time::Duration;

fn load(name: &str) -> Config {
    // FPV_REPO_ROOT: the bench binary copied to another machine (scripts/gpu_check.sh --bundle).
    let root = std::env::var("FPV_REPO_ROOT").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    Config::load(std::path::Path::new(&format!("{root}/configs/{name}.toml"))).unwrap()
}

fn obs(c: &Config, b: usize, dev: Device) -> (Observation, Tensor) {
    Observation::synthetic(c, b, dev).unwrap()
}

fn devices() -> Vec<Device> {
    let mut v = vec![Device::Cpu];
    if fpvnet::testutil::gpu_wanted() {
        v.push(Device::Gpu);
    }
    v
}

fn sync(dev: Device) {
    if dev == Device::Gpu {
        fpvnet::backend::gpu::context().unwrap().sync().unwrap();
    }
}

/// The pool the timed calls run on: `fpv train` runs its loop on a rayon worker
/// (`backend::cpu::on_pool`) and `fpv eval` its episodes, so the benches do too (one hand-off per
/// iteration instead of one per op).
fn pool() -> rayon::ThreadPool {
    fpvnet::backend::cpu::worker_pool().unwrap()
}

fn inference(c: &mut Criterion) {
    let pool = pool();
    let mut g = c.benchmark_group("policy_inference");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for dev in devices() {
        for name in ["tiny", "fpv_mlp"] {
            let cfg = load(name);
            let model = Policy::new(&cfg, dev).unwrap();
            let (o, _) = obs(&cfg, 1, dev);
            let mut rng = rand::rngs::StdRng::seed_from_u64(0);
            g.bench_function(format!("{name}/{dev:?}/b1_4ddim"), |bch| {
                bch.iter(|| {
                    pool.install(|| {
                        let a = model.sample(&o, &mut rng).unwrap();
                        sync(dev);
                        a
                    })
                })
            });
        }
    }
    g.finish();
}

fn train_step(c: &mut Criterion) {
    let pool = pool();
    let mut g = c.benchmark_group("policy_train_step");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(5));
    for dev in devices() {
        // `make bench-vs-torch` compares these ids with benches/reference/fpvnet_torch.py.
        for (label, name, variant, b) in
            [("tiny", "tiny", Variant::CondOnRgb, 32), ("tiny_pc_only", "tiny", Variant::PcOnly, 32), ("fpv_mlp", "fpv_mlp", Variant::CondOnRgb, 8)]
        {
            let mut cfg = load(name);
            cfg.fpvnet.variant = variant;
            let model = Policy::new(&cfg, dev).unwrap();
            let (o, a) = obs(&cfg, b, dev);
            let mut opt = AdamW::new(model.store().trainable(), AdamWConfig { lr: 1e-4, ..AdamWConfig::default() });
            let mut rng = rand::rngs::StdRng::seed_from_u64(0);
            g.bench_function(format!("{label}/{dev:?}/b{b}"), |bch| {
                bch.iter(|| {
                    pool.install(|| {
                        let loss = model.loss(&o, &a, &mut rng).unwrap();
                        let grads = backward(&loss).unwrap();
                        opt.step(&grads).unwrap();
                        sync(dev);
                    })
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, inference, train_step);
criterion_main!(benches);
