//! `adaln` and `gated_residual` on the GPU against the CPU: D in {1, 7, 128, 300}, batch 1 and
//! > 1, token counts that are not multiples of the workgroup size, rows with a large mean, errors.
//!
//! Tolerance: adaln atol 1e-4, rtol 1e-4 (LN outputs are O(1), modulated by O(1) scale/shift);
//! gated_residual atol 1e-6, rtol 1e-6 (one multiply-add per element; FMA may differ by an ulp).

use fpvnet::ops::adaln::{adaln, gated_residual};
use fpvnet::{Device, Tensor};
use kernels_tests::*;

#[test]
fn adaln_and_gate_odd_shapes() {
    if !gpu_available() {
        return;
    }
    for (i, &d) in [1usize, 7, 128, 300].iter().enumerate() {
        for (b, l) in [(1usize, 1usize), (1, 67), (3, 13)] {
            let n = b * l * d;
            let mut v = rand_vec(n, 80 + i as u64, -2.0, 2.0);
            for (r, row) in v.chunks_mut(d).enumerate() {
                if r % 4 == 3 {
                    row.iter_mut().for_each(|e| *e = -500.0 + *e * 0.01);
                }
            }
            let x = Tensor::from_vec(v, &[b, l, d], Device::Cpu).unwrap();
            let shift = rand_tensor(&[b, d], 90 + i as u64);
            let scale = rand_tensor(&[b, d], 100 + i as u64);
            let y = rand_tensor(&[b, l, d], 110 + i as u64);
            parity(&format!("adaln [{b}, {l}, {d}]"), &[x.clone(), shift.clone(), scale.clone()], 1e-4, 1e-4, |t| {
                Ok(vec![adaln(&t[0], &t[1], &t[2], 1e-6)?])
            });
            parity(&format!("gated_residual [{b}, {l}, {d}]"), &[x.clone(), scale.clone(), y], 1e-6, 1e-6, |t| {
                Ok(vec![gated_residual(&t[0], &t[1], &t[2])?])
            });
        }
    }
}

#[test]
fn adaln_with_zero_conditioning_is_layer_norm() {
    let x = rand_tensor(&[2, 9, 16], 4);
    let z = Tensor::zeros(&[2, 16], Device::Cpu).unwrap();
    let a = adaln(&x, &z, &z, 1e-5).unwrap().to_vec_f32().unwrap();
    let l = fpvnet::ops::layer_norm::layer_norm(&x, None, None, 1e-5).unwrap().to_vec_f32().unwrap();
    assert_close(&a, &l, 1e-6, 1e-6, "adaln(0, 0) vs layer_norm");
}

#[test]
fn errors_name_the_op_and_shapes() {
    let x = rand_tensor(&[2, 5, 8], 1);
    let good = rand_tensor(&[2, 8], 2);
    let bad = rand_tensor(&[5, 8], 3);
    let e = adaln(&x, &bad, &good, 1e-5).unwrap_err().to_string();
    assert!(e.contains("adaln") && e.contains("shift") && e.contains("[2, 5, 8]") && e.contains("[5, 8]"), "{e}");
    let e = adaln(&rand_tensor(&[5, 8], 1), &good, &good, 1e-5).unwrap_err().to_string();
    assert!(e.contains("adaln") && e.contains("[5, 8]"), "{e}");
    let e = gated_residual(&x, &good, &rand_tensor(&[2, 5, 7], 4)).unwrap_err().to_string();
    assert!(e.contains("gated_residual") && e.contains("[2, 5, 8]") && e.contains("[2, 5, 7]"), "{e}");
    let e = gated_residual(&x, &bad, &x).unwrap_err().to_string();
    assert!(e.contains("gated_residual") && e.contains("gate") && e.contains("[5, 8]"), "{e}");
}

/// Gradients of every input of adaln and gated_residual on the GPU against the CPU.
/// Tolerance: atol 2e-4, rtol 1e-3 (sums over tokens in f32).
#[test]
fn gradients_match_cpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    for (b, l, d) in [(1usize, 3usize, 5usize), (3, 17, 130)] {
        let x = rand_tensor(&[b, l, d], 70);
        let (c1, c2) = (rand_tensor(&[b, d], 71), rand_tensor(&[b, d], 72));
        let y = rand_tensor(&[b, l, d], 73);
        parity(&format!("adaln grads {b}x{l}x{d}"), &[x.clone(), c1.clone(), c2], 2e-4, 1e-3, |t| {
            input_grads(|v| adaln(&v[0], &v[1], &v[2], 1e-6), t, 3)
        });
        parity(&format!("gated_residual grads {b}x{l}x{d}"), &[x, c1, y], 2e-4, 1e-3, |t| {
            input_grads(|v| gated_residual(&v[0], &v[1], &v[2]), t, 4)
        });
    }
}
