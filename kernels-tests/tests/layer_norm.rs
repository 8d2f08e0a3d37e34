//! `layer_norm` / `rms_norm` on the GPU against the CPU: D in {1, 7, 128, 300}, row counts that
//! are not multiples of the workgroup size, batch 1 and > 1, with and without weight / bias,
//! rows with a large mean against a small spread, errors.
//!
//! Tolerance: atol 1e-4, rtol 1e-4 (outputs are O(1); both sides accumulate in f32 in different
//! orders; rows near 1000 with spread 0.01 lose ~1e-5 to input rounding on both).

use fpvnet::ops::layer_norm::{layer_norm, rms_norm};
use fpvnet::{Device, Tensor};
use kernels_tests::*;

#[test]
fn every_d_with_and_without_affine() {
    if !gpu_available() {
        return;
    }
    for (i, &d) in [1usize, 7, 128, 300].iter().enumerate() {
        for lead in [vec![1usize, 1], vec![3, 43]] {
            let mut shape = lead.clone();
            shape.push(d);
            let n: usize = shape.iter().product();
            let mut v = rand_vec(n, 50 + i as u64, -2.0, 2.0);
            // every third row: mean 1000, spread 0.01
            for (r, row) in v.chunks_mut(d).enumerate() {
                if r % 3 == 1 {
                    row.iter_mut().for_each(|e| *e = 1000.0 + *e * 0.005);
                }
            }
            let x = Tensor::from_vec(v, &shape, Device::Cpu).unwrap();
            let w = rand_tensor(&[d], 60 + i as u64);
            let b = rand_tensor(&[d], 70 + i as u64);
            let what = format!("{shape:?}");
            parity(&format!("layer_norm affine {what}"), &[x.clone(), w.clone(), b.clone()], 1e-4, 1e-4, |t| {
                Ok(vec![layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)?])
            });
            parity(&format!("layer_norm plain/weight-only/bias-only {what}"), &[x.clone(), w.clone(), b.clone()], 1e-4, 1e-4, |t| {
                Ok(vec![
                    layer_norm(&t[0], None, None, 1e-5)?,
                    layer_norm(&t[0], Some(&t[1]), None, 1e-5)?,
                    layer_norm(&t[0], None, Some(&t[2]), 1e-5)?,
                ])
            });
            parity(&format!("rms_norm {what}"), &[x.clone(), w.clone()], 1e-4, 1e-4, |t| {
                Ok(vec![rms_norm(&t[0], Some(&t[1]), 1e-6)?, rms_norm(&t[0], None, 1e-6)?])
            });
        }
    }
}

#[test]
fn errors_name_the_op_and_shapes() {
    let x = rand_tensor(&[2, 5, 8], 1);
    let w = rand_tensor(&[7], 2);
    let e = layer_norm(&x, Some(&w), None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("layer_norm") && e.contains("[2, 5, 8]") && e.contains("[7]"), "{e}");
    let e = rms_norm(&x, Some(&w), 1e-5).unwrap_err().to_string();
    assert!(e.contains("rms_norm") && e.contains("[7]"), "{e}");
    let e = layer_norm(&x, None, None, -1.0).unwrap_err().to_string();
    assert!(e.contains("layer_norm") && e.contains("eps"), "{e}");
    if gpu_available() {
        let wg = rand_tensor(&[8], 3).to_device(Device::Gpu).unwrap();
        let e = layer_norm(&x, Some(&wg), None, 1e-5).unwrap_err().to_string();
        assert!(e.contains("layer_norm") && e.contains("device"), "{e}");
    }
}

/// Gradients of x, weight and bias on the GPU against the CPU (layer_norm_backward.wgsl for x,
/// reductions for the affine parts). Tolerance: atol 2e-4, rtol 1e-3 (sums over rows in f32).
#[test]
fn gradients_match_cpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    for (i, &d) in [1usize, 7, 130].iter().enumerate() {
        let x = rand_tensor(&[3, 5, d], 40 + i as u64);
        let w = rand_tensor(&[d], 50 + i as u64);
        let b = rand_tensor(&[d], 60 + i as u64);
        parity(&format!("layer_norm grads d={d}"), &[x.clone(), w.clone(), b], 2e-4, 1e-3, |t| {
            input_grads(|v| layer_norm(&v[0], Some(&v[1]), Some(&v[2]), 1e-5), t, 9)
        });
        parity(&format!("layer_norm grads no affine d={d}"), &[x.clone()], 2e-4, 1e-3, |t| input_grads(|v| layer_norm(&v[0], None, None, 1e-5), t, 9));
        parity(&format!("rms_norm grads d={d}"), &[x, w], 2e-4, 1e-3, |t| input_grads(|v| rms_norm(&v[0], Some(&v[1]), 1e-6), t, 9));
    }
}
