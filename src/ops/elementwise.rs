//! Elementwise ops: unary maps (activations, scalar arithmetic) and binary arithmetic with numpy
//! broadcasting (shapes are right-aligned; an axis of extent 1 stretches to the other's extent).

use super::{expect_f32, same_device};
use crate::autograd::record;
use crate::backend::cpu::elementwise as cpu;
pub use crate::backend::desc::{Binary, Side, SumToPlan, Unary};
use crate::backend::gpu::elementwise as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// The broadcast shape of `a` and `b`, or an error naming `op` and both shapes.
pub fn broadcast_shape(op: &'static str, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let rank = a.len().max(b.len());
    let mut out = vec![0; rank];
    for i in 0..rank {
        let da = if i + a.len() >= rank { a[i + a.len() - rank] } else { 1 };
        let db = if i + b.len() >= rank { b[i + b.len() - rank] } else { 1 };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return Err(Error::shape(op, format!("shapes {a:?} and {b:?} do not broadcast (axis {i}: {da} vs {db})"))),
        };
    }
    Ok(out)
}

/// Strides of a contiguous `shape` viewed in the broadcast `out` shape (0 on stretched axes).
pub fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let own = crate::tensor::strides(shape);
    let off = out.len() - shape.len();
    (0..out.len())
        .map(|i| if i < off || shape[i - off] == 1 { 0 } else { own[i - off] })
        .collect()
}

/// `op` applied to every element of `x`. Backward: dy * f'(x) (`unary_backward`).
pub fn unary(x: &Tensor, op: Unary) -> Result<Tensor> {
    let y = unary_forward(x, op)?;
    let xc = x.clone();
    Ok(record(y, op.name(), &[x], move |dy| Ok(vec![Some(unary_backward(&xc, dy, op)?)])))
}

fn unary_forward(x: &Tensor, op: Unary) -> Result<Tensor> {
    expect_f32(op.name(), &[x])?;
    let storage = match x.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::unary(x.cpu_f32()?, op))),
        Device::Gpu => Storage::Gpu(gpu::unary(x.gpu_storage()?, x.numel(), op)?),
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// The input gradient of a unary map: dy * f'(x) elementwise (`x` and `dy` of one shape). At kinks
/// it follows PyTorch: relu'(0) = abs'(0) = 0; clamp passes dy on the closed interval [lo, hi].
pub fn unary_backward(x: &Tensor, dy: &Tensor, op: Unary) -> Result<Tensor> {
    let name = "unary_backward";
    expect_f32(name, &[x, dy])?;
    let device = same_device(name, &[x, dy])?;
    if x.shape() != dy.shape() {
        return Err(Error::shape(name, format!("{}: x {:?} and dy {:?} differ", op.name(), x.shape(), dy.shape())));
    }
    let storage = match device {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::unary_backward(x.cpu_f32()?, dy.cpu_f32()?, op))),
        Device::Gpu => Storage::Gpu(gpu::unary_backward(x.gpu_storage()?, dy.gpu_storage()?, x.numel(), op)?),
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// `op(a, b)` with broadcasting. Backward: each operand's partial derivative times dy, summed over
/// the axes that operand was broadcast along ([`sum_to_shape`]).
pub fn binary(a: &Tensor, b: &Tensor, op: Binary) -> Result<Tensor> {
    let out = binary_forward(a, b, op)?;
    let (ac, bc) = (a.clone(), b.clone());
    Ok(record(out, op.name(), &[a, b], move |dy| {
        let grad = |side: Side, t: &Tensor| -> Result<Option<Tensor>> {
            if !t.requires_grad() {
                return Ok(None);
            }
            let full = match (op, side) {
                (Binary::Add, _) | (Binary::Sub, Side::Lhs) => dy.clone(),
                (Binary::Sub, Side::Rhs) => unary_forward(dy, Unary::Neg)?,
                _ => binary_backward(&ac, &bc, dy, op, side)?,
            };
            Ok(Some(sum_to_shape(&full, t.shape())?))
        };
        Ok(vec![grad(Side::Lhs, &ac)?, grad(Side::Rhs, &bc)?])
    }))
}

fn binary_forward(a: &Tensor, b: &Tensor, op: Binary) -> Result<Tensor> {
    let name = op.name();
    expect_f32(name, &[a, b])?;
    let device = same_device(name, &[a, b])?;
    let out_shape = broadcast_shape(name, a.shape(), b.shape())?;
    let sa = broadcast_strides(a.shape(), &out_shape);
    let sb = broadcast_strides(b.shape(), &out_shape);
    let storage = if crate::tensor::numel(&out_shape) == 0 {
        Storage::Cpu(CpuStorage::F32(Vec::new()))
    } else if out_shape.is_empty() {
        // Rank-0 tensors: treat as one element of rank 1.
        return binary_forward(&a.reshape_view(&[1])?, &b.reshape_view(&[1])?, op)?.reshape_view(&[]);
    } else {
        match device {
            Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::binary(a.cpu_f32()?, b.cpu_f32()?, op, &out_shape, &sa, &sb))),
            Device::Gpu => Storage::Gpu(gpu::binary(a.gpu_storage()?, b.gpu_storage()?, op, &out_shape, &sa, &sb)?),
        }
    };
    Tensor::from_storage(storage, &out_shape, DType::F32).to_device(device)
}

/// The gradient of operand `side` of `op(a, b)` over the broadcast output shape, before it is
/// summed back to that operand's shape: d op / d side * dy elementwise. `dy` has the broadcast
/// shape. Ties of maximum/minimum give each operand half, as PyTorch does.
pub fn binary_backward(a: &Tensor, b: &Tensor, dy: &Tensor, op: Binary, side: Side) -> Result<Tensor> {
    let name = "binary_backward";
    expect_f32(name, &[a, b, dy])?;
    let device = same_device(name, &[a, b, dy])?;
    let out_shape = broadcast_shape(name, a.shape(), b.shape())?;
    if dy.shape() != out_shape.as_slice() {
        return Err(Error::shape(name, format!("{}: dy {:?} is not the broadcast shape {out_shape:?} of {:?} and {:?}", op.name(), dy.shape(), a.shape(), b.shape())));
    }
    if out_shape.is_empty() {
        let v = |t: &Tensor| t.reshape_view(&[1]);
        return binary_backward(&v(a)?, &v(b)?, &v(dy)?, op, side)?.reshape_view(&[]);
    }
    let sa = broadcast_strides(a.shape(), &out_shape);
    let sb = broadcast_strides(b.shape(), &out_shape);
    let storage = if crate::tensor::numel(&out_shape) == 0 {
        return Tensor::zeros(&out_shape, device);
    } else {
        match device {
            Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::binary_backward(a.cpu_f32()?, b.cpu_f32()?, dy.cpu_f32()?, op, side, &out_shape, &sa, &sb))),
            Device::Gpu => Storage::Gpu(gpu::binary_backward(a.gpu_storage()?, b.gpu_storage()?, dy.gpu_storage()?, op, side, &out_shape, &sa, &sb)?),
        }
    };
    Ok(Tensor::from_storage(storage, &out_shape, DType::F32))
}

/// Sums `grad` over the axes along which a tensor of `shape` was broadcast to `grad`'s shape
/// (numpy rules, right-aligned), giving a tensor of `shape` on `grad`'s device. A no-copy view when
/// nothing was broadcast. Differentiable (its backward broadcasts back with an add of zeros).
pub fn sum_to_shape(grad: &Tensor, shape: &[usize]) -> Result<Tensor> {
    let name = "sum_to_shape";
    expect_f32(name, &[grad])?;
    let plan = SumToPlan::new(grad.shape(), shape).ok_or_else(|| {
        Error::shape(name, format!("shape {shape:?} does not broadcast to the gradient's shape {:?}", grad.shape()))
    })?;
    if plan.summed.is_empty() || grad.numel() == 0 {
        if grad.numel() == 0 {
            return Tensor::zeros(shape, grad.device());
        }
        let v = grad.reshape_view(shape)?;
        let src_shape = grad.shape().to_vec();
        return Ok(record(v, name, &[grad], move |dy| Ok(vec![Some(dy.reshape_view(&src_shape)?)])));
    }
    let storage = match grad.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::sum_to(grad.cpu_f32()?, &plan))),
        Device::Gpu => Storage::Gpu(gpu::sum_to(grad.gpu_storage()?, &plan)?),
    };
    let out = Tensor::from_storage(storage, shape, DType::F32);
    let src_shape = grad.shape().to_vec();
    Ok(record(out, name, &[grad], move |dy| {
        let zeros = Tensor::zeros(&src_shape, dy.device())?;
        Ok(vec![Some(binary_forward(&zeros, dy, Binary::Add)?.reshape_view(&src_shape)?)])
    }))
}

/// a + b (broadcasting).
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(a, b, Binary::Add)
}
/// a - b (broadcasting).
pub fn sub(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(a, b, Binary::Sub)
}
/// a * b (broadcasting).
pub fn mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(a, b, Binary::Mul)
}
/// a / b (broadcasting).
pub fn div(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(a, b, Binary::Div)
}
/// max(a, b) elementwise (broadcasting).
pub fn maximum(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(a, b, Binary::Maximum)
}
/// min(a, b) elementwise (broadcasting).
pub fn minimum(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    binary(a, b, Binary::Minimum)
}
/// max(x, 0).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Relu)
}
/// GELU, exact (erf) form.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::GeluErf)
}
/// GELU, tanh approximation.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::GeluTanh)
}
/// x * sigmoid(x).
pub fn silu(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Silu)
}
/// x * tanh(softplus(x)).
pub fn mish(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Mish)
}
/// e^x.
pub fn exp(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Exp)
}
/// sqrt(x).
pub fn sqrt(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Sqrt)
}
/// -x.
pub fn neg(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Neg)
}
/// tanh x.
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Tanh)
}
/// 1 / (1 + e^-x).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Sigmoid)
}
/// ln x.
pub fn log(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Log)
}
/// x^2.
pub fn square(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Square)
}
/// |x|.
pub fn abs(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Abs)
}
/// x^p.
pub fn pow_scalar(x: &Tensor, p: f32) -> Result<Tensor> {
    unary(x, Unary::PowScalar(p))
}
/// min(max(x, lo), hi).
pub fn clamp(x: &Tensor, lo: f32, hi: f32) -> Result<Tensor> {
    unary(x, Unary::Clamp(lo, hi))
}
/// ln(1 + e^x).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    unary(x, Unary::Softplus)
}
/// x + s.
pub fn add_scalar(x: &Tensor, s: f32) -> Result<Tensor> {
    unary(x, Unary::AddScalar(s))
}
/// x * s.
pub fn mul_scalar(x: &Tensor, s: f32) -> Result<Tensor> {
    unary(x, Unary::MulScalar(s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_shapes_and_errors() {
        assert_eq!(broadcast_shape("add", &[2, 1, 4], &[3, 1]).unwrap(), vec![2, 3, 4]);
        let e = broadcast_shape("add", &[2, 3], &[4]).unwrap_err().to_string();
        assert!(e.contains("add") && e.contains("[2, 3]") && e.contains("[4]"), "{e}");
        assert_eq!(broadcast_strides(&[3, 1], &[2, 3, 4]), vec![0, 1, 0]);
    }

    #[test]
    fn add_with_broadcast_on_tensors() {
        let a = Tensor::from_vec(vec![1.0, 2.0, 3.0, 4.0], &[2, 2], Device::Cpu).unwrap();
        let b = Tensor::from_vec(vec![10.0, 20.0], &[2], Device::Cpu).unwrap();
        assert_eq!(add(&a, &b).unwrap().to_vec_f32().unwrap(), vec![11.0, 22.0, 13.0, 24.0]);
        assert!(add(&a, &Tensor::zeros(&[3], Device::Cpu).unwrap()).is_err());
        let idx = Tensor::from_u32(vec![1, 2], &[2], Device::Cpu).unwrap();
        assert!(matches!(add(&a, &idx), Err(Error::DType { .. })));
    }
}
