//! Pooling: GPU against CPU (max with argmax exact, average, global average) on odd shapes,
//! and op errors. Tolerance: max values and indices exact (no arithmetic); average atol 1e-6,
//! rtol 1e-5 (sums of at most 25 values in [-1, 1], possibly in another order); global average
//! atol 1e-5, rtol 1e-5 (221-element sums).

use fpvnet::ops::pool::{avg_pool2d, global_avg_pool, max_pool2d};
use fpvnet::{Device, Tensor};
use kernels_tests::*;

#[test]
fn parity_max_pool_with_indices() {
    if !gpu_available() {
        return;
    }
    for (shape, k, s, p, seed) in [
        ([2usize, 3, 17, 13], 3usize, 2usize, 1usize, 1u64),
        ([1, 5, 17, 13], 2, 2, 0, 2),
        ([2, 3, 17, 13], 5, 1, 2, 3),
        ([3, 2, 9, 7], 3, 3, 0, 4),
    ] {
        let x = rand_tensor(&shape, seed);
        parity(&format!("max_pool2d {shape:?} k{k} s{s} p{p}"), &[x], 0.0, 0.0, |t| {
            let (y, i) = max_pool2d(&t[0], k, s, p)?;
            Ok(vec![y, i])
        });
    }
    // Ties everywhere: quantised values make many equal maxima; both must pick the first.
    let v: Vec<f32> = rand_vec(2 * 3 * 17 * 13, 9, 0.0, 3.0).into_iter().map(|x| x.floor()).collect();
    let x = Tensor::from_vec(v, &[2, 3, 17, 13], Device::Cpu).unwrap();
    parity("max_pool2d ties", &[x], 0.0, 0.0, |t| {
        let (y, i) = max_pool2d(&t[0], 3, 2, 1)?;
        Ok(vec![y, i])
    });
}

#[test]
fn parity_avg_and_global_avg() {
    if !gpu_available() {
        return;
    }
    for (shape, k, s, p, seed) in [([2usize, 3, 17, 13], 3usize, 2usize, 1usize, 5u64), ([1, 5, 17, 13], 5, 2, 2, 6), ([2, 3, 9, 7], 2, 1, 0, 7)] {
        let x = rand_tensor(&shape, seed);
        parity(&format!("avg_pool2d {shape:?} k{k} s{s} p{p}"), &[x], 1e-6, 1e-5, |t| Ok(vec![avg_pool2d(&t[0], k, s, p)?]));
    }
    for (shape, seed) in [([2usize, 3, 17, 13], 8u64), ([1, 7, 1, 1], 9), ([3, 5, 4, 4], 10)] {
        let x = rand_tensor(&shape, seed);
        parity(&format!("global_avg_pool {shape:?}"), &[x], 1e-5, 1e-5, |t| Ok(vec![global_avg_pool(&t[0])?]));
    }
}

#[test]
fn argmax_indices_point_at_the_max() {
    let x = rand_tensor(&[2, 3, 17, 13], 11);
    let (y, i) = max_pool2d(&x, 3, 2, 1).unwrap();
    assert_eq!(y.shape(), &[2, 3, 9, 7]);
    let (xv, yv, iv) = (x.to_vec_f32().unwrap(), y.to_vec_f32().unwrap(), i.to_vec_u32().unwrap());
    for (o, (&m, &k)) in yv.iter().zip(&iv).enumerate() {
        let plane = o / 63;
        assert_eq!(xv[plane * 221 + k as usize], m, "output {o}");
    }
}

#[test]
fn errors_name_op_and_shapes() {
    let x = Tensor::zeros(&[1, 2, 4, 4], Device::Cpu).unwrap();
    let e = max_pool2d(&x, 3, 0, 1).unwrap_err().to_string();
    assert!(e.contains("max_pool2d") && e.contains("stride"), "{e}");
    let e = avg_pool2d(&x, 3, 1, 2).unwrap_err().to_string();
    assert!(e.contains("avg_pool2d") && e.contains("padding 2"), "{e}");
    let e = max_pool2d(&x, 7, 1, 1).unwrap_err().to_string();
    assert!(e.contains("does not fit") && e.contains("[1, 2, 4, 4]"), "{e}");
    let x3 = Tensor::zeros(&[2, 4, 4], Device::Cpu).unwrap();
    assert!(global_avg_pool(&x3).unwrap_err().to_string().contains("4-D"));
    let empty = Tensor::zeros(&[1, 2, 0, 4], Device::Cpu).unwrap();
    assert!(global_avg_pool(&empty).is_err());
}

/// GPU-vs-CPU input gradients of max, average and global average pooling (seeded upstream
/// weights), gradients kept on the GPU. Tolerance atol 1e-6, rtol 1e-5: each input gathers at
/// most kernel^2 upstream values in the same order on both devices (max: exact selections).
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    let on_device = |out: Vec<Tensor>, t: &[Tensor]| {
        for g in &out {
            assert_eq!(g.device(), t[0].device(), "gradients stay on the inputs' device");
        }
        Ok(out)
    };
    for (shape, k, s, p, seed) in [
        ([2usize, 3, 17, 13], 3usize, 2usize, 1usize, 11u64),
        ([1, 5, 9, 11], 2, 2, 0, 12),
        ([2, 2, 7, 9], 5, 1, 2, 13),
        ([3, 2, 9, 7], 3, 3, 0, 14),
    ] {
        let x = rand_tensor(&shape, seed);
        parity(&format!("d max_pool2d {shape:?} k{k} s{s} p{p}"), std::slice::from_ref(&x), 1e-6, 1e-5, |t| {
            on_device(input_grads(|i| Ok(max_pool2d(&i[0], k, s, p)?.0), t, 5)?, t)
        });
        parity(&format!("d avg_pool2d {shape:?} k{k} s{s} p{p}"), std::slice::from_ref(&x), 1e-6, 1e-5, |t| {
            on_device(input_grads(|i| avg_pool2d(&i[0], k, s, p), t, 6)?, t)
        });
        parity(&format!("d global_avg_pool {shape:?}"), &[x], 1e-6, 1e-5, |t| {
            on_device(input_grads(|i| global_avg_pool(&i[0]), t, 7)?, t)
        });
    }
}
