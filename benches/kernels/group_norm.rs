//! Benchmarks of the `group_norm` kernel family, CPU and GPU, at FiLM-ResNet-18 stage-1 size
//! 3x64x32x32 with 32 groups (the usual GroupNorm-ResNet setting).

use criterion::{Criterion, Throughput};
use std::hint::black_box;
use fpvnet::ops::group_norm::group_norm;
use fpvnet::testutil::gpu_wanted;
use fpvnet::{Device, Tensor};

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(shape: &[usize], seed: u64) -> Tensor {
    fpvnet::testutil::rand_tensor(shape, seed, -0.5, 0.5)
}


/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("group_norm");
    let x = rand(&[3, 64, 32, 32], 1);
    let (w, b) = (rand(&[64], 2), rand(&[64], 3));
    // Bytes: x read and y written once.
    g.throughput(Throughput::Bytes(2 * 4 * 3 * 64 * 32 * 32));
    g.bench_function("cpu/3x64x32x32_g32", |bn| bn.iter(|| black_box(group_norm(&x, 32, Some(&w), Some(&b), 1e-5).unwrap())));
    if gpu_wanted() {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let d = |t: &Tensor| t.to_device(Device::Gpu).unwrap();
        let (x, w, b) = (d(&x), d(&w), d(&b));
        g.bench_function("gpu/3x64x32x32_g32", |bn| {
            bn.iter(|| {
                let y = group_norm(&x, 32, Some(&w), Some(&b), 1e-5).unwrap();
                ctx.sync().unwrap();
                black_box(y)
            })
        });
    }
    g.finish();
}
