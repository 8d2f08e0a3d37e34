//! Batch normalisation over the channel axis (axis 1) of `[B, C]`, `[B, C, L]` or `[B, C, H, W]`.

use super::{expect_f32, same_device};
use crate::autograd::record;
use crate::ops::elementwise as ew;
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
/// Backward (x, weight, bias; the running statistics are constants and get none):
/// `dx = dy * weight * rstd`, `dweight = sum(dy * xhat)`, `dbias = sum(dy)` over all axes but 1.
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
    let y = Tensor::from_storage(storage, x.shape(), DType::F32);
    let (xc, rm, rv, wc) = (x.clone(), running_mean.clone(), running_var.clone(), weight.cloned());
    let (has_w, has_b) = (weight.is_some(), bias.is_some());
    Ok(record(y, OP, &inputs, move |dy| {
        let (dx, dw, db) = backward(&xc, dy, &rm, &rv, wc.as_ref(), eps, false)?;
        let mut out = vec![dx, None, None];
        if has_w {
            out.push(dw);
        }
        if has_b {
            out.push(db);
        }
        Ok(out)
    }))
}

/// `[C, 1, ...]`: a per-channel tensor shaped to broadcast against `x` of rank `rank`.
fn per_channel_shape(rank: usize, c: usize) -> Vec<usize> {
    let mut s = vec![1; rank - 1];
    s[0] = c;
    s
}

/// Gradients `(dx, dweight, dbias)` of batch norm with statistics `mean`, `var` `[C]`. With
/// `train` the statistics are this batch's, and dx carries their dependence on x:
/// `dx = weight * rstd * (dy - mean(dy) - xhat * mean(dy * xhat))`, means over all axes but 1;
/// otherwise `dx = weight * rstd * dy`. On the CPU one fused kernel (`cpu::backward`); on the GPU
/// composed from elementwise ops and `sum_to_shape`. dx and dweight are computed only when their
/// input requires a gradient.
fn backward(
    x: &Tensor,
    dy: &Tensor,
    mean: &Tensor,
    var: &Tensor,
    weight: Option<&Tensor>,
    eps: f32,
    train: bool,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let need_w = weight.is_some_and(|w| w.requires_grad());
    if same_device("batch_norm_backward", &[x, dy, mean, var])? == Device::Cpu {
        let (b, c, s) = layout("batch_norm_backward", x)?;
        let w = cpu_opt(weight)?;
        let (dx, dw, db) = cpu::backward(x.cpu_f32()?, dy.cpu_f32()?, (b, c, s), mean.cpu_f32()?, var.cpu_f32()?, w, eps, train, x.requires_grad());
        let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_storage(Storage::Cpu(CpuStorage::F32(v)), shape, DType::F32);
        return Ok((dx.map(|v| t(v, x.shape())), need_w.then(|| t(dw, &[c])), Some(t(db, &[c]))));
    }
    backward_composed(x, dy, mean, var, weight, eps, train)
}

/// [`backward`] from elementwise ops and `sum_to_shape` (runs on `dy`'s device).
fn backward_composed(
    x: &Tensor,
    dy: &Tensor,
    mean: &Tensor,
    var: &Tensor,
    weight: Option<&Tensor>,
    eps: f32,
    train: bool,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let s = x.shape();
    let c = s[1];
    let n = (s.iter().product::<usize>() / c.max(1)) as f32;
    let pc = per_channel_shape(s.len(), c);
    let rstd = ew::pow_scalar(&ew::add_scalar(var, eps)?, -0.5)?.reshape_view(&pc)?;
    let xhat = ew::mul(&ew::sub(x, &mean.reshape_view(&pc)?)?, &rstd)?;
    let need_w = weight.is_some_and(|w| w.requires_grad());
    let sum_dy = ew::sum_to_shape(dy, &pc)?;
    let sum_dyx = if need_w || train { Some(ew::sum_to_shape(&ew::mul(dy, &xhat)?, &pc)?) } else { None };
    let dx = if x.requires_grad() {
        let scale = match weight {
            Some(w) => ew::mul(&rstd, &w.reshape_view(&pc)?)?,
            None => rstd.clone(),
        };
        let centred = if train {
            let sdyx = sum_dyx.as_ref().expect("computed when training");
            let t = ew::sub(dy, &ew::mul_scalar(&sum_dy, 1.0 / n)?)?;
            ew::sub(&t, &ew::mul(&xhat, &ew::mul_scalar(sdyx, 1.0 / n)?)?)?
        } else {
            dy.clone()
        };
        Some(ew::mul(&centred, &scale)?)
    } else {
        None
    };
    let dw = if need_w { Some(sum_dyx.expect("computed for dweight").reshape_view(&[c])?) } else { None };
    Ok((dx, dw, Some(sum_dy.reshape_view(&[c])?)))
}

/// Training-mode batch norm: statistics of this batch over every axis but the channel axis.
/// Returns `(y, mean [C], var [C])` where `var` is the biased variance (divided by
/// `n = B * H * W`) that normalises `y`. The running statistics are the caller's, updated as
/// PyTorch does: `running_mean = (1 - momentum) * running_mean + momentum * mean` and
/// `running_var = (1 - momentum) * running_var + momentum * var * n / (n - 1)` (the unbiased
/// variance). Like PyTorch it is an error when a channel has a single value (`n = 1`).
/// Backward (through `y`; the returned statistics are not differentiable): gradients for x,
/// weight and bias through the batch statistics, see [`backward`].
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
    let (mean, var) = (Tensor::from_storage(mean, &[c], DType::F32), Tensor::from_storage(var, &[c], DType::F32));
    let y = Tensor::from_storage(y, x.shape(), DType::F32);
    let (xc, mc, vc, wc) = (x.clone(), mean.clone(), var.clone(), weight.cloned());
    let (has_w, has_b) = (weight.is_some(), bias.is_some());
    let y = record(y, OP, &inputs, move |dy| {
        let (dx, dw, db) = backward(&xc, dy, &mc, &vc, wc.as_ref(), eps, true)?;
        let mut out = vec![dx];
        if has_w {
            out.push(dw);
        }
        if has_b {
            out.push(db);
        }
        Ok(out)
    });
    Ok((y, mean, var))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, lo, hi)
    }

    // Normalisation is smooth; eps 1e-2 on inputs in [-1, 2) with per-channel spread of order 1
    // (rstd ~ 1.5), atol 5e-3, rtol 1e-2 (truncation eps^2 f''' ~ 1e-3 at these shapes).
    #[test]
    fn gradcheck_batch_norm_train_all_ranks() {
        for shape in [vec![5, 3], vec![3, 2, 5], vec![2, 3, 3, 4]] {
            let c = shape[1];
            let (x, w, b) = (rnd(&shape, 1, -1.0, 2.0), rnd(&[c], 2, 0.5, 1.5), rnd(&[c], 3, -1.0, 1.0));
            gradcheck(|t| Ok(batch_norm_train(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)?.0), &[x.clone(), w, b], 1e-2, 5e-3, 1e-2)
                .unwrap_or_else(|e| panic!("batch_norm_train {shape:?}: {e}"));
            gradcheck(|t| Ok(batch_norm_train(&t[0], None, None, 1e-5)?.0), &[x], 1e-2, 5e-3, 1e-2)
                .unwrap_or_else(|e| panic!("batch_norm_train {shape:?} (no affine): {e}"));
        }
    }

    #[test]
    fn gradcheck_batch_norm_inference() {
        let shape = [2, 3, 3, 4];
        let (x, w, b) = (rnd(&shape, 4, -1.0, 2.0), rnd(&[3], 5, 0.5, 1.5), rnd(&[3], 6, -1.0, 1.0));
        let (rm, rv) = (rnd(&[3], 7, -0.5, 0.5), rnd(&[3], 8, 0.5, 2.0));
        let f = |t: &[Tensor]| batch_norm(&t[0], &rm, &rv, Some(&t[1]), Some(&t[2]), 1e-5);
        gradcheck(f, &[x, w, b], 1e-2, 2e-3, 1e-2).unwrap();
    }
}
