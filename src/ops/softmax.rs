//! Softmax and log-softmax along the last axis.

use super::expect_f32;
use crate::autograd::record;
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

fn rows_of(op: &'static str, x: &Tensor) -> Result<(usize, usize)> {
    expect_f32(op, &[x])?;
    let d = *x.shape().last().ok_or_else(|| Error::shape(op, "expected at least 1-D, found a scalar shape []"))?;
    Ok((if d == 0 { 0 } else { x.numel() / d }, d))
}

fn run(op: &'static str, x: &Tensor, log: bool) -> Result<Tensor> {
    let (rows, d) = rows_of(op, x)?;
    let storage = match x.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::softmax::softmax(x.cpu_f32()?, d, log))),
        Device::Gpu => Storage::Gpu(gpu::softmax::softmax(x.gpu_storage()?, rows, d, log)?),
    };
    let y = Tensor::from_storage(storage, x.shape(), DType::F32);
    // The backward needs only the output; this handle carries no node, so no cycle.
    let yc = y.clone();
    Ok(record(y, op, &[x], move |dy| Ok(vec![Some(softmax_backward(&yc, dy, rows, d, log)?)])))
}

/// The input gradient from the forward output `y` and the upstream gradient `dy` (one kernel).
fn softmax_backward(y: &Tensor, dy: &Tensor, rows: usize, d: usize, log: bool) -> Result<Tensor> {
    let storage = match y.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::softmax::softmax_backward(y.cpu_f32()?, dy.cpu_f32()?, d, log))),
        Device::Gpu => Storage::Gpu(gpu::softmax::softmax_backward(y.gpu_storage()?, dy.gpu_storage()?, rows, d, log)?),
    };
    Ok(Tensor::from_storage(storage, y.shape(), DType::F32))
}

/// `exp(x - max) / sum(exp(x - max))` over the last axis, the row max subtracted first so large
/// inputs do not overflow. `-inf` entries get exactly 0; a row of all `-inf` gives NaN (as
/// PyTorch). NaN in a row makes that row NaN on the CPU; on the GPU it depends on the driver's
/// `max` (WGSL leaves NaN to the implementation). Backward: `y * (dy - sum(dy * y))` per row
/// (`-inf` entries, with y = 0, get zero gradient).
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    run("softmax", x, false)
}

/// `x - max - ln(sum(exp(x - max)))` over the last axis (same conventions as [`softmax`]).
/// Backward: `dy - exp(y) * sum(dy)` per row.
pub fn log_softmax(x: &Tensor) -> Result<Tensor> {
    run("log_softmax", x, true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64, scale: f32) -> Tensor {
        let v = crate::testutil::rand_vec(shape.iter().product(), seed, -1.0, 1.0);
        Tensor::from_vec(v.into_iter().map(|x| scale * x).collect(), shape, Device::Cpu).unwrap()
    }

    // Smooth functions of O(1) inputs: eps 1e-2 (truncation ~ eps^2 times the third derivative, ~1e-4), atol 2e-3,
    // rtol 1e-2; inputs in [-3, 3) so rows are far from uniform.
    #[test]
    fn gradcheck_softmax_and_log_softmax() {
        for shape in [&[1usize, 1][..], &[5], &[3, 7], &[2, 3, 4]] {
            let x = rnd(shape, 3 + shape.len() as u64, 3.0);
            gradcheck(|t| softmax(&t[0]), &[x.clone()], 1e-2, 2e-3, 1e-2).unwrap_or_else(|e| panic!("softmax {shape:?}: {e}"));
            gradcheck(|t| log_softmax(&t[0]), &[x], 1e-2, 2e-3, 1e-2).unwrap_or_else(|e| panic!("log_softmax {shape:?}: {e}"));
        }
    }

    #[test]
    fn masked_entries_get_zero_gradient() {
        let x = Tensor::from_vec(vec![0.5, f32::NEG_INFINITY, -0.25], &[1, 3], Device::Cpu).unwrap();
        x.set_requires_grad(true);
        let w = Tensor::from_vec(vec![1.0, 2.0, -1.0], &[1, 3], Device::Cpu).unwrap();
        let y = softmax(&x).unwrap();
        let g = crate::autograd::backward_with(&y, &w).unwrap();
        let gx = g.get(&x).unwrap().to_vec_f32().unwrap();
        assert_eq!(gx[1], 0.0);
        assert!(gx.iter().all(|v| v.is_finite()) && (gx[0] + gx[2]).abs() < 1e-6, "{gx:?}");
    }
}
