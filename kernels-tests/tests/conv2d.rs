//! conv2d: GPU (implicit-GEMM WGSL) against the CPU (im2col + sgemm) path, and op errors.
//! Tolerance: atol 1e-4, rtol 1e-4 — both sum at most C*kh*kw = 171 products of values in
//! [-1, 1] in f32, in different orders and forms (GPU: direct, fma per tap; CPU: sgemm blocking,
//! or Winograd F(2x2,3x3) for 3x3 stride-1 convs with >= 16 channels, as in the 19-channel case).

use fpvnet::ops::conv2d::conv2d;
use fpvnet::{Device, Tensor};
use kernels_tests::*;

const ATOL: f32 = 1e-4;
const RTOL: f32 = 1e-4;

fn case(x: [usize; 4], w: [usize; 4], stride: usize, padding: usize, bias: bool, seed: u64) {
    let xs = rand_tensor(&x, seed);
    let ws = rand_tensor(&w, seed + 1);
    let mut inputs = vec![xs, ws];
    if bias {
        inputs.push(rand_tensor(&[w[0]], seed + 2));
    }
    let what = format!("conv2d x{x:?} w{w:?} s{stride} p{padding} bias {bias}");
    parity(&what, &inputs, ATOL, RTOL, |t| Ok(vec![conv2d(&t[0], &t[1], t.get(2), stride, padding)?]));
}

#[test]
fn parity_3x3_odd_sizes() {
    if !gpu_available() {
        return;
    }
    case([2, 3, 17, 13], [5, 3, 3, 3], 1, 1, true, 1);
    case([1, 3, 17, 13], [5, 3, 3, 3], 2, 1, false, 2);
    case([2, 3, 17, 13], [7, 3, 3, 3], 1, 0, true, 3);
}

#[test]
fn parity_5x5_and_1x1() {
    if !gpu_available() {
        return;
    }
    case([2, 3, 17, 13], [6, 3, 5, 5], 2, 2, true, 4);
    case([1, 3, 17, 13], [6, 3, 5, 5], 1, 2, false, 5);
    case([2, 5, 17, 13], [3, 5, 1, 1], 1, 0, true, 6);
    case([3, 5, 17, 13], [3, 5, 1, 1], 2, 0, false, 7);
}

#[test]
fn parity_tiles_past_64_channels_and_pixels() {
    if !gpu_available() {
        return;
    }
    // 70 output channels and 2 * 9 * 11 = 198 pixels: partial tiles on both GEMM axes; 19 input
    // channels -> depth 171, not a multiple of the 16-deep slices.
    case([2, 19, 9, 11], [70, 19, 3, 3], 1, 1, true, 8);
}

#[test]
fn parity_shallow_convs_the_cpu_runs_direct() {
    if !gpu_available() {
        return;
    }
    // The CPU's direct path (at most 16 input channels, 9+ taps, 8+ outputs): a stem-like 7x7/2
    // with 13 outputs (a partial tile of 6 channels) and 16 channels at 3x3.
    case([2, 3, 17, 16], [13, 3, 7, 7], 2, 3, true, 9);
    case([1, 16, 9, 18], [8, 16, 3, 3], 1, 1, false, 10);
}

fn err(r: fpvnet::Result<Tensor>) -> String {
    r.expect_err("expected an error").to_string()
}

#[test]
fn errors_name_op_and_shapes() {
    let x = Tensor::zeros(&[1, 3, 8, 8], Device::Cpu).unwrap();
    let w = Tensor::zeros(&[4, 2, 3, 3], Device::Cpu).unwrap();
    let e = err(conv2d(&x, &w, None, 1, 1));
    assert!(e.contains("conv2d") && e.contains("[1, 3, 8, 8]") && e.contains("[4, 2, 3, 3]"), "{e}");

    let w = Tensor::zeros(&[4, 3, 11, 11], Device::Cpu).unwrap();
    let e = err(conv2d(&x, &w, None, 1, 1));
    assert!(e.contains("conv2d") && e.contains("does not fit") && e.contains("10x10"), "{e}");

    let w = Tensor::zeros(&[4, 3, 3, 3], Device::Cpu).unwrap();
    let e = err(conv2d(&x, &w, None, 0, 1));
    assert!(e.contains("conv2d") && e.contains("stride"), "{e}");

    let b = Tensor::zeros(&[3], Device::Cpu).unwrap();
    let e = err(conv2d(&x, &w, Some(&b), 1, 1));
    assert!(e.contains("bias") && e.contains("[4]"), "{e}");

    let x3 = Tensor::zeros(&[3, 8, 8], Device::Cpu).unwrap();
    assert!(err(conv2d(&x3, &w, None, 1, 1)).contains("4-D"));

    let idx = Tensor::from_u32(vec![0; 192], &[1, 3, 8, 8], Device::Cpu).unwrap();
    assert!(err(conv2d(&idx, &w, None, 1, 1)).contains("dtype"));
}

#[test]
fn output_shape_follows_floor_rule() {
    let x = rand_tensor(&[2, 3, 17, 13], 9);
    let w = rand_tensor(&[4, 3, 5, 5], 10);
    let y = conv2d(&x, &w, None, 2, 2).unwrap();
    // (17 + 4 - 5) / 2 + 1 = 9, (13 + 4 - 5) / 2 + 1 = 7
    assert_eq!(y.shape(), &[2, 4, 9, 7]);
}

/// GPU-vs-CPU gradients (x, weight, bias) of conv2d on the ResNet cases (7x7/2 stem, 3x3/1
/// with and without Winograd on the CPU, 3x3/2, 1x1/2 downsample) and odd shapes, kept on the
/// GPU. Tolerance atol 1e-4, rtol 1e-3: sums of up to 2*9*9 (dw) or O*kh*kw (dx) products of
/// values in [-1, 1) in different orders (CPU GEMM / Winograd vs direct gathers on the GPU).
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    for (xs, ws, s, p, seed) in [
        ([2usize, 3, 17, 13], [5usize, 3, 7, 7], 2usize, 3usize, 40u64),
        ([2, 16, 9, 7], [17, 16, 3, 3], 1, 1, 41),
        ([3, 5, 9, 11], [6, 5, 3, 3], 1, 1, 42),
        ([2, 6, 9, 8], [7, 6, 3, 3], 2, 1, 43),
        ([2, 6, 9, 7], [5, 6, 1, 1], 2, 0, 44),
        ([1, 3, 6, 5], [2, 3, 2, 3], 1, 0, 45),
        // The CPU's direct forward and weight gradient (output rows of 8 pixels).
        ([2, 3, 18, 16], [9, 3, 7, 7], 2, 3, 46),
        ([2, 8, 6, 8], [16, 8, 3, 3], 1, 1, 47),
    ] {
        let ins = [rand_tensor(&xs, seed), rand_tensor(&ws, seed + 1), rand_tensor(&[ws[0]], seed + 2)];
        parity(&format!("d conv2d x {xs:?} w {ws:?} s{s} p{p}"), &ins, 1e-4, 1e-3, |t| {
            let out = input_grads(|i| conv2d(&i[0], &i[1], Some(&i[2]), s, p), t, 12)?;
            assert!(out.iter().all(|g| g.device() == t[0].device()), "gradients stay on the inputs' device");
            Ok(out)
        });
    }
}
