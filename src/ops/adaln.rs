//! AdaLN (DiT) conditioning: the fused modulation `LN(x) * (1 + scale) + shift` and the gated
//! residual `x + gate * y`, with one conditioning vector per sample broadcast over its tokens.

use super::{expect_f32, expect_rank, same_device};
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Checks `x` `[B, L, D]` against a per-sample `[B, D]` tensor named `name`.
fn check_cond(op: &'static str, x: &Tensor, name: &str, c: &Tensor) -> Result<()> {
    let s = x.shape();
    if c.shape() != [s[0], s[2]] {
        return Err(Error::shape(op, format!("{name}: expected [{}, {}] for x {:?}, found {:?}", s[0], s[2], s, c.shape())));
    }
    Ok(())
}

/// `LN(x) * (1 + scale) + shift` for `x` `[B, L, D]` and `shift`, `scale` `[B, D]` broadcast over
/// the `L` tokens of each sample; LN is over `D` without affine, with the biased variance (as
/// PyTorch's `layer_norm`). One fused kernel: x is read and y written once.
pub fn adaln(x: &Tensor, shift: &Tensor, scale: &Tensor, eps: f32) -> Result<Tensor> {
    const OP: &str = "adaln";
    expect_f32(OP, &[x, shift, scale])?;
    expect_rank(OP, "x", x, 3)?;
    check_cond(OP, x, "shift", shift)?;
    check_cond(OP, x, "scale", scale)?;
    let dev = same_device(OP, &[x, shift, scale])?;
    if !(eps >= 0.0) {
        return Err(Error::invalid(OP, format!("eps must be >= 0, found {eps}")));
    }
    let (b, l, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let storage = match dev {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::adaln::adaln(x.cpu_f32()?, l, d, shift.cpu_f32()?, scale.cpu_f32()?, eps))),
        Device::Gpu => Storage::Gpu(gpu::adaln::adaln(x.gpu_storage()?, b * l, l, d, shift.gpu_storage()?, scale.gpu_storage()?, eps)?),
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}

/// `x + gate * y` for `x`, `y` `[B, L, D]` and `gate` `[B, D]` broadcast over the tokens.
pub fn gated_residual(x: &Tensor, gate: &Tensor, y: &Tensor) -> Result<Tensor> {
    const OP: &str = "gated_residual";
    expect_f32(OP, &[x, gate, y])?;
    expect_rank(OP, "x", x, 3)?;
    if y.shape() != x.shape() {
        return Err(Error::shape(OP, format!("y: expected the shape of x {:?}, found {:?}", x.shape(), y.shape())));
    }
    check_cond(OP, x, "gate", gate)?;
    let dev = same_device(OP, &[x, gate, y])?;
    let (l, d) = (x.shape()[1], x.shape()[2]);
    let storage = match dev {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::adaln::gated_residual(x.cpu_f32()?, y.cpu_f32()?, l, d, gate.cpu_f32()?))),
        Device::Gpu => Storage::Gpu(gpu::adaln::gated_residual(x.gpu_storage()?, gate.gpu_storage()?, y.gpu_storage()?, x.numel(), l, d)?),
    };
    Ok(Tensor::from_storage(storage, x.shape(), DType::F32))
}
