//! Benchmarks of the `layer_norm` kernel family at the policy's size, 256 x 267 tokens x 128
//! (target on the CPU: <= 0.5x torch CPU's 11.4 ms, i.e. <= 5.7 ms), CPU and GPU.

use criterion::{Criterion, Throughput};
use fpvnet::ops::layer_norm::{layer_norm, rms_norm};
use fpvnet::{Device, Tensor};
use std::hint::black_box;

const SHAPE: [usize; 3] = [256, 267, 128];

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -1.0, 1.0)
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("layer_norm");
    let n: usize = SHAPE.iter().product();
    let x = Tensor::from_vec(rand(n, 3), &SHAPE, Device::Cpu).unwrap();
    let w = Tensor::from_vec(rand(128, 5), &[128], Device::Cpu).unwrap();
    let b = Tensor::from_vec(rand(128, 6), &[128], Device::Cpu).unwrap();
    // Bytes: x read and y written once.
    g.throughput(Throughput::Bytes(2 * 4 * n as u64));
    g.bench_function("cpu_256x267x128_affine", |bb| bb.iter(|| black_box(layer_norm(&x, Some(&w), Some(&b), 1e-5).unwrap())));
    g.bench_function("cpu_256x267x128_plain", |bb| bb.iter(|| black_box(layer_norm(&x, None, None, 1e-5).unwrap())));
    g.bench_function("cpu_256x267x128_rms", |bb| bb.iter(|| black_box(rms_norm(&x, Some(&w), 1e-5).unwrap())));
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let (xg, wg, bg) = (x.to_device(Device::Gpu).unwrap(), w.to_device(Device::Gpu).unwrap(), b.to_device(Device::Gpu).unwrap());
        layer_norm(&xg, Some(&wg), Some(&bg), 1e-5).unwrap();
        ctx.sync().unwrap();
        g.bench_function("gpu_256x267x128_affine", |bb| {
            bb.iter(|| {
                let r = layer_norm(&xg, Some(&wg), Some(&bg), 1e-5).unwrap();
                ctx.sync().unwrap();
                black_box(r)
            })
        });
    }
    g.finish();
}
