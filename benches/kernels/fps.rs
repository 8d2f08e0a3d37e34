//! Benchmarks of the `fps` kernel family, CPU and GPU: 1x4096->256 and 64x4096->256, against a
//! naive scalar loop measured in the same run (the "3x faster than naive" target).

use criterion::{Criterion, Throughput};
use fpvnet::ops::fps::fps;
use fpvnet::{Device, Tensor};
use std::hint::black_box;

const N: usize = 4096;
const M: usize = 256;

/// `b` clouds of N points uniform in the unit cube (seeded, `fpvnet::testutil`).
fn cloud(b: usize) -> Vec<f32> {
    let mut r = fpvnet::testutil::Rng::from_state(0x2545_F491_4F6C_DD1D);
    (0..b * N * 3).map(|_| r.unit()).collect()
}

/// The textbook loop: AoS points, one scalar pass per sample (what a first implementation does).
fn naive(points: &[f32], n: usize, m: usize) -> Vec<u32> {
    let mut dist = vec![f32::MAX; n];
    let mut out = Vec::with_capacity(m);
    let mut cur = 0usize;
    out.push(0u32);
    for _ in 1..m {
        let (cx, cy, cz) = (points[cur * 3], points[cur * 3 + 1], points[cur * 3 + 2]);
        let (mut best, mut besti) = (-1.0f32, 0usize);
        for i in 0..n {
            let dx = points[i * 3] - cx;
            let dy = points[i * 3 + 1] - cy;
            let dz = points[i * 3 + 2] - cz;
            let d = (dx * dx + dy * dy + dz * dz).min(dist[i]);
            dist[i] = d;
            if d > best {
                best = d;
                besti = i;
            }
        }
        cur = besti;
        out.push(cur as u32);
    }
    out
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("fps");
    let one = cloud(1);
    // The naive loop must agree with the op on distinct random points, or the ratio means nothing.
    let t1 = Tensor::from_vec(one.clone(), &[1, N, 3], Device::Cpu).unwrap();
    assert_eq!(naive(&one, N, M), fps(&t1, M, None).unwrap().to_vec_u32().unwrap());
    // Elements: point-distance updates, N per sample per cloud.
    g.throughput(Throughput::Elements((N * M) as u64));
    g.bench_function("cpu_naive_1x4096_256", |b| b.iter(|| black_box(naive(black_box(&one), N, M))));
    g.bench_function("cpu_1x4096_256", |b| b.iter(|| black_box(fps(&t1, M, None).unwrap())));
    let t64 = Tensor::from_vec(cloud(64), &[64, N, 3], Device::Cpu).unwrap();
    g.throughput(Throughput::Elements((64 * N * M) as u64));
    g.bench_function("cpu_64x4096_256", |b| b.iter(|| black_box(fps(&t64, M, None).unwrap())));
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        for (name, t) in [("gpu_1x4096_256", &t1), ("gpu_64x4096_256", &t64)] {
            g.throughput(Throughput::Elements((t.shape()[0] * N * M) as u64));
            let tg = t.to_device(Device::Gpu).unwrap();
            // Warm the pipeline cache outside the timing.
            fps(&tg, M, None).unwrap();
            ctx.sync().unwrap();
            g.bench_function(name, |b| {
                b.iter(|| {
                    let r = fps(&tg, M, None).unwrap();
                    ctx.sync().unwrap();
                    black_box(r)
                })
            });
        }
    }
    g.finish();
}
