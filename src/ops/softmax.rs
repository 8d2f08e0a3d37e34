//! Softmax and log-softmax along the last axis.

use super::expect_f32;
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
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// `exp(x - max) / sum(exp(x - max))` over the last axis, the row max subtracted first so large
/// inputs do not overflow. `-inf` entries get exactly 0; a row of all `-inf` gives NaN (as
/// PyTorch). NaN in a row makes that row NaN on the CPU; on the GPU it depends on the driver's
/// `max` (WGSL leaves NaN to the implementation).
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    run("softmax", x, false)
}

/// `x - max - ln(sum(exp(x - max)))` over the last axis (same conventions as [`softmax`]).
pub fn log_softmax(x: &Tensor) -> Result<Tensor> {
    run("log_softmax", x, true)
}
