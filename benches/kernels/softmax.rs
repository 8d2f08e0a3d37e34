//! Benchmarks of the `softmax` family at the attention-score size 256 x 4 x 267 x 267 (rows of
//! 267), plus one head batch 1 x 4 x 267 x 267; CPU, and GPU on hardware (or `BENCH_GPU=1`).

use criterion::{Criterion, Throughput};
use fpvnet::ops::softmax::{log_softmax, softmax};
use fpvnet::{Device, Tensor};
use std::hint::black_box;

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -4.0, 4.0)
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("softmax");
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    for b in [1usize, 256] {
        let shape = [b, 4, 267, 267];
        let x = Tensor::from_vec(rand(shape.iter().product(), 9), &shape, Device::Cpu).unwrap();
        // Bytes: x read and y written once.
        g.throughput(Throughput::Bytes(2 * 4 * x.numel() as u64));
        g.bench_function(format!("cpu_{b}x4x267x267"), |bb| bb.iter(|| black_box(softmax(&x).unwrap())));
        if b == 1 {
            g.bench_function(format!("cpu_log_{b}x4x267x267"), |bb| bb.iter(|| black_box(log_softmax(&x).unwrap())));
        }
        // 292 MB per tensor at B = 256: above the 128 MiB default storage-binding limit of many
        // adapters, so the GPU case runs at B = 1 only
        if gpu_ok && b == 1 {
            let ctx = fpvnet::backend::gpu::context().unwrap();
            let xg = x.to_device(Device::Gpu).unwrap();
            g.bench_function(format!("gpu_{b}x4x267x267"), |bb| {
                bb.iter(|| {
                    let r = softmax(&xg).unwrap();
                    ctx.sync().unwrap();
                    black_box(r)
                })
            });
        }
    }
    g.finish();
}
