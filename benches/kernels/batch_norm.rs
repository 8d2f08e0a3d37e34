//! Benchmarks of the `batch_norm` kernel family, CPU and GPU, at FiLM-ResNet-18 stage-1 size
//! 3x64x32x32 and at the 128x128-input stem output 3x64x64x64.

use criterion::{Criterion, Throughput};
use std::hint::black_box;
use fpvnet::ops::batch_norm::{batch_norm, batch_norm_train};
use fpvnet::testutil::gpu_wanted;
use fpvnet::{Device, Tensor};

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(shape: &[usize], seed: u64, lo: f32) -> Tensor {
    fpvnet::testutil::rand_tensor(shape, seed, lo, lo + 1.0)
}


/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("batch_norm");
    let gpu = gpu_wanted();
    for shape in [[3usize, 64, 32, 32], [3, 64, 64, 64]] {
        let name = format!("{}x{}x{}x{}", shape[0], shape[1], shape[2], shape[3]);
        let x = rand(&shape, 1, -0.5);
        // Bytes: x read and y written once (the per-channel vectors are negligible).
        g.throughput(Throughput::Bytes(2 * 4 * shape.iter().product::<usize>() as u64));
        let (m, v, w, b) = (rand(&[64], 2, -0.5), rand(&[64], 3, 0.5), rand(&[64], 4, 0.5), rand(&[64], 5, -0.5));
        g.bench_function(format!("cpu/infer/{name}"), |bn| bn.iter(|| black_box(batch_norm(&x, &m, &v, Some(&w), Some(&b), 1e-5).unwrap())));
        g.bench_function(format!("cpu/train/{name}"), |bn| bn.iter(|| black_box(batch_norm_train(&x, Some(&w), Some(&b), 1e-5).unwrap())));
        if gpu {
            let ctx = fpvnet::backend::gpu::context().unwrap();
            let d = |t: &Tensor| t.to_device(Device::Gpu).unwrap();
            let (x, m, v, w, b) = (d(&x), d(&m), d(&v), d(&w), d(&b));
            g.bench_function(format!("gpu/infer/{name}"), |bn| {
                bn.iter(|| {
                    let y = batch_norm(&x, &m, &v, Some(&w), Some(&b), 1e-5).unwrap();
                    ctx.sync().unwrap();
                    black_box(y)
                })
            });
            g.bench_function(format!("gpu/train/{name}"), |bn| {
                bn.iter(|| {
                    let y = batch_norm_train(&x, Some(&w), Some(&b), 1e-5).unwrap();
                    ctx.sync().unwrap();
                    black_box(y)
                })
            });
        }
    }
    g.finish();
}
