//! Benchmarks of the `matmul` kernel family, CPU and GPU, at the paper size 1024^3.

use criterion::{Criterion, Throughput};
use fpvnet::ops::matmul::matmul;
use fpvnet::testutil::gpu_wanted;
use fpvnet::{Device, Tensor};

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, -1.0, 1.0)
}


/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let n = 1024;
    let mut g = c.benchmark_group("matmul");
    // Throughput in "elements" = flops, so criterion's report reads as FLOP/s.
    g.throughput(Throughput::Elements(2 * (n * n * n) as u64));
    let a = Tensor::from_vec(rand(n * n, 1), &[n, n], Device::Cpu).unwrap();
    let b = Tensor::from_vec(rand(n * n, 2), &[n, n], Device::Cpu).unwrap();
    g.bench_function("cpu_1024x1024x1024", |bch| bch.iter(|| matmul(&a, &b).unwrap()));
    if gpu_wanted() {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let (ga, gb) = (a.to_device(Device::Gpu).unwrap(), b.to_device(Device::Gpu).unwrap());
        g.bench_function("gpu_1024x1024x1024", |bch| {
            bch.iter(|| {
                let c = matmul(&ga, &gb).unwrap();
                ctx.sync().unwrap();
                c
            })
        });
    }
    g.finish();
}
