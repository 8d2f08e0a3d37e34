//! Layer norm (optional affine) and RMS norm over the last axis.

use super::{expect_f32, same_device};
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

fn check_param(op: &'static str, name: &str, x: &Tensor, p: Option<&Tensor>, d: usize) -> Result<()> {
    if let Some(p) = p {
        expect_f32(op, &[p])?;
        if p.shape() != [d] {
            return Err(Error::shape(op, format!("{name}: expected shape [{d}] for input {:?}, found {:?}", x.shape(), p.shape())));
        }
        same_device(op, &[x, p])?;
    }
    Ok(())
}

fn run(op: &'static str, x: &Tensor, w: Option<&Tensor>, b: Option<&Tensor>, eps: f32, rms: bool) -> Result<Tensor> {
    expect_f32(op, &[x])?;
    let d = *x.shape().last().ok_or_else(|| Error::shape(op, "expected at least 1-D input, found shape []"))?;
    check_param(op, "weight", x, w, d)?;
    check_param(op, "bias", x, b, d)?;
    if !(eps >= 0.0) {
        return Err(Error::invalid(op, format!("eps must be >= 0, found {eps}")));
    }
    let rows = if d == 0 { 0 } else { x.numel() / d };
    let storage = match x.device() {
        Device::Cpu => {
            let w = w.map(|t| t.cpu_f32()).transpose()?;
            let b = b.map(|t| t.cpu_f32()).transpose()?;
            Storage::Cpu(CpuStorage::F32(cpu::layer_norm::normalize(x.cpu_f32()?, d, w, b, eps, rms)))
        }
        Device::Gpu => {
            let w = w.map(|t| t.gpu_storage()).transpose()?;
            let b = b.map(|t| t.gpu_storage()).transpose()?;
            Storage::Gpu(gpu::layer_norm::normalize(x.gpu_storage()?, rows, d, w, b, eps, rms)?)
        }
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// `(x - mean) / sqrt(var + eps) * weight + bias` over the last axis `D`, with the biased
/// variance (as PyTorch's `layer_norm`); `weight` and `bias` are `[D]` and each optional.
pub fn layer_norm(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f32) -> Result<Tensor> {
    run("layer_norm", x, weight, bias, eps, false)
}

/// `x / sqrt(mean(x^2) + eps) * weight` over the last axis `D` (`weight` `[D]`, optional).
pub fn rms_norm(x: &Tensor, weight: Option<&Tensor>, eps: f32) -> Result<Tensor> {
    run("rms_norm", x, weight, None, eps, true)
}
