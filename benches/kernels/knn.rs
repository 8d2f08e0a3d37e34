//! Benchmarks of the `knn` kernel family, CPU and GPU: 256 centres x 4096 points, K = 32
//! (indices, squared distances and the gathered xyz groups), batch 1 and batch 64.

use criterion::Criterion;
use fpvnet::ops::knn::knn_group;
use fpvnet::{Device, Tensor};
use std::hint::black_box;

const N: usize = 4096;
const M: usize = 256;
const K: usize = 32;

fn rand(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect()
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("knn");
    let mut cases = Vec::new();
    for b in [1usize, 64] {
        let p = Tensor::from_vec(rand(b * N * 3, 7), &[b, N, 3], Device::Cpu).unwrap();
        let q = Tensor::from_vec(rand(b * M * 3, 11), &[b, M, 3], Device::Cpu).unwrap();
        cases.push((b, p, q));
    }
    for (b, p, q) in &cases {
        g.bench_function(format!("cpu_{b}x256x4096_k32"), |bb| bb.iter(|| black_box(knn_group(p, q, K).unwrap())));
    }
    let gpu_ok = match fpvnet::backend::gpu::context() {
        Ok(ctx) => !ctx.is_software() || std::env::var("BENCH_GPU").as_deref() == Ok("1"),
        Err(_) => false,
    };
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        for (b, p, q) in &cases {
            let (pg, qg) = (p.to_device(Device::Gpu).unwrap(), q.to_device(Device::Gpu).unwrap());
            knn_group(&pg, &qg, K).unwrap();
            ctx.sync().unwrap();
            g.bench_function(format!("gpu_{b}x256x4096_k32"), |bb| {
                bb.iter(|| {
                    let r = knn_group(&pg, &qg, K).unwrap();
                    ctx.sync().unwrap();
                    black_box(r)
                })
            });
        }
    }
    g.finish();
}
