//! group_norm: GPU against CPU on odd shapes, CPU against statistics computed here, and errors.
//! Tolerance: atol 1e-5, rtol 1e-4 (f32 workgroup tree sums vs f64 on the CPU, groups of at
//! most 3 * 17 * 13 = 663 values).

use fpvnet::ops::group_norm::group_norm;
use fpvnet::{Device, Tensor};
use kernels_tests::*;

const ATOL: f32 = 1e-5;
const RTOL: f32 = 1e-4;

#[test]
fn cpu_matches_reference_statistics() {
    let (b, c, s, g) = (2usize, 6usize, 10usize, 3usize);
    let v = rand_vec(b * c * s, 3, -2.0, 2.0);
    let x = Tensor::from_vec(v.clone(), &[b, c, s], Device::Cpu).unwrap();
    let w = rand_tensor(&[c], 4);
    let bias = rand_tensor(&[c], 5);
    let y = group_norm(&x, g, Some(&w), Some(&bias), 1e-5).unwrap().to_vec_f32().unwrap();
    let (wv, bv) = (w.to_vec_f32().unwrap(), bias.to_vec_f32().unwrap());
    let cpg = c / g;
    for bi in 0..b {
        for gi in 0..g {
            let idx: Vec<usize> = (gi * cpg..(gi + 1) * cpg).flat_map(|ch| (0..s).map(move |j| (bi * c + ch) * s + j)).collect();
            let m = idx.iter().map(|&i| v[i] as f64).sum::<f64>() / idx.len() as f64;
            let var = idx.iter().map(|&i| (v[i] as f64 - m).powi(2)).sum::<f64>() / idx.len() as f64;
            for &i in &idx {
                let ch = (i / s) % c;
                let want = (v[i] as f64 - m) / (var + 1e-5).sqrt() * wv[ch] as f64 + bv[ch] as f64;
                assert!((y[i] as f64 - want).abs() < 1e-5, "element {i}: {} vs {want}", y[i]);
            }
        }
    }
}

#[test]
fn parity_odd_shapes() {
    if !gpu_available() {
        return;
    }
    for (shape, groups, seed) in [(vec![2usize, 6, 17, 13], 3usize, 1u64), (vec![1, 5, 9, 7], 5, 2), (vec![3, 9, 11], 1, 3), (vec![2, 4, 1, 1], 2, 4)] {
        let c = shape[1];
        let x = Tensor::from_vec(rand_vec(shape.iter().product(), seed, -1.0, 3.0), &shape, Device::Cpu).unwrap();
        let w = rand_tensor(&[c], seed + 10);
        let b = rand_tensor(&[c], seed + 20);
        parity(&format!("group_norm {shape:?} g{groups} affine"), &[x.clone(), w, b], ATOL, RTOL, |t| {
            Ok(vec![group_norm(&t[0], groups, Some(&t[1]), Some(&t[2]), 1e-5)?])
        });
        parity(&format!("group_norm {shape:?} g{groups}"), &[x], ATOL, RTOL, |t| Ok(vec![group_norm(&t[0], groups, None, None, 1e-5)?]));
    }
}

#[test]
fn errors_name_channels_and_groups() {
    let x = Tensor::zeros(&[2, 6, 4, 4], Device::Cpu).unwrap();
    let e = group_norm(&x, 4, None, None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("group_norm") && e.contains("channels 6") && e.contains("groups 4"), "{e}");
    assert!(group_norm(&x, 0, None, None, 1e-5).is_err());
    let w = Tensor::zeros(&[3], Device::Cpu).unwrap();
    let e = group_norm(&x, 3, Some(&w), None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("weight") && e.contains("[6]"), "{e}");
}

/// GPU-vs-CPU gradients (x, weight, bias) of group norm, kept on the GPU. Tolerance atol 1e-4,
/// rtol 1e-3: dx combines per-group sums of up to 663 products (different summation order).
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    for (shape, groups, seed) in [(vec![2usize, 6, 17, 13], 3usize, 30u64), (vec![3, 4, 11], 2, 31), (vec![1, 5, 3, 3], 5, 32), (vec![2, 4, 7], 1, 33)] {
        let c = shape[1];
        let ins = [rand_tensor(&shape, seed), rand_tensor(&[c], seed + 1), rand_tensor(&[c], seed + 2)];
        parity(&format!("d group_norm {shape:?} g{groups}"), &ins, 1e-4, 1e-3, |t| {
            let out = input_grads(|i| group_norm(&i[0], groups, Some(&i[1]), Some(&i[2]), 1e-5), t, 10)?;
            assert!(out.iter().all(|g| g.device() == t[0].device()), "gradients stay on the inputs' device");
            Ok(out)
        });
    }
}
