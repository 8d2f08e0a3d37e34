//! Reductions along one axis: `sum`, `mean`, `max` (with argmax) and `sum_all`.
//!
//! Any axis of any rank: the input is viewed as `[outer, n, inner]` with `n` the reduced axis.
//! Sums accumulate in f32 on the GPU (tree order) and in f32 blocks combined in f64 on the CPU,
//! so the backends agree to about `1e-6 * sum |x|`.

use super::expect_f32;
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// `(outer, n, inner)` of `shape` around `axis`, or an error naming `op` when the axis is out of range.
pub fn split_axis(op: &'static str, shape: &[usize], axis: usize) -> Result<(usize, usize, usize)> {
    if axis >= shape.len() {
        return Err(Error::invalid(op, format!("axis {axis} out of range for shape {shape:?} (rank {})", shape.len())));
    }
    Ok((shape[..axis].iter().product(), shape[axis], shape[axis + 1..].iter().product()))
}

fn reduced_shape(shape: &[usize], axis: usize, keepdim: bool) -> Vec<usize> {
    let mut s = shape.to_vec();
    if keepdim {
        s[axis] = 1;
    } else {
        s.remove(axis);
    }
    s
}

fn wrap_f32(v: Vec<f32>, shape: &[usize]) -> Tensor {
    Tensor::from_storage(Storage::Cpu(CpuStorage::F32(v)), shape, DType::F32)
}

fn sum_or_mean(op: &'static str, x: &Tensor, axis: usize, keepdim: bool, mean: bool) -> Result<Tensor> {
    expect_f32(op, &[x])?;
    let (outer, n, inner) = split_axis(op, x.shape(), axis)?;
    if mean && n == 0 {
        return Err(Error::invalid(op, format!("mean over an empty axis {axis} of shape {:?}", x.shape())));
    }
    let div = if mean { n as f32 } else { 1.0 };
    let shape = reduced_shape(x.shape(), axis, keepdim);
    Ok(match x.device() {
        Device::Cpu => wrap_f32(cpu::reduce::sum(x.cpu_f32()?, outer, n, inner, div), &shape),
        Device::Gpu => Tensor::from_storage(
            Storage::Gpu(gpu::reduce::sum(x.gpu_storage()?, outer, n, inner, div)?),
            &shape,
            DType::F32,
        ),
    })
}

/// Sum over `axis` (the axis is dropped, or kept with size 1 when `keepdim`). An empty axis sums to 0.
pub fn sum(x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    sum_or_mean("sum", x, axis, keepdim, false)
}

/// Mean over `axis` (sum divided by the axis length); an empty axis is an error.
pub fn mean(x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    sum_or_mean("mean", x, axis, keepdim, true)
}

/// Maximum over `axis` and its index as U32 (ties go to the lowest index). NaN propagates as in
/// PyTorch: a slice containing NaN has maximum NaN and the index of its first NaN, on both
/// backends (the GPU tests NaN on the bits, since WGSL may fold `v != v`). An empty axis is an error.
pub fn max(x: &Tensor, axis: usize, keepdim: bool) -> Result<(Tensor, Tensor)> {
    expect_f32("max", &[x])?;
    let (outer, n, inner) = split_axis("max", x.shape(), axis)?;
    if n == 0 {
        return Err(Error::invalid("max", format!("max over an empty axis {axis} of shape {:?}", x.shape())));
    }
    let shape = reduced_shape(x.shape(), axis, keepdim);
    Ok(match x.device() {
        Device::Cpu => {
            let (v, i) = cpu::reduce::max(x.cpu_f32()?, outer, n, inner);
            (wrap_f32(v, &shape), Tensor::from_storage(Storage::Cpu(CpuStorage::U32(i)), &shape, DType::U32))
        }
        Device::Gpu => {
            let (v, i) = gpu::reduce::max(x.gpu_storage()?, outer, n, inner)?;
            (
                Tensor::from_storage(Storage::Gpu(v), &shape, DType::F32),
                Tensor::from_storage(Storage::Gpu(i), &shape, DType::U32),
            )
        }
    })
}

/// Sum of every element as a tensor of shape `[1]` (0 for an empty tensor).
pub fn sum_all(x: &Tensor) -> Result<Tensor> {
    expect_f32("sum_all", &[x])?;
    Ok(match x.device() {
        Device::Cpu => wrap_f32(vec![cpu::reduce::sum_all(x.cpu_f32()?)], &[1]),
        Device::Gpu => {
            Tensor::from_storage(Storage::Gpu(gpu::reduce::sum_all(x.gpu_storage()?, x.numel())?), &[1], DType::F32)
        }
    })
}
