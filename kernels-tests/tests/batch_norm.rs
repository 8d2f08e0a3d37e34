//! batch_norm: GPU against CPU (inference and training statistics), CPU against statistics
//! computed here, and op errors.
//! Tolerances: y and mean atol 1e-5 / rtol 1e-4 (f32 workgroup tree sums vs f64 on the CPU over at
//! most 2*17*13 = 442 values per channel); var atol 1e-5 / rtol 1e-4.

use fpvnet::ops::batch_norm::{batch_norm, batch_norm_train};
use fpvnet::{Device, Tensor};
use kernels_tests::*;

const ATOL: f32 = 1e-5;
const RTOL: f32 = 1e-4;

#[test]
fn train_stats_match_two_pass_reference() {
    let shape = [3, 5, 4, 7];
    let v = rand_vec(shape.iter().product(), 11, -2.0, 3.0);
    let x = Tensor::from_vec(v.clone(), &shape, Device::Cpu).unwrap();
    let (y, mean, var) = batch_norm_train(&x, None, None, 1e-5).unwrap();
    let (b, c, s) = (3, 5, 28);
    for ch in 0..c {
        let vals: Vec<f64> = (0..b).flat_map(|bi| (0..s).map(move |j| (bi, j))).map(|(bi, j)| v[(bi * c + ch) * s + j] as f64).collect();
        let m = vals.iter().sum::<f64>() / vals.len() as f64;
        let var_ref = vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / vals.len() as f64;
        assert!((mean.to_vec_f32().unwrap()[ch] as f64 - m).abs() < 1e-5);
        assert!((var.to_vec_f32().unwrap()[ch] as f64 - var_ref).abs() < 1e-5);
        let yv = y.to_vec_f32().unwrap();
        for bi in 0..b {
            for j in 0..s {
                let want = (v[(bi * c + ch) * s + j] as f64 - m) / (var_ref + 1e-5).sqrt();
                assert!((yv[(bi * c + ch) * s + j] as f64 - want).abs() < 1e-4);
            }
        }
    }
}

#[test]
fn parity_inference_4d_and_2d() {
    if !gpu_available() {
        return;
    }
    for (shape, seed) in [(vec![2usize, 3, 17, 13], 1u64), (vec![1, 7, 5, 3], 2), (vec![5, 7], 3)] {
        let c = shape[1];
        let x = rand_tensor(&shape, seed);
        let rm = rand_tensor(&[c], seed + 10);
        let rv = Tensor::from_vec(rand_vec(c, seed + 20, 0.1, 2.0), &[c], Device::Cpu).unwrap();
        let w = rand_tensor(&[c], seed + 30);
        let b = rand_tensor(&[c], seed + 40);
        parity(&format!("batch_norm {shape:?} affine"), &[x.clone(), rm.clone(), rv.clone(), w, b], ATOL, RTOL, |t| {
            Ok(vec![batch_norm(&t[0], &t[1], &t[2], Some(&t[3]), Some(&t[4]), 1e-5)?])
        });
        parity(&format!("batch_norm {shape:?} plain"), &[x, rm, rv], ATOL, RTOL, |t| {
            Ok(vec![batch_norm(&t[0], &t[1], &t[2], None, None, 1e-3)?])
        });
    }
}

#[test]
fn parity_training_statistics() {
    if !gpu_available() {
        return;
    }
    for (shape, seed) in [(vec![2usize, 3, 17, 13], 4u64), (vec![1, 5, 9, 7], 5), (vec![6, 11], 6)] {
        let c = shape[1];
        let x = Tensor::from_vec(rand_vec(shape.iter().product(), seed, -1.0, 3.0), &shape, Device::Cpu).unwrap();
        let w = rand_tensor(&[c], seed + 30);
        let b = rand_tensor(&[c], seed + 40);
        parity(&format!("batch_norm_train {shape:?}"), &[x.clone(), w, b], ATOL, RTOL, |t| {
            let (y, m, v) = batch_norm_train(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)?;
            Ok(vec![y, m, v])
        });
        parity(&format!("batch_norm_train {shape:?} plain"), &[x], ATOL, RTOL, |t| {
            let (y, m, v) = batch_norm_train(&t[0], None, None, 1e-5)?;
            Ok(vec![y, m, v])
        });
    }
}

#[test]
fn errors_name_op_and_shapes() {
    let x = Tensor::zeros(&[2, 3, 4, 4], Device::Cpu).unwrap();
    let c3 = Tensor::zeros(&[3], Device::Cpu).unwrap();
    let c4 = Tensor::zeros(&[4], Device::Cpu).unwrap();
    let e = batch_norm(&x, &c4, &c3, None, None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("batch_norm") && e.contains("running_mean") && e.contains("[3]") && e.contains("[4]"), "{e}");
    let e = batch_norm(&x, &c3, &c3, Some(&c4), None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("weight"), "{e}");
    let e = batch_norm_train(&x, None, Some(&c4), 1e-5).unwrap_err().to_string();
    assert!(e.contains("batch_norm_train") && e.contains("bias"), "{e}");
    let one = Tensor::zeros(&[1, 3], Device::Cpu).unwrap();
    let e = batch_norm_train(&one, None, None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("more than 1 value"), "{e}");
    let flat = Tensor::zeros(&[3], Device::Cpu).unwrap();
    assert!(batch_norm(&flat, &c3, &c3, None, None, 1e-5).is_err());
}

/// GPU-vs-CPU gradients (x, weight, bias) of training- and inference-mode batch norm, kept on
/// the GPU. Tolerance atol 1e-4, rtol 1e-3: dx combines per-channel sums of up to 442 products
/// (workgroup tree order on the GPU vs sequential on the CPU) scaled by rstd ~ 2.
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    for (shape, seed) in [(vec![7usize, 5], 20u64), (vec![3, 4, 13], 21), (vec![2, 3, 17, 13], 22), (vec![1, 2, 3, 5], 23)] {
        let c = shape[1];
        let (x, w, b) = (rand_tensor(&shape, seed), rand_tensor(&[c], seed + 1), rand_tensor(&[c], seed + 2));
        let (rm, rv) = (rand_tensor(&[c], seed + 3), Tensor::full(&[c], 0.7, Device::Cpu).unwrap());
        parity(&format!("d batch_norm_train {shape:?}"), &[x.clone(), w.clone(), b.clone()], 1e-4, 1e-3, |t| {
            let out = input_grads(|i| Ok(batch_norm_train(&i[0], Some(&i[1]), Some(&i[2]), 1e-5)?.0), t, 8)?;
            assert!(out.iter().all(|g| g.device() == t[0].device()), "gradients stay on the inputs' device");
            Ok(out)
        });
        parity(&format!("d batch_norm {shape:?}"), &[x, w, b, rm, rv], 1e-4, 1e-3, |t| {
            let (rm, rv) = (t[3].clone(), t[4].clone());
            let out = input_grads(|i| batch_norm(&i[0], &rm, &rv, Some(&i[1]), Some(&i[2]), 1e-5), &t[..3], 9)?;
            assert!(out.iter().all(|g| g.device() == t[0].device()), "gradients stay on the inputs' device");
            Ok(out)
        });
    }
}
