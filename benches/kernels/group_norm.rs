//! Benchmarks of the `group_norm` kernel family, CPU and GPU, at FiLM-ResNet-18 stage-1 size
//! 3x64x32x32 with 32 groups (the usual GroupNorm-ResNet setting).

use criterion::Criterion;
use std::hint::black_box;
use fpvnet::ops::group_norm::group_norm;
use fpvnet::{Device, Tensor};

fn rand(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let v = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect();
    Tensor::from_vec(v, shape, Device::Cpu).unwrap()
}

/// Whether to time the GPU: a hardware adapter, or `BENCH_GPU=1` for a software one.
fn gpu_wanted() -> bool {
    match fpvnet::backend::gpu::context() {
        Ok(ctx) => !ctx.is_software() || std::env::var("BENCH_GPU").as_deref() == Ok("1"),
        Err(_) => false,
    }
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("group_norm");
    let x = rand(&[3, 64, 32, 32], 1);
    let (w, b) = (rand(&[64], 2), rand(&[64], 3));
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
