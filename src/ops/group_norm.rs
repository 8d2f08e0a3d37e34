//! Group normalisation over `[B, C, ...]` (channels split into equal contiguous groups).

use super::{expect_f32, same_device};
use crate::backend::cpu::group_norm as cpu;
use crate::backend::gpu::group_norm as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// PyTorch's `group_norm`: for `x` `[B, C, *]` (e.g. `[B, C, H, W]` or `[B, C, L]`), channels
/// split into `groups` consecutive groups of `C / groups`; each (sample, group) is normalised
/// by its own mean and biased variance over its channels and all trailing axes,
/// `y = (x - mean) / sqrt(var + eps) * weight[c] + bias[c]` (weight 1, bias 0 when absent).
/// Errors when `C % groups != 0` or `groups == 0` (naming both), or weight / bias is not `[C]`.
pub fn group_norm(x: &Tensor, groups: usize, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f32) -> Result<Tensor> {
    const OP: &str = "group_norm";
    let mut inputs = vec![x];
    inputs.extend(weight);
    inputs.extend(bias);
    expect_f32(OP, &inputs)?;
    let device = same_device(OP, &inputs)?;
    let shape = x.shape();
    if shape.len() < 2 {
        return Err(Error::shape(OP, format!("x: expected [B, C, ...], found {shape:?}")));
    }
    let (b, c, s) = (shape[0], shape[1], shape[2..].iter().product::<usize>());
    if groups == 0 || c % groups != 0 {
        return Err(Error::invalid(
            OP,
            format!("channels {c} (x {shape:?}) must be divisible by groups {groups} (and groups >= 1)"),
        ));
    }
    for (name, t) in [("weight", weight), ("bias", bias)] {
        if let Some(t) = t {
            if t.shape() != [c] {
                return Err(Error::shape(OP, format!("{name} must be [{c}] for x {shape:?}, found {:?}", t.shape())));
            }
        }
    }
    let storage = match device {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::group_norm(
            x.cpu_f32()?,
            (b, c, s),
            groups,
            weight.map(|t| t.cpu_f32()).transpose()?,
            bias.map(|t| t.cpu_f32()).transpose()?,
            eps,
        ))),
        Device::Gpu => Storage::Gpu(gpu::group_norm(
            x.gpu_storage()?,
            (b, c, s),
            groups,
            weight.map(|t| t.gpu_storage()).transpose()?,
            bias.map(|t| t.gpu_storage()).transpose()?,
            eps,
        )?),
    };
    Ok(Tensor::from_storage(storage, shape, DType::F32))
}
