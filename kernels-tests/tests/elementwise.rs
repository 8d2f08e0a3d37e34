//! GPU vs CPU parity of the elementwise family. Tolerance: 1e-5 absolute + 1e-5 relative (the
//! shader and the CPU use the same formulas; differences come from the GPU's exp/log/sqrt ulps).

use fpvnet::ops::elementwise::{self as ew, Binary, Unary};
use kernels_tests::*;

#[test]
fn unary_ops_match_cpu() {
    if !gpu_available() {
        return;
    }
    let x = rand_tensor(&[3, 257], 1); // not a multiple of the 256-wide workgroup
    let pos = fpvnet::Tensor::from_vec(rand_vec(1000, 2, 0.01, 4.0), &[1000], fpvnet::Device::Cpu).unwrap();
    use Unary::*;
    for op in [Neg, Relu, GeluErf, GeluTanh, Silu, Mish, Exp, Tanh, Sigmoid, Abs, Square, Sin, Cos, AddScalar(0.5), MulScalar(-3.0), Clamp(-0.3, 0.4), Softplus] {
        parity(&format!("{op:?}"), &[x.clone()], 1e-5, 1e-5, |t| Ok(vec![ew::unary(&t[0], op)?]));
    }
    for op in [Log, Sqrt, Rsqrt, Recip, PowScalar(1.7)] {
        parity(&format!("{op:?}"), &[pos.clone()], 1e-5, 1e-5, |t| Ok(vec![ew::unary(&t[0], op)?]));
    }
}

#[test]
fn binary_ops_broadcast_like_cpu() {
    if !gpu_available() {
        return;
    }
    let shapes: [(&[usize], &[usize]); 6] = [
        (&[5, 7], &[5, 7]),
        (&[2, 3, 33], &[33]),
        (&[2, 3, 33], &[3, 1]),
        (&[1, 4, 1, 9], &[6, 1, 5, 1]),
        (&[300], &[1]),
        (&[1], &[2, 2, 2, 2, 2, 3]),
    ];
    for (i, (sa, sb)) in shapes.iter().enumerate() {
        let a = rand_tensor(sa, 10 + i as u64);
        let b = fpvnet::Tensor::from_vec(rand_vec(sb.iter().product(), 20 + i as u64, 0.5, 2.0), sb, fpvnet::Device::Cpu).unwrap();
        for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Maximum, Binary::Minimum] {
            parity(&format!("{op:?} {sa:?} {sb:?}"), &[a.clone(), b.clone()], 1e-5, 1e-5, |t| Ok(vec![ew::binary(&t[0], &t[1], op)?]));
        }
    }
}

#[test]
fn large_dispatch_spills_into_y() {
    if !gpu_available() {
        return;
    }
    // 65535 * 256 elements is the 1-D limit; go past it so groups_1d uses a second dimension.
    let n = 65536 * 256 + 3;
    let x = fpvnet::Tensor::from_vec(rand_vec(n, 3, -1.0, 1.0), &[n], fpvnet::Device::Cpu).unwrap();
    parity("relu large", &[x], 0.0, 0.0, |t| Ok(vec![ew::relu(&t[0])?]));
}

// Backward parity. Tolerance: 1e-5 absolute + 1e-5 relative for per-element derivatives (same
// formulas); 1e-4 + 1e-4 where a gradient is summed over broadcast axes (the GPU adds in f32 in a
// tree, the CPU reference in f64).

#[test]
fn unary_backward_matches_cpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    let x = rand_tensor(&[2, 259], 4);
    let pos = fpvnet::Tensor::from_vec(rand_vec(300, 5, 0.05, 4.0), &[300], fpvnet::Device::Cpu).unwrap();
    use Unary::*;
    for op in [Neg, Relu, GeluErf, GeluTanh, Silu, Mish, Exp, Tanh, Sigmoid, Abs, Square, Sin, Cos, AddScalar(0.5), MulScalar(-3.0), Clamp(-0.3, 0.4), Softplus] {
        parity(&format!("d{op:?}"), &[x.clone()], 1e-5, 1e-5, |t| input_grads(|i| ew::unary(&i[0], op), t, 9));
    }
    for op in [Log, Sqrt, Rsqrt, Recip, PowScalar(1.7)] {
        parity(&format!("d{op:?}"), &[pos.clone()], 1e-5, 1e-5, |t| input_grads(|i| ew::unary(&i[0], op), t, 9));
    }
}

#[test]
fn binary_backward_broadcasts_like_cpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    let shapes: [(&[usize], &[usize]); 5] = [
        (&[5, 7], &[5, 7]),
        (&[2, 3, 33], &[33]),
        (&[2, 3, 33], &[3, 1]),
        (&[1, 4, 1, 9], &[6, 1, 5, 1]),
        (&[300], &[1]),
    ];
    for (i, (sa, sb)) in shapes.iter().enumerate() {
        let a = rand_tensor(sa, 30 + i as u64);
        let b = fpvnet::Tensor::from_vec(rand_vec(sb.iter().product(), 40 + i as u64, 0.5, 2.0), sb, fpvnet::Device::Cpu).unwrap();
        for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div, Binary::Maximum, Binary::Minimum] {
            parity(&format!("d{op:?} {sa:?} {sb:?}"), &[a.clone(), b.clone()], 1e-4, 1e-4, |t| input_grads(|i| ew::binary(&i[0], &i[1], op), t, 11));
        }
    }
    // Exact ties split the gradient in half on both devices.
    let a = fpvnet::Tensor::from_vec(vec![1.0, 2.0, 3.0], &[3], fpvnet::Device::Cpu).unwrap();
    parity("dMaximum ties", &[a.clone(), a], 0.0, 0.0, |t| input_grads(|i| ew::maximum(&i[0], &i[1]), t, 12));
}

#[test]
fn sum_to_shape_matches_cpu() {
    if !gpu_available() {
        return;
    }
    // Short sums take the thread-per-output kernel, long ones the workgroup-per-output kernel.
    let cases: [(&[usize], &[usize]); 6] = [
        (&[3, 5, 7], &[5, 1]),
        (&[3, 5, 7], &[7]),
        (&[40, 33, 3], &[3]),
        (&[40, 33, 3], &[40, 1, 1]),
        (&[70001], &[]),
        (&[2, 1, 3, 4], &[2, 1, 1, 4]),
    ];
    for (i, (src, dst)) in cases.iter().enumerate() {
        let x = rand_tensor(src, 50 + i as u64);
        parity(&format!("sum_to {src:?} -> {dst:?}"), &[x], 1e-4, 1e-4, |t| Ok(vec![ew::sum_to_shape(&t[0], dst)?]));
    }
}

#[test]
fn composite_graph_gradients_match_cpu_and_stay_on_device() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    // A graph with reuse (x three times), broadcasting (b over rows) and a reduction to a scalar.
    let x = rand_tensor(&[4, 37], 60);
    let b = rand_tensor(&[37], 61);
    let f = |t: &[fpvnet::Tensor]| -> fpvnet::Result<fpvnet::Tensor> {
        let h = ew::mul(&ew::silu(&ew::add(&t[0], &t[1])?)?, &t[0])?;
        let h = ew::add(&ew::tanh(&h)?, &ew::square(&t[0])?)?;
        ew::sum_to_shape(&h, &[1])
    };
    parity("composite grads", &[x, b], 1e-4, 1e-4, |t| {
        let out = input_grads(f, t, 13)?;
        for g in &out {
            assert_eq!(g.device(), t[0].device(), "gradients stay on the inputs' device");
        }
        Ok(out)
    });
}
