//! Group normalisation over `[B, C, ...]` (channels split into equal contiguous groups).

use super::{expect_f32, same_device};
use crate::autograd::record;
use crate::ops::elementwise as ew;
use crate::backend::cpu::group_norm as cpu;
use crate::backend::gpu::group_norm as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// PyTorch's `group_norm`: for `x` `[B, C, *]` (e.g. `[B, C, H, W]` or `[B, C, L]`), channels
/// split into `groups` consecutive groups of `C / groups`; each (sample, group) is normalised
/// by its own mean and biased variance over its channels and all trailing axes,
/// `y = (x - mean) / sqrt(var + eps) * weight[c] + bias[c]` (weight 1, bias 0 when absent).
/// Errors when `C % groups != 0` or `groups == 0` (naming both), or weight / bias is not `[C]`.
/// Backward (x, weight, bias): the group statistics are recomputed from x, then
/// `dx = rstd * (g - mean(g) - xhat * mean(g * xhat))` with `g = dy * weight` and means over
/// each (sample, group); `dweight = sum(dy * xhat)`, `dbias = sum(dy)` over all axes but 1.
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
    let y = Tensor::from_storage(storage, shape, DType::F32);
    let (xc, wc) = (x.clone(), weight.cloned());
    let has_b = bias.is_some();
    Ok(record(y, OP, &inputs, move |dy| {
        let (dx, dw, db) = backward(&xc, dy, groups, wc.as_ref(), eps)?;
        let mut out = vec![dx];
        if wc.is_some() {
            out.push(dw);
        }
        if has_b {
            out.push(db);
        }
        Ok(out)
    }))
}

/// `(dx, dweight, dbias)` of group norm, composed from elementwise ops and `sum_to_shape` over
/// the views `[B, G, M]` (M = C/G * spatial) and `[B, C, S]`, so it runs on `dy`'s device.
fn backward(x: &Tensor, dy: &Tensor, groups: usize, weight: Option<&Tensor>, eps: f32) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let shape = x.shape();
    let (b, c) = (shape[0], shape[1]);
    let s = shape[2..].iter().product::<usize>();
    let m = c / groups * s;
    let inv_m = 1.0 / m.max(1) as f32;
    let grouped = [b, groups, m];
    let per_group = [b, groups, 1];
    let xg = x.reshape_view(&grouped)?;
    let mean = ew::mul_scalar(&ew::sum_to_shape(&xg, &per_group)?, inv_m)?;
    let xc = ew::sub(&xg, &mean)?;
    let var = ew::mul_scalar(&ew::sum_to_shape(&ew::square(&xc)?, &per_group)?, inv_m)?;
    let rstd = ew::pow_scalar(&ew::add_scalar(&var, eps)?, -0.5)?;
    let xhat = ew::mul(&xc, &rstd)?;
    let (by_channel, pc) = ([b, c, s], [c, 1]);
    let dyc = dy.reshape_view(&by_channel)?;
    let dw = match weight {
        Some(w) if w.requires_grad() => {
            let t = ew::mul(&dyc, &xhat.reshape_view(&by_channel)?)?;
            Some(ew::sum_to_shape(&t, &pc)?.reshape_view(&[c])?)
        }
        _ => None,
    };
    let db = Some(ew::sum_to_shape(&dyc, &pc)?.reshape_view(&[c])?);
    let dx = if x.requires_grad() {
        let g = match weight {
            Some(w) => ew::mul(&dyc, &w.reshape_view(&pc)?)?.reshape_view(&grouped)?,
            None => dy.reshape_view(&grouped)?,
        };
        let mg = ew::mul_scalar(&ew::sum_to_shape(&g, &per_group)?, inv_m)?;
        let mgx = ew::mul_scalar(&ew::sum_to_shape(&ew::mul(&g, &xhat)?, &per_group)?, inv_m)?;
        let t = ew::sub(&ew::sub(&g, &mg)?, &ew::mul(&xhat, &mgx)?)?;
        Some(ew::mul(&t, &rstd)?.reshape_view(shape)?)
    } else {
        None
    };
    Ok((dx, dw, db))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, lo, hi)
    }

    // Smooth; eps 1e-2 on inputs in [-1, 2), atol 5e-3, rtol 1e-2 (as batch norm).
    #[test]
    fn gradcheck_group_norm() {
        for (shape, groups) in [(vec![2, 4, 3, 3], 2), (vec![2, 6, 5], 3), (vec![1, 4, 2, 3], 1), (vec![2, 3, 4], 3)] {
            let c = shape[1];
            let (x, w, b) = (rnd(&shape, 1, -1.0, 2.0), rnd(&[c], 2, 0.5, 1.5), rnd(&[c], 3, -1.0, 1.0));
            gradcheck(|t| group_norm(&t[0], groups, Some(&t[1]), Some(&t[2]), 1e-5), &[x.clone(), w, b], 1e-2, 5e-3, 1e-2)
                .unwrap_or_else(|e| panic!("group_norm {shape:?} g{groups}: {e}"));
            gradcheck(|t| group_norm(&t[0], groups, None, None, 1e-5), &[x], 1e-2, 5e-3, 1e-2)
                .unwrap_or_else(|e| panic!("group_norm {shape:?} g{groups} (no affine): {e}"));
        }
    }
}
