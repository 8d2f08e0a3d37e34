//! Benchmarks of the `conv2d` kernel family, CPU and GPU: the FiLM-ResNet-18 stem-sized
//! 3x64x128x128 -> 64, 3x3, stride 1, padding 1 (issue target: <= 1.2x torch CPU's 19.2 ms),
//! plus a stride-2 3x3 and a 1x1 downsample shortcut at stage-2 sizes.

use criterion::{Criterion, Throughput};
use std::hint::black_box;
use fpvnet::ops::conv2d::conv2d;
use fpvnet::testutil::gpu_wanted;
use fpvnet::{Device, Tensor};

/// Seeded bench inputs (`fpvnet::testutil`).
fn rand(shape: &[usize], seed: u64) -> Tensor {
    fpvnet::testutil::rand_tensor(shape, seed, -0.5, 0.5)
}


/// FLOPs of one convolution (2 per multiply-add), criterion's "elements" for these benches.
fn flops(xs: [usize; 4], ws: [usize; 4], stride: usize, padding: usize) -> u64 {
    let g = fpvnet::ops::conv2d::Conv2dGeom::new(xs, ws, stride, padding).expect("bench geometry is valid");
    (2 * g.b * g.o * g.pixels() * g.depth()) as u64
}

/// Registers this family's benchmarks.
pub fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv2d");
    let cases: [(&str, [usize; 4], [usize; 4], usize, usize); 3] = [
        ("3x64x128x128_k3_o64_s1_p1", [3, 64, 128, 128], [64, 64, 3, 3], 1, 1),
        ("3x64x64x64_k3_o128_s2_p1", [3, 64, 64, 64], [128, 64, 3, 3], 2, 1),
        ("3x64x64x64_k1_o128_s2_p0", [3, 64, 64, 64], [128, 64, 1, 1], 2, 0),
    ];
    // The same FLOPs as the first case as three bare GEMMs (64 x 576 x 16384): the floor an
    // im2col conv can reach on this machine at this moment, which the noisy shared box needs.
    {
        let (m, k, n) = (64usize, 576usize, 128 * 128);
        let a = vec![0.5f32; m * k];
        let bm = vec![0.25f32; k * n];
        let mut cm = vec![0f32; m * n];
        g.throughput(Throughput::Elements((3 * 2 * m * k * n) as u64));
        g.bench_function("cpu/sgemm_floor_3x_64x576x16384", |bn| {
            bn.iter(|| {
                for _ in 0..3 {
                    // SAFETY: a, bm, cm hold m*k, k*n, m*n floats, row-major.
                    unsafe {
                        matrixmultiply::sgemm(m, k, n, 1.0, a.as_ptr(), k as isize, 1, bm.as_ptr(), n as isize, 1, 0.0, cm.as_mut_ptr(), n as isize, 1)
                    };
                }
                black_box(cm[0])
            })
        });
    }
    let gpu = gpu_wanted();
    for (name, xs, ws, stride, padding) in cases {
        let x = rand(&xs, 1);
        let w = rand(&ws, 2);
        let b = rand(&[ws[0]], 3);
        g.throughput(Throughput::Elements(flops(xs, ws, stride, padding)));
        g.bench_function(format!("cpu/{name}"), |bn| bn.iter(|| black_box(conv2d(&x, &w, Some(&b), stride, padding).unwrap())));
        if gpu {
            let ctx = fpvnet::backend::gpu::context().unwrap();
            let (xg, wg, bg) = (x.to_device(Device::Gpu).unwrap(), w.to_device(Device::Gpu).unwrap(), b.to_device(Device::Gpu).unwrap());
            g.bench_function(format!("gpu/{name}"), |bn| {
                bn.iter(|| {
                    let y = conv2d(&xg, &wg, Some(&bg), stride, padding).unwrap();
                    ctx.sync().unwrap();
                    black_box(y)
                })
            });
        }
    }
    g.finish();
    bench_backward(c);
}

/// Forward alone vs forward + backward (dx, dw, db seeded with ones) of the ResNet-18 3x3 convs
/// that training on the CPU spends its time in (stage-1-like and stage-4-like maps).
fn bench_backward(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv2d_backward");
    for (name, xs, ws) in [("32x16x16x16_k3_o16", [32, 16, 16, 16], [16, 16, 3, 3]), ("32x64x4x4_k3_o64", [32, 64, 4, 4], [64, 64, 3, 3])] {
        let (x, w, b) = (rand(&xs, 1), rand(&ws, 2), rand(&[ws[0]], 3));
        // Each of the forward, dx and dw is one product of the forward's FLOPs.
        let fwd = flops(xs, ws, 1, 1);
        g.throughput(Throughput::Elements(fwd));
        g.bench_function(format!("cpu/fwd/{name}"), |bn| bn.iter(|| black_box(conv2d(&x, &w, Some(&b), 1, 1).unwrap())));
        let geom = fpvnet::ops::conv2d::Conv2dGeom::new(xs, ws, 1, 1).unwrap();
        let dy = rand(&[xs[0], ws[0], xs[2], xs[3]], 4);
        g.bench_function(format!("cpu/dx/{name}"), |bn| {
            bn.iter(|| black_box(fpvnet::ops::conv2d::conv2d_backward_input(&dy, &w, &geom).unwrap()))
        });
        g.bench_function(format!("cpu/dw/{name}"), |bn| {
            bn.iter(|| black_box(fpvnet::ops::conv2d::conv2d_backward_weight(&x, &dy, &geom).unwrap()))
        });
        for t in [&x, &w, &b] {
            t.set_requires_grad(true);
        }
        g.throughput(Throughput::Elements(3 * fwd));
        g.bench_function(format!("cpu/fwd_bwd/{name}"), |bn| {
            bn.iter(|| {
                let y = conv2d(&x, &w, Some(&b), 1, 1).unwrap();
                let seed = Tensor::full(y.shape(), 1.0, Device::Cpu).unwrap();
                black_box(fpvnet::autograd::backward_with(&y, &seed).unwrap())
            })
        });
        for t in [&x, &w, &b] {
            t.set_requires_grad(false);
        }
    }
    g.finish();
}
