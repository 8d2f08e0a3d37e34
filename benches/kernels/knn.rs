//! Benchmarks of the `knn` kernel family, CPU and GPU: 256 centres x 4096 points, K = 32
//! (indices, squared distances and the gathered xyz groups), batch 1 and batch 64.

use criterion::{Criterion, Throughput};
use fpvnet::ops::knn::knn_group;
use fpvnet::{Device, Tensor};
use std::hint::black_box;

const N: usize = 4096;
const M: usize = 256;
const K: usize = 32;

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(n: usize, seed: u64) -> Vec<f32> {
    fpvnet::testutil::rand_vec(n, seed, 0.0, 1.0)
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
    // Elements: candidate distances, every centre against every point.
    for (b, p, q) in &cases {
        g.throughput(Throughput::Elements((b * M * N) as u64));
        g.bench_function(format!("cpu_{b}x256x4096_k32"), |bb| bb.iter(|| black_box(knn_group(p, q, K).unwrap())));
    }
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        for (b, p, q) in &cases {
            let (pg, qg) = (p.to_device(Device::Gpu).unwrap(), q.to_device(Device::Gpu).unwrap());
            knn_group(&pg, &qg, K).unwrap();
            ctx.sync().unwrap();
            g.throughput(Throughput::Elements((b * M * N) as u64));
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
