//! Elementwise ops: unary maps (activations, scalar arithmetic) and binary arithmetic with numpy
//! broadcasting (shapes are right-aligned; an axis of extent 1 stretches to the other's extent).

use super::{expect_f32, same_device};
use crate::backend::cpu::elementwise as cpu;
pub use crate::backend::cpu::elementwise::{Binary, Unary};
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

/// `op` applied to every element of `x`.
pub fn unary(x: &Tensor, op: Unary) -> Result<Tensor> {
    expect_f32("unary", &[x])?;
    let storage = match x.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::unary(x.cpu_f32()?, op))),
        Device::Gpu => Storage::Gpu(gpu::unary(x.gpu_storage()?, x.numel(), op)?),
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// `op(a, b)` with broadcasting.
pub fn binary(a: &Tensor, b: &Tensor, op: Binary) -> Result<Tensor> {
    let name = match op {
        Binary::Add => "add",
        Binary::Sub => "sub",
        Binary::Mul => "mul",
        Binary::Div => "div",
        Binary::Maximum => "maximum",
        Binary::Minimum => "minimum",
    };
    expect_f32(name, &[a, b])?;
    let device = same_device(name, &[a, b])?;
    let out_shape = broadcast_shape(name, a.shape(), b.shape())?;
    let sa = broadcast_strides(a.shape(), &out_shape);
    let sb = broadcast_strides(b.shape(), &out_shape);
    let storage = if crate::tensor::numel(&out_shape) == 0 {
        Storage::Cpu(CpuStorage::F32(Vec::new()))
    } else if out_shape.is_empty() {
        // Rank-0 tensors: treat as one element of rank 1.
        return binary(&a.reshape_view(&[1])?, &b.reshape_view(&[1])?, op)?.reshape_view(&[]);
    } else {
        match device {
            Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::binary(a.cpu_f32()?, b.cpu_f32()?, op, &out_shape, &sa, &sb))),
            Device::Gpu => Storage::Gpu(gpu::binary(a.gpu_storage()?, b.gpu_storage()?, op, &out_shape, &sa, &sb)?),
        }
    };
    Tensor::from_storage(storage, &out_shape, DType::F32).to_device(device)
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
