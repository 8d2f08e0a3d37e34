//! Benchmarks of the `attention` kernel family, CPU and GPU, at the paper sizes
//! (B = 1 and B = 256, H = 4, L = S = 267, D = 32), and forward vs forward + backward at the
//! training sizes (B = 32, H = 4; L = 76, D = 16 and L = 267, D = 32).

use criterion::{Criterion, Throughput};
use fpvnet::ops::attention::attention;
use fpvnet::testutil::gpu_wanted;
use fpvnet::{Device, Tensor};

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -1.0, 1.0)
}


/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let (h, l, d) = (4, 267, 32);
    let mut g = c.benchmark_group("attention");
    let gpu = gpu_wanted();
    for b in [1usize, 256] {
        let n = b * h * l * d;
        let t = |seed| Tensor::from_vec(rand(n, seed), &[b, h, l, d], Device::Cpu).unwrap();
        let (q, k, v) = (t(1), t(2), t(3));
        // Elements = FLOPs: Q K^T and P V, 2 L^2 D each per (batch, head).
        g.throughput(Throughput::Elements((4 * b * h * l * l * d) as u64));
        g.bench_function(format!("cpu_b{b}_h{h}_l{l}_d{d}"), |bch| bch.iter(|| attention(&q, &k, &v, None).unwrap()));
        if gpu {
            let ctx = fpvnet::backend::gpu::context().unwrap();
            let dev = |x: &Tensor| x.to_device(Device::Gpu).unwrap();
            let (gq, gk, gv) = (dev(&q), dev(&k), dev(&v));
            g.bench_function(format!("gpu_b{b}_h{h}_l{l}_d{d}"), |bch| {
                bch.iter(|| {
                    let o = attention(&gq, &gk, &gv, None).unwrap();
                    ctx.sync().unwrap();
                    o
                })
            });
        }
    }
    // Training sizes: forward alone vs forward + backward (dq, dk, dv) for the tiny FPV-Net's
    // policy (L = 76, D = 16) and the paper's (L = 267, D = 32), B = 32, H = 4.
    for (b, l, d) in [(32usize, 76usize, 16usize), (32, 267, 32)] {
        let n = b * h * l * d;
        let t = |seed| {
            let x = Tensor::from_vec(rand(n, seed), &[b, h, l, d], Device::Cpu).unwrap();
            x.set_requires_grad(true);
            x
        };
        let (q, k, v) = (t(1), t(2), t(3));
        let w = Tensor::from_vec(rand(n, 4), &[b, h, l, d], Device::Cpu).unwrap();
        let name = format!("b{b}_h{h}_l{l}_d{d}");
        // FLOPs: forward 4 L^2 D per (batch, head); the backward recomputes P and runs four more
        // products (dV, dP, dQ, dK), 10 L^2 D.
        let (fwd, fwd_bwd) = ((4 * b * h * l * l * d) as u64, (14 * b * h * l * l * d) as u64);
        g.throughput(Throughput::Elements(fwd));
        g.bench_function(format!("cpu_fwd_{name}"), |bch| {
            bch.iter(|| fpvnet::autograd::no_grad(|| attention(&q, &k, &v, None).unwrap()))
        });
        g.throughput(Throughput::Elements(fwd_bwd));
        g.bench_function(format!("cpu_fwd_bwd_{name}"), |bch| {
            bch.iter(|| {
                let o = attention(&q, &k, &v, None).unwrap();
                fpvnet::autograd::backward_with(&o, &w).unwrap()
            })
        });
        if gpu {
            let ctx = fpvnet::backend::gpu::context().unwrap();
            let dev = |x: &Tensor| {
                let y = x.to_device(Device::Gpu).unwrap().detach();
                y.set_requires_grad(true);
                y
            };
            let (gq, gk, gv, gw) = (dev(&q), dev(&k), dev(&v), w.to_device(Device::Gpu).unwrap());
            g.throughput(Throughput::Elements(fwd));
            g.bench_function(format!("gpu_fwd_{name}"), |bch| {
                bch.iter(|| {
                    let o = fpvnet::autograd::no_grad(|| attention(&gq, &gk, &gv, None).unwrap());
                    ctx.sync().unwrap();
                    o
                })
            });
            g.throughput(Throughput::Elements(fwd_bwd));
            g.bench_function(format!("gpu_fwd_bwd_{name}"), |bch| {
                bch.iter(|| {
                    let o = attention(&gq, &gk, &gv, None).unwrap();
                    let gr = fpvnet::autograd::backward_with(&o, &gw).unwrap();
                    ctx.sync().unwrap();
                    gr
                })
            });
        }
    }
    g.finish();
}
