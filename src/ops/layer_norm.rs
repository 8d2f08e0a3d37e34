//! Layer norm (optional affine) and RMS norm over the last axis.

use super::{elementwise as ew, expect_f32, reduce, same_device};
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
    let y = Tensor::from_storage(storage, x.shape(), DType::F32);
    let inputs: Vec<&Tensor> = [Some(x), w, b].into_iter().flatten().collect();
    if !crate::autograd::needs_grad(&inputs) {
        return Ok(y);
    }
    let (xs, ws, has_b) = (x.clone(), w.cloned(), b.is_some());
    Ok(crate::autograd::record(y, op, &inputs, move |gy| {
        // g = dL/dxhat = gy * w; dw = sum over rows of gy * xhat; db = sum over rows of gy.
        let rows = xs.numel() / d.max(1);
        if xs.device() == Device::Cpu {
            // One fused kernel for dx, dw and db.
            let w = ws.as_ref().map(|t| t.cpu_f32()).transpose()?;
            let (dx, dw, db) = cpu::layer_norm::backward(xs.cpu_f32()?, gy.cpu_f32()?, d, w, eps, rms);
            let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_storage(Storage::Cpu(CpuStorage::F32(v)), shape, DType::F32);
            let mut out = vec![Some(t(dx, xs.shape()))];
            if ws.is_some() {
                out.push(Some(t(dw, &[d])));
            }
            if has_b {
                out.push(Some(t(db, &[d])));
            }
            return Ok(out);
        }
        let g = match &ws {
            Some(w) => ew::mul(gy, w)?,
            None => gy.clone(),
        };
        let dx = normalize_backward(&xs, &g, rows, d, eps, rms)?;
        let mut out = vec![Some(dx)];
        if ws.is_some() {
            let xhat = run(op, &xs, None, None, eps, rms)?;
            let prod = ew::mul(gy, &xhat)?.reshape_view(&[rows, d])?;
            out.push(Some(reduce::sum(&prod, 0, false)?));
        }
        if has_b {
            out.push(Some(reduce::sum(&gy.reshape_view(&[rows, d])?, 0, false)?));
        }
        Ok(out)
    }))
}

/// `dL/dx` of the normalisation alone, from `x` and `g = dL/dxhat` (rows of length `d`); the
/// statistics are recomputed from `x`. Shared by layer_norm, rms_norm and adaln.
pub fn normalize_backward(x: &Tensor, g: &Tensor, rows: usize, d: usize, eps: f32, rms: bool) -> Result<Tensor> {
    let storage = match same_device("layer_norm_backward", &[x, g])? {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::layer_norm::normalize_backward(x.cpu_f32()?, g.cpu_f32()?, d, eps, rms))),
        Device::Gpu => Storage::Gpu(gpu::layer_norm::normalize_backward(x.gpu_storage()?, g.gpu_storage()?, rows, d, eps, rms)?),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn t(shape: &[usize], seed: u64, scale: f32) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, -scale, scale)
    }

    // Central differences in f32 with eps 1e-2 on O(1) inputs: atol 2e-2, rtol 2e-2.
    #[test]
    fn layer_norm_gradients_match_finite_differences() {
        let (x, w, b) = (t(&[3, 7], 1, 1.5), t(&[7], 2, 1.0), t(&[7], 3, 1.0));
        gradcheck(|i| layer_norm(&i[0], Some(&i[1]), Some(&i[2]), 1e-5), &[x.clone(), w.clone(), b], 1e-2, 2e-2, 2e-2).unwrap();
        gradcheck(|i| layer_norm(&i[0], None, None, 1e-5), &[x.clone()], 1e-2, 2e-2, 2e-2).unwrap();
        gradcheck(|i| layer_norm(&i[0], Some(&i[1]), None, 1e-5), &[x, w], 1e-2, 2e-2, 2e-2).unwrap();
    }

    #[test]
    fn rms_norm_gradients_match_finite_differences() {
        let (x, w) = (t(&[4, 9], 4, 1.5), t(&[9], 5, 1.0));
        gradcheck(|i| rms_norm(&i[0], Some(&i[1]), 1e-6), &[x.clone(), w], 1e-2, 2e-2, 2e-2).unwrap();
        gradcheck(|i| rms_norm(&i[0], None, 1e-6), &[x], 1e-2, 2e-2, 2e-2).unwrap();
    }
}
