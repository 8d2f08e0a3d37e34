//! Benchmarks of the `adaln` family at 256 x 267 x 128 (one DiT block's modulation and gated
//! residual at the paper's batch); CPU, and GPU on hardware (or `BENCH_GPU=1`).

use criterion::{Criterion, Throughput};
use fpvnet::ops::adaln::{adaln, gated_residual};
use fpvnet::{Device, Tensor};
use std::hint::black_box;

const B: usize = 256;
const L: usize = 267;
const D: usize = 128;

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -1.0, 1.0)
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("adaln");
    let x = Tensor::from_vec(rand(B * L * D, 1), &[B, L, D], Device::Cpu).unwrap();
    let y = Tensor::from_vec(rand(B * L * D, 2), &[B, L, D], Device::Cpu).unwrap();
    let shift = Tensor::from_vec(rand(B * D, 3), &[B, D], Device::Cpu).unwrap();
    let scale = Tensor::from_vec(rand(B * D, 4), &[B, D], Device::Cpu).unwrap();
    // Bytes: x read, y written (shift and scale are 1/L of that).
    let bytes = (B * L * D * 4) as u64;
    g.throughput(Throughput::Bytes(2 * bytes));
    g.bench_function("cpu_adaln_256x267x128", |bb| bb.iter(|| black_box(adaln(&x, &shift, &scale, 1e-6).unwrap())));
    g.throughput(Throughput::Bytes(3 * bytes));
    g.bench_function("cpu_gated_residual_256x267x128", |bb| bb.iter(|| black_box(gated_residual(&x, &scale, &y).unwrap())));
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let [xg, yg, sg, cg] = [&x, &y, &shift, &scale].map(|t| t.to_device(Device::Gpu).unwrap());
        g.throughput(Throughput::Bytes(2 * bytes));
        g.bench_function("gpu_adaln_256x267x128", |bb| {
            bb.iter(|| {
                let r = adaln(&xg, &sg, &cg, 1e-6).unwrap();
                ctx.sync().unwrap();
                black_box(r)
            })
        });
        g.throughput(Throughput::Bytes(3 * bytes));
        g.bench_function("gpu_gated_residual_256x267x128", |bb| {
            bb.iter(|| {
                let r = gated_residual(&xg, &cg, &yg).unwrap();
                ctx.sync().unwrap();
                black_box(r)
            })
        });
    }
    g.finish();
}
