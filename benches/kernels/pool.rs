//! Benchmarks of the `pool` kernel family, CPU and GPU: the ResNet stem's 3x3 / stride 2 /
//! padding 1 max pool on 3x64x64x64 (128x128 input) and on stage-1-sized 3x64x32x32, a 2x2 average
//! pool, and the final global average pool (3x512x4x4).

use criterion::{Criterion, Throughput};
use std::hint::black_box;
use fpvnet::ops::pool::{avg_pool2d, global_avg_pool, max_pool2d};
use fpvnet::testutil::gpu_wanted;
use fpvnet::{Device, Tensor};

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(shape: &[usize], seed: u64) -> Tensor {
    fpvnet::testutil::rand_tensor(shape, seed, -0.5, 0.5)
}


type Run = Box<dyn Fn(&Tensor) -> Tensor>;

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("pool");
    let cases: Vec<(&str, Vec<usize>, Run)> = vec![
        ("max_k3_s2_p1/3x64x64x64", vec![3, 64, 64, 64], Box::new(|x| max_pool2d(x, 3, 2, 1).unwrap().0)),
        ("max_k3_s2_p1/3x64x32x32", vec![3, 64, 32, 32], Box::new(|x| max_pool2d(x, 3, 2, 1).unwrap().0)),
        ("avg_k2_s2/3x64x32x32", vec![3, 64, 32, 32], Box::new(|x| avg_pool2d(x, 2, 2, 0).unwrap())),
        ("global_avg/3x512x4x4", vec![3, 512, 4, 4], Box::new(|x| global_avg_pool(x).unwrap())),
    ];
    let gpu = gpu_wanted();
    for (name, shape, run) in &cases {
        let x = rand(shape, 1);
        // Bytes: the input read once (outputs are a quarter of it or less).
        g.throughput(Throughput::Bytes(4 * shape.iter().product::<usize>() as u64));
        g.bench_function(format!("cpu/{name}"), |bn| bn.iter(|| black_box(run(&x))));
        if gpu {
            let ctx = fpvnet::backend::gpu::context().unwrap();
            let xg = x.to_device(Device::Gpu).unwrap();
            g.bench_function(format!("gpu/{name}"), |bn| {
                bn.iter(|| {
                    let y = run(&xg);
                    ctx.sync().unwrap();
                    black_box(y)
                })
            });
        }
    }
    g.finish();
}
