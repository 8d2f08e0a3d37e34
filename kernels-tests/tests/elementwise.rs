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
