//! Benchmarks of the `layout` family: the attention head permute [256, 267, 4, 32] ->
//! [256, 4, 267, 32], a token concat and a gather_rows of FPS indices (64 clouds, 4096 -> 256
//! points); CPU, and GPU on hardware (or `BENCH_GPU=1`).

use criterion::{Criterion, Throughput};
use fpvnet::ops::layout::{concat, gather_rows, permute};
use fpvnet::{Device, Tensor};
use std::hint::black_box;

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, 0.0, 1.0)
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("layout");
    let x = Tensor::from_vec(rand(256 * 267 * 128, 1), &[256, 267, 4, 32], Device::Cpu).unwrap();
    let a = Tensor::from_vec(rand(256 * 256 * 128, 2), &[256, 256, 128], Device::Cpu).unwrap();
    let b = Tensor::from_vec(rand(256 * 11 * 128, 3), &[256, 11, 128], Device::Cpu).unwrap();
    let pts = Tensor::from_vec(rand(64 * 4096 * 3, 4), &[64, 4096, 3], Device::Cpu).unwrap();
    let idx = Tensor::from_u32((0..64 * 256).map(|i| (i * 16 % 4096) as u32).collect(), &[64, 256], Device::Cpu).unwrap();
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    let run = |g: &mut criterion::BenchmarkGroup<criterion::measurement::WallTime>, dev: &str, ts: [&Tensor; 5], sync: &dyn Fn()| {
        let [x, a, b, pts, idx] = ts;
        // Bytes: each output element read once and written once.
        g.throughput(Throughput::Bytes(2 * 4 * x.numel() as u64));
        g.bench_function(format!("{dev}_permute_256x267x4x32_0213"), |bb| bb.iter(|| { let r = permute(x, &[0, 2, 1, 3]).unwrap(); sync(); black_box(r) }));
        g.throughput(Throughput::Bytes(2 * 4 * (a.numel() + b.numel()) as u64));
        g.bench_function(format!("{dev}_concat_256x(256+11)x128_axis1"), |bb| bb.iter(|| { let r = concat(&[a, b], 1).unwrap(); sync(); black_box(r) }));
        g.throughput(Throughput::Bytes(2 * 4 * 3 * idx.numel() as u64));
        g.bench_function(format!("{dev}_gather_rows_64x4096x3_to_256"), |bb| bb.iter(|| { let r = gather_rows(pts, idx).unwrap(); sync(); black_box(r) }));
    };
    run(&mut g, "cpu", [&x, &a, &b, &pts, &idx], &|| {});
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let gs: Vec<Tensor> = [&x, &a, &b, &pts, &idx].iter().map(|t| t.to_device(Device::Gpu).unwrap()).collect();
        run(&mut g, "gpu", [&gs[0], &gs[1], &gs[2], &gs[3], &gs[4]], &|| ctx.sync().unwrap());
    }
    g.finish();
}
