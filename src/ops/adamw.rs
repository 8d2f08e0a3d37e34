//! Optimiser ops: the fused AdamW step and the EMA update, on the parameters' device. They never
//! record a backward (optimiser state is not differentiated through).

use super::{expect_f32, same_device};
use crate::backend::cpu::adamw as cpu;
pub use crate::backend::desc::AdamWStep;
use crate::backend::gpu::adamw as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// One AdamW step (PyTorch `AdamW` semantics) on a parameter `p` with gradient `g` and moments
/// `m`, `v` (all one shape, one device): with `g' = g * scale`,
/// `m' = b1 m + (1 - b1) g'`, `v' = b2 v + (1 - b2) g'^2`,
/// `p' = p (1 - lr wd) - (lr / bc1) m' / (sqrt(v') / sqrt(bc2) + eps)`. `scale`, when given, is a
/// one-element tensor on the same device (the clipping factor), read on the device so no host
/// sync is needed. Returns `(p', m', v')` as new tensors.
pub fn adamw_step(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor, scale: Option<&Tensor>, h: &AdamWStep) -> Result<(Tensor, Tensor, Tensor)> {
    const OP: &str = "adamw_step";
    let mut inputs = vec![p, g, m, v];
    inputs.extend(scale);
    expect_f32(OP, &inputs)?;
    let device = same_device(OP, &inputs)?;
    for (name, t) in [("grad", g), ("m", m), ("v", v)] {
        if t.shape() != p.shape() {
            return Err(Error::shape(OP, format!("{name} {:?} does not match the parameter {:?}", t.shape(), p.shape())));
        }
    }
    if let Some(s) = scale {
        if s.numel() != 1 {
            return Err(Error::shape(OP, format!("scale must have one element, found shape {:?}", s.shape())));
        }
    }
    let n = p.numel();
    let (po, mo, vo) = match device {
        Device::Cpu => {
            let s = match scale {
                Some(s) => s.cpu_f32()?[0],
                None => 1.0,
            };
            let (a, b, c) = cpu::adamw(p.cpu_f32()?, g.cpu_f32()?, m.cpu_f32()?, v.cpu_f32()?, s, h);
            (Storage::Cpu(CpuStorage::F32(a)), Storage::Cpu(CpuStorage::F32(b)), Storage::Cpu(CpuStorage::F32(c)))
        }
        Device::Gpu => {
            if n == 0 {
                return Ok((p.clone(), m.clone(), v.clone()));
            }
            let sc = scale.map(|s| s.gpu_storage()).transpose()?;
            let (a, b, c) = gpu::adamw(p.gpu_storage()?, g.gpu_storage()?, m.gpu_storage()?, v.gpu_storage()?, sc, n, h)?;
            (Storage::Gpu(a), Storage::Gpu(b), Storage::Gpu(c))
        }
    };
    let sh = p.shape();
    Ok((Tensor::from_storage(po, sh, DType::F32), Tensor::from_storage(mo, sh, DType::F32), Tensor::from_storage(vo, sh, DType::F32)))
}

/// The EMA update `shadow + (1 - decay) (p - shadow)` (PyTorch's `lerp_`), one shape, one device.
pub fn ema_update(shadow: &Tensor, p: &Tensor, decay: f32) -> Result<Tensor> {
    const OP: &str = "ema_update";
    expect_f32(OP, &[shadow, p])?;
    let device = same_device(OP, &[shadow, p])?;
    if shadow.shape() != p.shape() {
        return Err(Error::shape(OP, format!("shadow {:?} does not match the parameter {:?}", shadow.shape(), p.shape())));
    }
    let storage = match device {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::ema(shadow.cpu_f32()?, p.cpu_f32()?, decay))),
        Device::Gpu => {
            if p.numel() == 0 {
                return Ok(p.detach());
            }
            Storage::Gpu(gpu::ema(shadow.gpu_storage()?, p.gpu_storage()?, p.numel(), decay)?)
        }
    };
    Ok(Tensor::from_storage(storage, p.shape(), DType::F32))
}
