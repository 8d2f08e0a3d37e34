//! AdaLN (DiT) conditioning: the fused modulation `LN(x) * (1 + scale) + shift` and the gated
//! residual `x + gate * y`, with one conditioning vector per sample broadcast over its tokens.

use super::{elementwise as ew, expect_f32, expect_rank, layer_norm, reduce, same_device};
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
    let y = Tensor::from_storage(storage, x.shape(), DType::F32);
    let (xs, sc) = (x.clone(), scale.clone());
    Ok(crate::autograd::record(y, OP, &[x, shift, scale], move |gy| {
        // y = xhat (1 + scale) + shift: dshift = sum_L gy, dscale = sum_L gy xhat,
        // dx = LN backward of g = gy (1 + scale).
        if xs.device() == Device::Cpu {
            let (dx, dshift, dscale) = cpu::adaln::backward(xs.cpu_f32()?, gy.cpu_f32()?, l, d, sc.cpu_f32()?, eps);
            let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_storage(Storage::Cpu(CpuStorage::F32(v)), shape, DType::F32);
            return Ok(vec![Some(t(dx, &[b, l, d])), Some(t(dshift, &[b, d])), Some(t(dscale, &[b, d]))]);
        }
        let one_plus = ew::add_scalar(&sc, 1.0)?.reshape_view(&[b, 1, d])?;
        let g = ew::mul(gy, &one_plus)?;
        let dx = layer_norm::normalize_backward(&xs, &g, b * l, d, eps, false)?;
        let xhat = layer_norm::layer_norm(&xs, None, None, eps)?;
        let dscale = reduce::sum(&ew::mul(gy, &xhat)?, 1, false)?;
        let dshift = reduce::sum(gy, 1, false)?;
        Ok(vec![Some(dx), Some(dshift), Some(dscale)])
    }))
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
    let out = Tensor::from_storage(storage, x.shape(), DType::F32);
    let (gs, ys, b) = (gate.clone(), y.clone(), x.shape()[0]);
    Ok(crate::autograd::record(out, OP, &[x, gate, y], move |go| {
        // out = x + gate y: dx = go, dgate = sum_L go y, dy = go gate.
        let dgate = reduce::sum(&ew::mul(go, &ys)?, 1, false)?;
        let dy = ew::mul(go, &gs.reshape_view(&[b, 1, d])?)?;
        Ok(vec![Some(go.clone()), Some(dgate), Some(dy)])
    }))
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
    fn adaln_gradients_match_finite_differences() {
        let (x, shift, scale) = (t(&[2, 3, 6], 1, 1.5), t(&[2, 6], 2, 0.5), t(&[2, 6], 3, 0.5));
        gradcheck(|i| adaln(&i[0], &i[1], &i[2], 1e-6), &[x, shift, scale], 1e-2, 2e-2, 2e-2).unwrap();
    }

    #[test]
    fn gated_residual_gradients_match_finite_differences() {
        let (x, gate, y) = (t(&[2, 4, 5], 4, 1.0), t(&[2, 5], 5, 1.0), t(&[2, 4, 5], 6, 1.0));
        gradcheck(|i| gated_residual(&i[0], &i[1], &i[2]), &[x, gate, y], 1e-2, 2e-2, 2e-2).unwrap();
    }
}
