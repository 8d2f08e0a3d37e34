//! `attention`: the fused online-softmax WGSL kernel against the CPU GEMM + softmax path.
//!
//! Tolerance: |gpu - cpu| <= 2e-5 + 1e-4 |cpu|. Outputs are convex combinations of values in
//! [-1, 1); the two paths differ only in rounding (the GPU rescales its running sums once per
//! 16-key tile, the CPU uses a polynomial exp with ~2e-7 relative error), i.e. ~1e-6 here.

use fpvnet::ops::attention::attention;
use fpvnet::{Device, Tensor};
use kernels_tests::*;
const ATOL: f32 = 2e-5;
const RTOL: f32 = 1e-4;

fn mask_tensor(l: usize, s: usize, seed: usize, dead_rows: &[usize]) -> Tensor {
    let mut m: Vec<u32> = (0..l * s).map(|i| ((i * 7 + seed + i / s) % 4 != 0) as u32).collect();
    for &r in dead_rows {
        m[r * s..(r + 1) * s].fill(0);
    }
    Tensor::from_u32(m, &[l, s], Device::Cpu).unwrap()
}

fn check(b: usize, h: usize, l: usize, s: usize, d: usize, mask: Option<Tensor>, seed: u64) {
    let mut ins = vec![rand_tensor(&[b, h, l, d], seed), rand_tensor(&[b, h, s, d], seed + 1), rand_tensor(&[b, h, s, d], seed + 2)];
    let masked = mask.is_some();
    ins.extend(mask);
    let what = format!("attention B{b} H{h} L{l} S{s} D{d} mask {masked}");
    parity(&what, &ins, ATOL, RTOL, |t| Ok(vec![attention(&t[0], &t[1], &t[2], t.get(3))?]));
}

#[test]
fn unmasked_odd_lengths() {
    if !gpu_available() {
        return;
    }
    // L != S, S not a multiple of the 16-key tile, L not a multiple of the 64-row workgroup.
    check(1, 1, 1, 1, 8, None, 1);
    check(1, 2, 5, 37, 8, None, 2);
    check(2, 3, 70, 19, 32, None, 3);
    check(1, 2, 33, 65, 64, None, 4);
    check(2, 1, 17, 16, 128, None, 5);
    // D not a multiple of 4: the kernel pads D to vec4s with zeros.
    check(1, 2, 9, 21, 6, None, 6);
    check(2, 1, 3, 40, 13, Some(mask_tensor(3, 40, 1, &[1])), 7);
}

#[test]
fn masked_with_fully_masked_rows() {
    if !gpu_available() {
        return;
    }
    for (i, &d) in [8usize, 32, 64].iter().enumerate() {
        let (l, s) = (21, 45);
        check(1, 2, l, s, d, Some(mask_tensor(l, s, i, &[0, 7, 20])), 10 + i as u64);
        check(3, 2, l, s, d, Some(mask_tensor(l, s, i + 5, &[3])), 20 + i as u64);
    }
    // The fully masked rows are zeros on the GPU, not NaN.
    let (l, s, d) = (5, 18, 8);
    let g = |t: Tensor| t.to_device(Device::Gpu).unwrap();
    let out = attention(
        &g(rand_tensor(&[1, 1, l, d], 1)),
        &g(rand_tensor(&[1, 1, s, d], 2)),
        &g(rand_tensor(&[1, 1, s, d], 3)),
        Some(&g(mask_tensor(l, s, 0, &[2]))),
    )
    .unwrap()
    .to_vec_f32()
    .unwrap();
    assert!(out[2 * d..3 * d].iter().all(|&x| x == 0.0), "row 2: {:?}", &out[2 * d..3 * d]);
    assert!(out.iter().all(|x| x.is_finite()));
}

#[test]
fn causal_mask_and_large_logits() {
    if !gpu_available() {
        return;
    }
    let l = 40;
    let causal: Vec<u32> = (0..l * l).map(|i| (i % l <= i / l) as u32).collect();
    check(2, 2, l, l, 32, Some(Tensor::from_u32(causal, &[l, l], Device::Cpu).unwrap()), 30);
    // Scaled-up queries: scores of several hundred, where a softmax without max subtraction overflows.
    let q: Vec<f32> = rand_vec(2 * 9 * 16, 40, -30.0, 30.0);
    let ins = [Tensor::from_vec(q, &[1, 2, 9, 16], Device::Cpu).unwrap(), rand_tensor(&[1, 2, 50, 16], 41), rand_tensor(&[1, 2, 50, 16], 42)];
    parity("attention large logits", &ins, ATOL, RTOL, |t| Ok(vec![attention(&t[0], &t[1], &t[2], None)?]));
}

#[test]
fn head_dim_over_128_is_an_error_on_gpu() {
    if !gpu_available() {
        return;
    }
    let g = |s: &[usize]| rand_tensor(s, 1).to_device(Device::Gpu).unwrap();
    let e = attention(&g(&[1, 1, 2, 129]), &g(&[1, 1, 3, 129]), &g(&[1, 1, 3, 129]), None).unwrap_err().to_string();
    assert!(e.contains("attention") && e.contains("129"), "{e}");
}

/// Gradient tolerance: |gpu - cpu| <= 2e-5 + 1e-4 |cpu| (observed max |diff| <= 8e-7). Each
/// gradient sums O(L or S) products of O(1) terms; the GPU recomputes P as exp(s - lse) in f32
/// where the CPU normalises a polynomial exp, and sums in another order.
const G_ATOL: f32 = 2e-5;
const G_RTOL: f32 = 1e-4;

fn check_grads(b: usize, h: usize, l: usize, s: usize, d: usize, mask: Option<Tensor>, seed: u64) {
    use fpvnet::autograd::input_grads;
    let mut ins = vec![rand_tensor(&[b, h, l, d], seed), rand_tensor(&[b, h, s, d], seed + 1), rand_tensor(&[b, h, s, d], seed + 2)];
    let masked = mask.is_some();
    ins.extend(mask);
    let what = format!("d attention B{b} H{h} L{l} S{s} D{d} mask {masked}");
    parity(&what, &ins, G_ATOL, G_RTOL, |t| {
        let out = input_grads(|i| attention(&i[0], &i[1], &i[2], i.get(3)), t, seed + 3)?;
        assert_eq!(out.len(), 4, "output + dq, dk, dv");
        for g in &out {
            assert_eq!(g.device(), t[0].device(), "gradients stay on the inputs' device");
        }
        Ok(out)
    });
}

/// dq, dk, dv on the GPU (stats, key-tile dK/dV and query-tile dQ kernels) against the CPU
/// backward: odd L, S, D (tile remainders, D padded to vec4s), L != S, batch 1 and > 1, D up to 128.
#[test]
fn gradients_match_cpu_unmasked() {
    if !gpu_available() {
        return;
    }
    check_grads(1, 1, 1, 1, 8, None, 100);
    check_grads(1, 2, 5, 37, 7, None, 110);
    check_grads(2, 3, 70, 19, 32, None, 120);
    check_grads(3, 1, 17, 66, 13, None, 130);
    check_grads(1, 1, 9, 21, 128, None, 140);
    // Scaled-up queries: large logits test the LSE path's range.
    let q: Vec<f32> = rand_vec(2 * 9 * 16, 150, -8.0, 8.0);
    let ins = [Tensor::from_vec(q, &[1, 2, 9, 16], Device::Cpu).unwrap(), rand_tensor(&[1, 2, 23, 16], 151), rand_tensor(&[1, 2, 23, 16], 152)];
    parity("d attention large logits", &ins, G_ATOL, G_RTOL, |t| fpvnet::autograd::input_grads(|i| attention(&i[0], &i[1], &i[2], None), t, 153));
}

/// With keep-masks, including fully masked rows (zero dq there, no contribution to dk / dv).
#[test]
fn gradients_match_cpu_masked() {
    if !gpu_available() {
        return;
    }
    check_grads(1, 2, 21, 45, 8, Some(mask_tensor(21, 45, 0, &[0, 7, 20])), 200);
    check_grads(2, 2, 19, 33, 5, Some(mask_tensor(19, 33, 3, &[3])), 210);
    let l = 23;
    let causal: Vec<u32> = (0..l * l).map(|i| (i % l <= i / l) as u32).collect();
    check_grads(2, 1, l, l, 16, Some(Tensor::from_u32(causal, &[l, l], Device::Cpu).unwrap()), 220);
}

/// End to end through `nn::MultiHeadAttention` (qkv Linear, reshape / permute / slice, attention,
/// proj Linear): every weight gradient and dx on the GPU against the CPU, with and without a
/// causal mask, batch 1 and 2. Same tolerance as the attention gradients.
#[test]
fn multi_head_attention_weight_gradients_match_cpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::backward_with;
    use fpvnet::nn::{Builder, MultiHeadAttention, ParamStore};
    let (dim, heads) = (12, 3);
    for (bsz, len, causal) in [(1usize, 7usize, false), (2, 9, true)] {
        let run = |device: Device| {
            let store = ParamStore::new();
            let mha = MultiHeadAttention::new(&Builder::new(&store, Device::Cpu, 9).pp("attn"), dim, heads).unwrap();
            // Same weights on both devices: the CPU-initialised values, copied.
            for p in store.all() {
                p.set(p.value().to_device(device).unwrap()).unwrap();
            }
            let x = rand_tensor(&[bsz, len, dim], 31).to_device(device).unwrap();
            x.set_requires_grad(true);
            let mask = causal.then(|| {
                let m: Vec<u32> = (0..len * len).map(|i| (i % len <= i / len) as u32).collect();
                Tensor::from_u32(m, &[len, len], Device::Cpu).unwrap().to_device(device).unwrap()
            });
            let y = mha.forward(&x, mask.as_ref()).unwrap();
            let w = rand_tensor(y.shape(), 32).to_device(device).unwrap();
            let g = backward_with(&y, &w).unwrap();
            let mut out = vec![("x".to_string(), g.get(&x).expect("dx").clone())];
            for p in store.all() {
                let gp = g.get(&p.value()).unwrap_or_else(|| panic!("{} got no gradient", p.name())).clone();
                out.push((p.name().to_string(), gp));
            }
            out
        };
        let (c, gp) = (run(Device::Cpu), run(Device::Gpu));
        assert_eq!(c.len(), 5);
        for ((name, cg), (_, gg)) in c.iter().zip(&gp) {
            assert_eq!(gg.device(), Device::Gpu, "{name} gradient stays on the GPU");
            assert_close(&gg.to_vec_f32().unwrap(), &cg.to_vec_f32().unwrap(), G_ATOL, G_RTOL, &format!("mha B{bsz} L{len} causal {causal} d {name}"));
        }
    }
}
