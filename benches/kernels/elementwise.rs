//! Benchmarks of the `elementwise` kernel family, CPU and GPU: a unary map and its backward
//! (tanh-GELU on 32 x 267 x 512 = 4.4M elements, the DiT MLP hidden activation, and erf-GELU,
//! the point position MLP's and the condition encoder's), a broadcasting
//! binary op, and `sum_to_shape` reducing a `[8544, 128]` gradient to a bias gradient `[128]`.

use criterion::{Criterion, Throughput};
use fpvnet::ops::elementwise::{self as ew, Unary};
use fpvnet::{Device, Tensor};

fn rand(shape: &[usize], seed: u32, device: Device) -> Tensor {
    let n: usize = shape.iter().product();
    let v = (0..n).map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 2001) as f32 / 1000.0 - 1.0).collect();
    Tensor::from_vec(v, shape, device).unwrap()
}

fn group(c: &mut Criterion, device: Device, sync: &dyn Fn()) {
    let tag = match device {
        Device::Cpu => "cpu",
        Device::Gpu => "gpu",
    };
    let mut g = c.benchmark_group("elementwise");
    let x = rand(&[32, 267, 512], 1, device);
    let dy = rand(&[32, 267, 512], 2, device);
    // Bytes: every input read and the output written once.
    let bytes = (32 * 267 * 512 * 4) as u64;
    for (name, op) in [("gelu_tanh", Unary::GeluTanh), ("gelu_erf", Unary::GeluErf)] {
        g.throughput(Throughput::Bytes(2 * bytes));
        g.bench_function(format!("{tag}_{name}_4.4M"), |b| {
            b.iter(|| {
                let y = ew::unary(&x, op).unwrap();
                sync();
                y
            })
        });
        g.throughput(Throughput::Bytes(3 * bytes));
        g.bench_function(format!("{tag}_{name}_backward_4.4M"), |b| {
            b.iter(|| {
                let y = ew::unary_backward(&x, &dy, op).unwrap();
                sync();
                y
            })
        });
    }
    let bias = rand(&[512], 3, device);
    g.throughput(Throughput::Bytes(2 * bytes));
    g.bench_function(format!("{tag}_add_broadcast_row_4.4M"), |b| {
        b.iter(|| {
            let y = ew::add(&x, &bias).unwrap();
            sync();
            y
        })
    });
    let gr = rand(&[8544, 128], 4, device);
    g.throughput(Throughput::Bytes((8544 * 128 * 4) as u64));
    g.bench_function(format!("{tag}_sum_to_bias_8544x128"), |b| {
        b.iter(|| {
            let y = ew::sum_to_shape(&gr, &[128]).unwrap();
            sync();
            y
        })
    });
    g.finish();
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    group(c, Device::Cpu, &|| {});
    let gpu_ok = fpvnet::testutil::gpu_wanted();
    if gpu_ok {
        let ctx = fpvnet::backend::gpu::context().unwrap();
        group(c, Device::Gpu, &|| ctx.sync().unwrap());
    }
}
