//! `reduce` on the GPU against the CPU: every axis of rank 1-4 tensors, short and long axes
//! (both the invocation-per-output and the workgroup-per-output kernels), sum_all across the
//! two-stage path, max ties and NaN, and error messages.
//!
//! Tolerance: sums and means atol 1e-5 * n, rtol 1e-5 (f32 accumulation in different orders);
//! max values and argmax indices are exact.

use fpvnet::ops::reduce;
use fpvnet::{Device, Tensor};
use kernels_tests::*;

const SHAPES: &[&[usize]] = &[&[1], &[300], &[7, 129], &[3, 5, 200], &[2, 3, 1, 70], &[1, 257, 3], &[4, 1, 6, 9]];

#[test]
fn sum_mean_every_axis() {
    if !gpu_available() {
        return;
    }
    for (s, shape) in SHAPES.iter().enumerate() {
        let x = rand_tensor(shape, 10 + s as u64);
        for axis in 0..shape.len() {
            let n = shape[axis] as f32;
            for keepdim in [false, true] {
                parity(&format!("sum {shape:?} axis {axis} keepdim {keepdim}"), &[x.clone()], 1e-5 * n, 1e-5, |t| {
                    Ok(vec![reduce::sum(&t[0], axis, keepdim)?])
                });
            }
            parity(&format!("mean {shape:?} axis {axis}"), &[x.clone()], 1e-5, 1e-5, |t| {
                Ok(vec![reduce::mean(&t[0], axis, false)?])
            });
        }
    }
}

#[test]
fn max_every_axis_with_ties() {
    if !gpu_available() {
        return;
    }
    for (s, shape) in SHAPES.iter().enumerate() {
        // values on a coarse grid so that ties are frequent; argmax must pick the lowest index
        let n: usize = shape.iter().product();
        let v: Vec<f32> = rand_vec(n, 20 + s as u64, -3.0, 3.0).iter().map(|v| v.round()).collect();
        let x = Tensor::from_vec(v, shape, Device::Cpu).unwrap();
        for axis in 0..shape.len() {
            parity(&format!("max {shape:?} axis {axis}"), &[x.clone()], 0.0, 0.0, |t| {
                let (v, i) = reduce::max(&t[0], axis, true)?;
                Ok(vec![v, i])
            });
        }
    }
}

#[test]
fn max_nan_and_infinities() {
    if !gpu_available() {
        return;
    }
    let nan = f32::NAN;
    let ninf = f32::NEG_INFINITY;
    // short rows (invocation per output) and a long row (workgroup per output) with NaN late
    let mut long = vec![1.0f32; 500];
    long[77] = 9.0;
    long[300] = nan;
    long[400] = nan;
    for (rows, want_idx) in [
        (vec![vec![ninf, ninf, ninf], vec![1.0, nan, nan], vec![2.0, 2.0, 1.0]], vec![0u32, 1, 0]),
        (vec![long.clone(), long.iter().map(|v| if v.is_nan() { 0.0 } else { *v }).collect()], vec![300, 77]),
    ] {
        let d = rows[0].len();
        let x = Tensor::from_vec(rows.concat(), &[rows.len(), d], Device::Gpu).unwrap();
        let (v, i) = reduce::max(&x, 1, false).unwrap();
        assert_eq!(i.to_vec_u32().unwrap(), want_idx, "argmax of rows of length {d}");
        let v = v.to_vec_f32().unwrap();
        for (r, &k) in want_idx.iter().enumerate() {
            let w = rows[r][k as usize];
            assert!(v[r] == w || (v[r].is_nan() && w.is_nan()), "row {r}: max {} vs {w}", v[r]);
        }
    }
}

#[test]
fn sum_all_small_and_two_stage() {
    if !gpu_available() {
        return;
    }
    for n in [1usize, 100, 8192, 8193, 70_001] {
        let x = rand_tensor(&[n], n as u64);
        parity(&format!("sum_all {n}"), &[x], 1e-5 * (n as f32).sqrt(), 1e-5, |t| Ok(vec![reduce::sum_all(&t[0])?]));
    }
}

#[test]
fn errors_name_the_op_and_shape() {
    let x = rand_tensor(&[2, 3], 1);
    let e = reduce::sum(&x, 2, false).unwrap_err().to_string();
    assert!(e.contains("sum") && e.contains("[2, 3]"), "{e}");
    let e = reduce::max(&Tensor::zeros(&[2, 0], Device::Cpu).unwrap(), 1, false).unwrap_err().to_string();
    assert!(e.contains("max") && e.contains("[2, 0]"), "{e}");
    let u = Tensor::from_u32(vec![1, 2], &[2], Device::Cpu).unwrap();
    assert!(reduce::mean(&u, 0, false).unwrap_err().to_string().contains("mean"));
}

/// GPU-vs-CPU gradients of sum, mean, max and sum_all. Tolerance: exact for max (the gradient is
/// copied to the argmax, which both devices pick identically for distinct values); 2e-5 + 2e-5
/// |cpu| for sum / mean / sum_all, set by their forward outputs (summed in different orders; the
/// gradients themselves are broadcasts, exact up to the mean's scaling).
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    let check = |what: &str, x: &Tensor, tol: f32, f: &dyn Fn(&[Tensor]) -> fpvnet::Result<Tensor>| {
        parity(what, &[x.clone()], tol, tol, |t| {
            let out = input_grads(f, t, 41)?;
            for g in &out {
                assert_eq!(g.device(), t[0].device(), "{what}: gradients stay on the inputs' device");
            }
            Ok(out)
        });
    };
    for (s, shape) in [&[7usize, 129][..], &[3, 5, 70], &[2, 3, 1, 9]].iter().enumerate() {
        let x = rand_tensor(shape, 90 + s as u64);
        for axis in 0..shape.len() {
            check(&format!("d sum {shape:?} axis {axis}"), &x, 2e-5, &|t| reduce::sum(&t[0], axis, false));
            check(&format!("d mean {shape:?} axis {axis}"), &x, 2e-5, &|t| reduce::mean(&t[0], axis, true));
            check(&format!("d max {shape:?} axis {axis}"), &x, 0.0, &|t| Ok(reduce::max(&t[0], axis, false)?.0));
        }
        check(&format!("d sum_all {shape:?}"), &x, 2e-5, &|t| reduce::sum_all(&t[0]));
    }
}
