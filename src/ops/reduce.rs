//! Reductions along one axis: `sum`, `mean`, `max` (with argmax) and `sum_all`.
//!
//! Any axis of any rank: the input is viewed as `[outer, n, inner]` with `n` the reduced axis.
//! Sums accumulate in f32 on the GPU (tree order) and in f32 blocks combined in f64 on the CPU,
//! so the backends agree to about `1e-6 * sum |x|`.

use super::expect_f32;
use super::{elementwise as ew, layout};
use crate::autograd::record;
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
    let out = match x.device() {
        Device::Cpu => wrap_f32(cpu::reduce::sum(x.cpu_f32()?, outer, n, inner, div), &shape),
        Device::Gpu => Tensor::from_storage(
            Storage::Gpu(gpu::reduce::sum(x.gpu_storage()?, outer, n, inner, div)?),
            &shape,
            DType::F32,
        ),
    };
    let (src, keep) = (x.shape().to_vec(), reduced_shape(x.shape(), axis, true));
    Ok(record(out, op, &[x], move |dy| {
        // Scale the small reduced gradient before broadcasting it back over the axis.
        let g = if mean { ew::mul_scalar(dy, 1.0 / div)? } else { dy.clone() };
        Ok(vec![Some(layout::broadcast_to(&g.reshape_view(&keep)?, &src)?)])
    }))
}

/// Sum over `axis` (the axis is dropped, or kept with size 1 when `keepdim`). An empty axis sums to 0.
/// Backward: the gradient broadcast back over the axis.
pub fn sum(x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    sum_or_mean("sum", x, axis, keepdim, false)
}

/// Mean over `axis` (sum divided by the axis length); an empty axis is an error. Backward: the
/// gradient divided by the axis length, broadcast back over the axis.
pub fn mean(x: &Tensor, axis: usize, keepdim: bool) -> Result<Tensor> {
    sum_or_mean("mean", x, axis, keepdim, true)
}

/// Maximum over `axis` and its index as U32 (ties go to the lowest index). NaN propagates as in
/// PyTorch: a slice containing NaN has maximum NaN and the index of its first NaN, on both
/// backends (the GPU tests NaN on the bits, since WGSL may fold `v != v`). An empty axis is an error.
/// Backward (values only; the indices get none): the whole gradient goes to the argmax element,
/// so ties send it to the lowest index only (PyTorch's `max(dim)` does the same).
pub fn max(x: &Tensor, axis: usize, keepdim: bool) -> Result<(Tensor, Tensor)> {
    expect_f32("max", &[x])?;
    let (outer, n, inner) = split_axis("max", x.shape(), axis)?;
    if n == 0 {
        return Err(Error::invalid("max", format!("max over an empty axis {axis} of shape {:?}", x.shape())));
    }
    let shape = reduced_shape(x.shape(), axis, keepdim);
    let (vals, idx) = match x.device() {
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
    };
    let (ic, src) = (idx.clone(), x.shape().to_vec());
    let vals = record(vals, "max", &[x], move |dy| {
        let storage = match dy.device() {
            Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::reduce::max_backward(dy.cpu_f32()?, ic.cpu_u32()?, outer, n, inner))),
            Device::Gpu => Storage::Gpu(gpu::reduce::max_backward(dy.gpu_storage()?, ic.gpu_storage()?, outer, n, inner)?),
        };
        Ok(vec![Some(Tensor::from_storage(storage, &src, DType::F32))])
    });
    Ok((vals, idx))
}

/// Sum of every element as a tensor of shape `[1]` (0 for an empty tensor). Backward: the
/// gradient broadcast to `x`'s shape.
pub fn sum_all(x: &Tensor) -> Result<Tensor> {
    expect_f32("sum_all", &[x])?;
    let out = match x.device() {
        Device::Cpu => wrap_f32(vec![cpu::reduce::sum_all(x.cpu_f32()?)], &[1]),
        Device::Gpu => {
            Tensor::from_storage(Storage::Gpu(gpu::reduce::sum_all(x.gpu_storage()?, x.numel())?), &[1], DType::F32)
        }
    };
    let src = x.shape().to_vec();
    Ok(record(out, "sum_all", &[x], move |dy| {
        let ones = vec![1usize; src.len()];
        Ok(vec![Some(layout::broadcast_to(&dy.reshape_view(&ones)?, &src)?)])
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, -1.0, 1.0)
    }

    // sum, mean and sum_all are linear: eps 1e-2, atol 1e-3, rtol 1e-2 (only f32 rounding of the
    // loss). max is piecewise linear; the inputs are distinct values at least 2e-2 apart per slice
    // (a shuffled grid), so an eps of 5e-3 never changes the argmax.
    #[test]
    fn gradcheck_sum_mean_sum_all_every_axis() {
        let x = rnd(&[3, 4, 5], 1);
        for axis in 0..3 {
            for keepdim in [false, true] {
                gradcheck(|t| sum(&t[0], axis, keepdim), &[x.clone()], 1e-2, 1e-3, 1e-2).unwrap();
                gradcheck(|t| mean(&t[0], axis, keepdim), &[x.clone()], 1e-2, 1e-3, 1e-2).unwrap();
            }
        }
        gradcheck(|t| sum_all(&t[0]), &[x], 1e-2, 1e-3, 1e-2).unwrap();
        let scalar = Tensor::from_vec(vec![0.5], &[], Device::Cpu).unwrap();
        gradcheck(|t| sum_all(&t[0]), &[scalar], 1e-2, 1e-3, 1e-2).unwrap();
    }

    #[test]
    fn gradcheck_max_every_axis() {
        let n = 3 * 4 * 5;
        let v: Vec<f32> = (0..n).map(|i| ((i * 37) % n) as f32 * 0.02 - 0.6).collect();
        let x = Tensor::from_vec(v, &[3, 4, 5], Device::Cpu).unwrap();
        for axis in 0..3 {
            for keepdim in [false, true] {
                gradcheck(|t| Ok(max(&t[0], axis, keepdim)?.0), &[x.clone()], 5e-3, 1e-3, 1e-2).unwrap();
            }
        }
    }

    #[test]
    fn max_ties_send_the_gradient_to_the_first_index() {
        let x = Tensor::from_vec(vec![1.0, 3.0, 3.0, 2.0], &[4], Device::Cpu).unwrap();
        x.set_requires_grad(true);
        let g = crate::autograd::backward(&max(&x, 0, false).unwrap().0).unwrap();
        assert_eq!(g.get(&x).unwrap().to_vec_f32().unwrap(), vec![0.0, 1.0, 0.0, 0.0]);
    }
}
