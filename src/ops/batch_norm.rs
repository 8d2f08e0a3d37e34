//! Batch normalisation over the channel axis (axis 1) of `[B, C]`, `[B, C, L]` or `[B, C, H, W]`.

use super::{expect_f32, same_device};
use crate::backend::cpu::batch_norm as cpu;
use crate::backend::gpu::batch_norm as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// `(b, c, s)` of `x`, or an error for ranks outside 2..=4.
fn layout(op: &'static str, x: &Tensor) -> Result<(usize, usize, usize)> {
    let s = x.shape();
    if !(2..=4).contains(&s.len()) {
        return Err(Error::shape(op, format!("x: expected [B, C], [B, C, L] or [B, C, H, W], found {s:?}")));
    }
    Ok((s[0], s[1], s[2..].iter().product()))
}

/// Errors unless each present per-channel tensor is `[c]`.
fn expect_per_channel(op: &'static str, x: &Tensor, c: usize, named: &[(&str, Option<&Tensor>)]) -> Result<()> {
    for (name, t) in named {
        if let Some(t) = t {
            if t.shape() != [c] {
                return Err(Error::shape(
                    op,
                    format!("{name} must be [{c}] for x {:?} (one per channel), found {:?}", x.shape(), t.shape()),
                ));
            }
        }
    }
    Ok(())
}

fn gpu_opt(t: Option<&Tensor>) -> Result<Option<&crate::backend::gpu::GpuStorage>> {
    t.map(|t| t.gpu_storage()).transpose()
}

fn cpu_opt(t: Option<&Tensor>) -> Result<Option<&[f32]>> {
    t.map(|t| t.cpu_f32()).transpose()
}

/// Inference-mode batch norm with running statistics, as PyTorch's `batch_norm(training=False)`:
/// `y = (x - running_mean[c]) / sqrt(running_var[c] + eps) * weight[c] + bias[c]`
/// (weight 1 and bias 0 when absent); every per-channel tensor is `[C]`.
pub fn batch_norm(
    x: &Tensor,
    running_mean: &Tensor,
    running_var: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f32,
) -> Result<Tensor> {
    const OP: &str = "batch_norm";
    let mut inputs = vec![x, running_mean, running_var];
    inputs.extend(weight);
    inputs.extend(bias);
    expect_f32(OP, &inputs)?;
    let device = same_device(OP, &inputs)?;
    let (b, c, s) = layout(OP, x)?;
    expect_per_channel(
        OP,
        x,
        c,
        &[("running_mean", Some(running_mean)), ("running_var", Some(running_var)), ("weight", weight), ("bias", bias)],
    )?;
    let storage = match device {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::normalize(
            x.cpu_f32()?,
            (b, c, s),
            running_mean.cpu_f32()?,
            running_var.cpu_f32()?,
            cpu_opt(weight)?,
            cpu_opt(bias)?,
            eps,
        ))),
        Device::Gpu => Storage::Gpu(gpu::normalize(
            x.gpu_storage()?,
            (b, c, s),
            running_mean.gpu_storage()?,
            running_var.gpu_storage()?,
            gpu_opt(weight)?,
            gpu_opt(bias)?,
            eps,
        )?),
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// Training-mode batch norm: statistics of this batch over every axis but the channel axis.
/// Returns `(y, mean [C], var [C])` where `var` is the biased variance (divided by
/// `n = B * H * W`) that normalises `y`. The running statistics are the caller's, updated as
/// PyTorch does: `running_mean = (1 - momentum) * running_mean + momentum * mean` and
/// `running_var = (1 - momentum) * running_var + momentum * var * n / (n - 1)` (the unbiased
/// variance). Like PyTorch it is an error when a channel has a single value (`n = 1`).
pub fn batch_norm_train(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f32) -> Result<(Tensor, Tensor, Tensor)> {
    const OP: &str = "batch_norm_train";
    let mut inputs = vec![x];
    inputs.extend(weight);
    inputs.extend(bias);
    expect_f32(OP, &inputs)?;
    let device = same_device(OP, &inputs)?;
    let (b, c, s) = layout(OP, x)?;
    expect_per_channel(OP, x, c, &[("weight", weight), ("bias", bias)])?;
    if b * s < 2 && c > 0 {
        return Err(Error::invalid(
            OP,
            format!("expected more than 1 value per channel when training, x is {:?}", x.shape()),
        ));
    }
    let (y, mean, var) = match device {
        Device::Cpu => {
            let xv = x.cpu_f32()?;
            let (mean, var) = cpu::stats(xv, (b, c, s));
            let y = cpu::normalize(xv, (b, c, s), &mean, &var, cpu_opt(weight)?, cpu_opt(bias)?, eps);
            (Storage::Cpu(CpuStorage::F32(y)), Storage::Cpu(CpuStorage::F32(mean)), Storage::Cpu(CpuStorage::F32(var)))
        }
        Device::Gpu => {
            let xg = x.gpu_storage()?;
            let (mean, var) = gpu::stats(xg, (b, c, s))?;
            let y = gpu::normalize(xg, (b, c, s), &mean, &var, gpu_opt(weight)?, gpu_opt(bias)?, eps)?;
            (Storage::Gpu(y), Storage::Gpu(mean), Storage::Gpu(var))
        }
    };
    Ok((
        Tensor::from_storage(y, x.shape(), DType::F32),
        Tensor::from_storage(mean, &[c], DType::F32),
        Tensor::from_storage(var, &[c], DType::F32),
    ))
}
