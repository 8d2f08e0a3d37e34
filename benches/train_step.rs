//! Forward + backward + AdamW step of one DiT block (B = 32, L = 267, D = 128, 4 heads, MLP x4),
//! loss = mean(y^2). CPU always; the GPU when a hardware adapter exists or `BENCH_GPU=1`.
//! `cargo bench --bench train_step`; results go in BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use fpvnet::autograd::backward;
use fpvnet::nn::{Builder, DitBlock, ParamStore, Rng};
use fpvnet::ops::elementwise as ew;
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::{Device, Tensor};

const B: usize = 32;
const L: usize = 267;
const D: usize = 128;
const HEADS: usize = 4;

struct Setup {
    block: DitBlock,
    opt: AdamW,
    x: Tensor,
    c: Tensor,
}

fn setup(device: Device) -> Setup {
    let store = ParamStore::new();
    let block = DitBlock::new(&Builder::new(&store, device, 0).pp("block"), D, HEADS, 4).unwrap();
    // Non-zero modulation so every path carries gradient (AdaLN-Zero would zero most of them).
    let mut r = Rng::new(1);
    for p in [&block.ada_ln_modulation.weight] {
        p.set(Tensor::from_vec(r.normal_vec(p.value().numel(), 0.02), &p.shape(), device).unwrap()).unwrap();
    }
    let opt = AdamW::new(store.trainable(), AdamWConfig::default());
    let x = Tensor::from_vec(r.normal_vec(B * L * D, 1.0), &[B, L, D], device).unwrap();
    let c = Tensor::from_vec(r.normal_vec(B * D, 1.0), &[B, D], device).unwrap();
    Setup { block, opt, x, c }
}

fn step(s: &mut Setup) -> Tensor {
    let y = s.block.forward(&s.x, &s.c).unwrap();
    let n = y.numel() as f32;
    let loss = ew::mul_scalar(&ew::sum_to_shape(&ew::square(&y).unwrap(), &[1]).unwrap(), 1.0 / n).unwrap();
    let grads = backward(&loss).unwrap();
    s.opt.step(&grads).unwrap();
    loss
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("train_step_dit_block");
    let mut cpu = setup(Device::Cpu);
    g.bench_function("cpu", |b| b.iter(|| step(&mut cpu)));
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let mut gpu = setup(Device::Gpu);
        g.bench_function("gpu", |b| {
            b.iter(|| {
                let l = step(&mut gpu);
                ctx.sync().unwrap();
                l
            })
        });
    }
    g.finish();
}

criterion_group!(
    name = benches;
    config = Criterion::default().sample_size(10).warm_up_time(std::time::Duration::from_secs(1)).measurement_time(std::time::Duration::from_secs(5));
    targets = bench
);
criterion_main!(benches);
