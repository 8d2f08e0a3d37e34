//! `softmax` / `log_softmax` on the GPU against the CPU: row lengths 1, 7, 128, 300 and 1000
//! (more than one element per invocation), row counts that are not multiples of anything, batch
//! 1 and > 1 leading dims, large offsets (stability), masked `-inf` entries, errors.
//!
//! Tolerance: softmax atol 1e-6, rtol 1e-5 (probabilities; the CPU uses a polynomial exp with
//! ~2e-7 relative error, the GPU the driver's exp); log_softmax atol 1e-5, rtol 1e-5.

use fpvnet::ops::softmax::{log_softmax, softmax};
use fpvnet::{Device, Tensor};
use kernels_tests::*;

#[test]
fn rows_of_odd_lengths_and_counts() {
    if !gpu_available() {
        return;
    }
    for (i, shape) in [vec![1usize, 1], vec![3, 7], vec![2, 5, 128], vec![1, 4, 13, 300], vec![9, 1000]].into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let x = Tensor::from_vec(rand_vec(n, 30 + i as u64, -8.0, 8.0), &shape, Device::Cpu).unwrap();
        parity(&format!("softmax {shape:?}"), &[x.clone()], 1e-6, 1e-5, |t| Ok(vec![softmax(&t[0])?]));
        parity(&format!("log_softmax {shape:?}"), &[x], 1e-5, 1e-5, |t| Ok(vec![log_softmax(&t[0])?]));
    }
}

#[test]
fn large_offsets_and_masked_entries() {
    if !gpu_available() {
        return;
    }
    // rows around +-1e4 would overflow exp without the max subtraction; -inf entries must give 0
    let d = 131;
    let mut v = rand_vec(4 * d, 3, -3.0, 3.0);
    for (j, e) in v.iter_mut().enumerate() {
        match j / d {
            0 => *e += 1e4,
            1 => *e -= 1e4,
            2 if j % 3 == 0 => *e = f32::NEG_INFINITY,
            _ => {}
        }
    }
    let x = Tensor::from_vec(v, &[4, d], Device::Cpu).unwrap();
    let y = softmax(&x).unwrap().to_vec_f32().unwrap();
    for r in 0..4 {
        let s: f32 = y[r * d..(r + 1) * d].iter().sum();
        assert!((s - 1.0).abs() < 1e-5, "cpu row {r} sums to {s}");
    }
    assert!((2 * d..3 * d).filter(|j| j % 3 == 0).all(|j| y[j] == 0.0), "masked entries are exactly 0");
    parity("softmax offsets/masked", &[x.clone()], 1e-6, 1e-5, |t| Ok(vec![softmax(&t[0])?]));
    // log_softmax of a masked entry is -inf on both sides; compare the finite ones
    let lg = log_softmax(&x.to_device(Device::Gpu).unwrap()).unwrap().to_vec_f32().unwrap();
    let lc = log_softmax(&x).unwrap().to_vec_f32().unwrap();
    for (g, c) in lg.iter().zip(&lc) {
        assert!((g == c) || (g - c).abs() <= 1e-5 + 1e-5 * c.abs(), "log_softmax gpu {g} vs cpu {c}");
    }
}

#[test]
fn errors_name_the_op() {
    let s = Tensor::from_vec(vec![1.0], &[], Device::Cpu).unwrap();
    let e = softmax(&s).unwrap_err().to_string();
    assert!(e.contains("softmax") && e.contains("[]"), "{e}");
    let u = Tensor::from_u32(vec![1, 2], &[2], Device::Cpu).unwrap();
    assert!(log_softmax(&u).unwrap_err().to_string().contains("log_softmax"));
}

/// GPU-vs-CPU gradients of softmax and log_softmax, row lengths 1, 7, 300 (more than one element
/// per invocation) and a masked `-inf` entry (softmax only). Tolerance 1e-5 + 1e-4 |cpu|: the forward outputs
/// differ by the exp implementations (see the top), the row sum is f32 tree order on the GPU and
/// f64 on the CPU, and log_softmax's backward takes another exp of y.
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    let mut cases: Vec<Tensor> = [vec![4usize, 1], vec![3, 7], vec![2, 3, 300]]
        .iter()
        .enumerate()
        .map(|(i, s)| Tensor::from_vec(rand_vec(s.iter().product(), 80 + i as u64, -4.0, 4.0), s, Device::Cpu).unwrap())
        .collect();
    let mut masked = rand_vec(2 * 9, 85, -2.0, 2.0);
    masked[3] = f32::NEG_INFINITY;
    cases.push(Tensor::from_vec(masked, &[2, 9], Device::Cpu).unwrap());
    for (c, x) in cases.iter().enumerate() {
        // log_softmax of the masked row is -inf there, which assert_close cannot compare.
        for log in [false, true].into_iter().filter(|&l| !(l && c == 3)) {
            let what = format!("d {} {:?}", if log { "log_softmax" } else { "softmax" }, x.shape());
            parity(&what, &[x.clone()], 1e-5, 1e-4, |t| {
                let out = input_grads(|i| if log { log_softmax(&i[0]) } else { softmax(&i[0]) }, t, 51)?;
                for g in &out {
                    assert_eq!(g.device(), t[0].device(), "{what}: gradients stay on the inputs' device");
                }
                Ok(out)
            });
        }
    }
}
