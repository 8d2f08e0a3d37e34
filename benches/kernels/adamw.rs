//! Benchmarks of the `adamw` kernel family (fused AdamW step over 1M parameters), CPU and GPU.

use criterion::{Criterion, Throughput};
use fpvnet::ops::adamw::{adamw_step, AdamWStep};
use fpvnet::{Device, Tensor};

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let n = 1 << 20;
    let h = AdamWStep::new(1e-4, 0.9, 0.999, 1e-8, 0.05, 10);
    let mk = |seed: u32, d: Device| Tensor::from_vec((0..n).map(|i| ((i as u32 ^ seed) % 997) as f32 * 1e-3).collect(), &[n], d).unwrap();
    let mut g = c.benchmark_group("adamw");
    // Bytes: p, g, m, v read and p, m, v written once each.
    g.throughput(Throughput::Bytes(7 * 4 * n as u64));
    let (p, gr, m, v) = (mk(1, Device::Cpu), mk(2, Device::Cpu), mk(3, Device::Cpu), mk(4, Device::Cpu));
    g.bench_function("cpu_1M", |b| b.iter(|| adamw_step(&p, &gr, &m, &v, None, &h).unwrap()));
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        let (p, gr, m, v) = (mk(1, Device::Gpu), mk(2, Device::Gpu), mk(3, Device::Gpu), mk(4, Device::Gpu));
        g.bench_function("gpu_1M", |b| {
            b.iter(|| {
                let out = adamw_step(&p, &gr, &m, &v, None, &h).unwrap();
                ctx.sync().unwrap();
                out
            })
        });
    }
    g.finish();
}
