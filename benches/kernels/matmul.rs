//! Benchmarks of the `matmul` kernel family, CPU and GPU, at the paper size 1024^3.

use criterion::{Criterion, Throughput};
use fpvnet::ops::matmul::matmul;
use fpvnet::{Device, Tensor};

fn rand(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// Whether to time the GPU: a hardware adapter, or BENCH_GPU=1 (lavapipe is 50-75x slower).
fn gpu_wanted() -> bool {
    match fpvnet::backend::gpu::context() {
        Ok(ctx) => !ctx.is_software() || std::env::var("BENCH_GPU").as_deref() == Ok("1"),
        Err(_) => false,
    }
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
