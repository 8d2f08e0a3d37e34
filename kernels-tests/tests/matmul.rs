//! `matmul` / `matmul_ex`: the tiled WGSL GEMM against the CPU GEMM.
//!
//! Tolerance: |gpu - cpu| <= 1e-4 + 1e-4 |cpu|. Inputs are in [-1, 1) and K <= 130, so each output
//! is a sum of at most 130 products of magnitude <= 1; the two backends sum in different orders
//! (f32 rounding ~ 6e-8 per add, a few times sqrt(K) of that in practice), far under 1e-4.

use fpvnet::ops::matmul::{matmul, matmul_ex};
use fpvnet::Tensor;
use kernels_tests::*;
const ATOL: f32 = 1e-4;
const RTOL: f32 = 1e-4;

/// Stored shape of one side: [.., rows, cols] of the logical view, swapped when transposed.
fn side(batch: &[usize], rows: usize, cols: usize, trans: bool) -> Vec<usize> {
    let mut s = batch.to_vec();
    if trans { s.extend([cols, rows]) } else { s.extend([rows, cols]) }
    s
}

fn check(batch: &[usize], m: usize, k: usize, n: usize, ta: bool, tb: bool, b_2d: bool, bias: bool, seed: u64) {
    let a = rand_tensor(&side(batch, m, k, ta), seed);
    let b = rand_tensor(&side(if b_2d { &[] } else { batch }, k, n, tb), seed + 1);
    let mut ins = vec![a, b];
    if bias {
        ins.push(rand_tensor(&[n], seed + 2));
    }
    let what = format!("matmul batch {batch:?} {m}x{k}x{n} ta {ta} tb {tb} b2d {b_2d} bias {bias}");
    parity(&what, &ins, ATOL, RTOL, |t| Ok(vec![matmul_ex(&t[0], &t[1], ta, tb, t.get(2))?]));
}

#[test]
fn odd_shapes_plain() {
    if !gpu_available() {
        return;
    }
    for (i, &(m, k, n)) in [(1, 1, 1), (3, 17, 5), (1, 130, 1), (65, 1, 63), (64, 16, 64), (70, 33, 129)].iter().enumerate() {
        check(&[], m, k, n, false, false, false, false, 10 + i as u64);
    }
    // The plain entry point is matmul_ex(.., false, false, None).
    parity("matmul()", &[rand_tensor(&[2, 5, 7], 1), rand_tensor(&[2, 7, 3], 2)], ATOL, RTOL, |t| {
        Ok(vec![matmul(&t[0], &t[1])?])
    });
}

#[test]
fn batched_all_transposes_with_and_without_bias() {
    if !gpu_available() {
        return;
    }
    let mut seed = 100;
    for ta in [false, true] {
        for tb in [false, true] {
            for bias in [false, true] {
                check(&[3], 33, 65, 17, ta, tb, false, bias, seed);
                seed += 3;
            }
        }
    }
    // Two batch dims, batch of 1.
    check(&[2, 3], 9, 20, 11, true, false, false, true, 7);
    check(&[1], 5, 3, 70, false, true, false, false, 8);
}

#[test]
fn broadcast_2d_b_and_linear_layout() {
    if !gpu_available() {
        return;
    }
    // b 2-D under a batched a: folded into one GEMM when a is untransposed, looped when it is.
    for ta in [false, true] {
        for tb in [false, true] {
            check(&[4], 19, 24, 13, ta, tb, true, true, 200 + ta as u64 * 2 + tb as u64);
        }
    }
    // Linear: x [B, L, in] @ w [out, in]^T + b.
    check(&[2, 67], 1, 48, 80, false, true, true, true, 300);
    check(&[2], 67, 48, 80, false, true, true, true, 301);
}

#[test]
fn zero_k_is_bias() {
    if !gpu_available() {
        return;
    }
    let bias = Tensor::from_vec(vec![1.0, -2.0, 3.0], &[3], fpvnet::Device::Cpu).unwrap();
    let a = Tensor::zeros(&[2, 0], fpvnet::Device::Cpu).unwrap();
    let b = Tensor::zeros(&[0, 3], fpvnet::Device::Cpu).unwrap();
    parity("matmul k=0", &[a, b, bias], 0.0, 0.0, |t| Ok(vec![matmul_ex(&t[0], &t[1], false, false, Some(&t[2]))?]));
}

#[test]
fn errors_on_gpu_inputs_too() {
    if !gpu_available() {
        return;
    }
    let g = |s: &[usize]| rand_tensor(s, 1).to_device(fpvnet::Device::Gpu).unwrap();
    let e = matmul(&g(&[2, 3]), &g(&[4, 5])).unwrap_err().to_string();
    assert!(e.contains("matmul") && e.contains("[2, 3]") && e.contains("[4, 5]"), "{e}");
    assert!(matmul(&g(&[2, 3]), &rand_tensor(&[3, 5], 2)).is_err(), "mixed devices");
}

/// GPU-vs-CPU gradients of `matmul_ex` for every input (a, b, bias). Tolerance 1e-4 + 1e-4 |cpu|:
/// each gradient is another GEMM over inputs in [-1, 1) with K' <= 3 * 2 * 9 (the batch folded
/// in for a shared b), as in the forward check.
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    let mut seed = 300;
    for ta in [false, true] {
        for tb in [false, true] {
            for (batch, b_2d) in [(vec![], true), (vec![3], false), (vec![3, 2], true)] {
                let (m, k, n) = (9, 7, 5);
                seed += 3;
                let a = rand_tensor(&side(&batch, m, k, ta), seed);
                let b = rand_tensor(&side(if b_2d { &[] } else { &batch }, k, n, tb), seed + 1);
                let bias = rand_tensor(&[n], seed + 2);
                let what = format!("d matmul batch {batch:?} ta {ta} tb {tb} b2d {b_2d}");
                parity(&what, &[a, b, bias], ATOL, RTOL, |t| {
                    let out = input_grads(|i| matmul_ex(&i[0], &i[1], ta, tb, Some(&i[2])), t, 21)?;
                    for g in &out {
                        assert_eq!(g.device(), t[0].device(), "gradients stay on the inputs' device");
                    }
                    Ok(out)
                });
            }
        }
    }
}
