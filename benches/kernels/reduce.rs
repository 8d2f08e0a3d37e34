//! Benchmarks of the `reduce` family at 256 x 267 x 128 (the policy's activations): sum over the
//! last axis (contiguous rows), mean over the token axis (strided columns), max with argmax over
//! the last axis, and sum_all; CPU, and GPU on hardware (or `BENCH_GPU=1`).

use criterion::{Criterion, Throughput};
use fpvnet::ops::reduce::{max, mean, sum, sum_all};
use fpvnet::{Device, Tensor};
use std::hint::black_box;

const SHAPE: [usize; 3] = [256, 267, 128];

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -1.0, 1.0)
}

fn cases(g: &mut criterion::BenchmarkGroup<criterion::measurement::WallTime>, x: &Tensor, dev: &str, sync: &dyn Fn()) {
    g.bench_function(format!("{dev}_sum_axis2_256x267x128"), |b| b.iter(|| { let r = sum(x, 2, false).unwrap(); sync(); black_box(r) }));
    g.bench_function(format!("{dev}_mean_axis1_256x267x128"), |b| b.iter(|| { let r = mean(x, 1, false).unwrap(); sync(); black_box(r) }));
    g.bench_function(format!("{dev}_max_axis2_256x267x128"), |b| b.iter(|| { let r = max(x, 2, false).unwrap(); sync(); black_box(r) }));
    g.bench_function(format!("{dev}_sum_all_256x267x128"), |b| b.iter(|| { let r = sum_all(x).unwrap(); sync(); black_box(r) }));
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("reduce");
    let x = Tensor::from_vec(rand(SHAPE.iter().product(), 3), &SHAPE, Device::Cpu).unwrap();
    // Bytes: the input read once.
    g.throughput(Throughput::Bytes(4 * x.numel() as u64));
    cases(&mut g, &x, "cpu", &|| {});
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let xg = x.to_device(Device::Gpu).unwrap();
        cases(&mut g, &xg, "gpu", &|| ctx.sync().unwrap());
    }
    g.finish();
}
