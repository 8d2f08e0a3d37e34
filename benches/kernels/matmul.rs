//! Benchmarks of the `matmul` kernel family, CPU and GPU, at the paper size 1024^3, and the CPU
//! backend's GEMM (`cpu::sgemm`) beside `matrixmultiply::sgemm` on the policy's own shapes
//! (ids `sgemm/{own,matrixmultiply}_MxKxN`; B is a Linear's weight, read transposed).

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
    let mut g = c.benchmark_group("sgemm");
    // tiny denoiser MLP, fpv_mlp denoiser MLP and QKV, a 3x3 conv at 2x2 (batch-1 inference), a
    // 512-channel 3x3 conv at 4x4, the point MLP at batch 32.
    for (m, k, n) in [(76, 256, 64), (268, 128, 512), (268, 512, 128), (128, 1152, 4), (512, 4608, 16), (32768, 64, 128)] {
        g.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        let (a, b) = (rand(m * k, 1), rand(k * n, 2));
        let mut out = vec![0f32; m * n];
        for own in [true, false] {
            let name = format!("{}_{m}x{k}x{n}", if own { "own" } else { "matrixmultiply" });
            g.bench_function(name, |bch| {
                bch.iter(|| {
                    // SAFETY: a is m x k row-major, b holds k x n read as W^T (n x k row-major),
                    // out is m x n; nothing aliases.
                    unsafe {
                        let (pa, pb, pc) = (a.as_ptr(), b.as_ptr(), out.as_mut_ptr());
                        if own {
                            fpvnet::backend::cpu::sgemm::sgemm(m, k, n, 1.0, pa, k as isize, 1, pb, 1, k as isize, 0.0, pc, n as isize, 1)
                        } else {
                            matrixmultiply::sgemm(m, k, n, 1.0, pa, k as isize, 1, pb, 1, k as isize, 0.0, pc, n as isize, 1)
                        }
                    }
                })
            });
        }
    }
    g.finish();
}
