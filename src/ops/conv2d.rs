//! 2-D convolution (NCHW, groups = 1, zero padding).

use super::{expect_f32, expect_rank, same_device};
use crate::autograd::record;
use crate::backend::cpu::conv2d as cpu;
pub use crate::backend::desc::Conv2dGeom;
use crate::backend::gpu::conv2d as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Cross-correlation as PyTorch's `conv2d` (groups = 1): `x` `[B, C, H, W]`, `weight`
/// `[O, C, kh, kw]`, optional `bias` `[O]` -> `[B, O, Ho, Wo]` with
/// `Ho = (H + 2 padding - kh) / stride + 1` (floor) and likewise `Wo`;
/// `y[b,o,i,j] = bias[o] + sum_{c,ki,kj} x[b, c, i*stride + ki - padding, j*stride + kj - padding] * weight[o,c,ki,kj]`,
/// taps in the padding reading 0. Errors (naming the shapes) on a channel mismatch, a kernel
/// larger than the padded input, a zero stride, a bias that is not `[O]`, mixed devices.
/// Backward: `dx` is the transposed convolution of `dy` with `weight` ([`conv2d_backward_input`]),
/// `dweight = dy x im2col(x)^T` summed over the batch ([`conv2d_backward_weight`]),
/// `dbias = sum(dy)` over batch and pixels.
pub fn conv2d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize) -> Result<Tensor> {
    const OP: &str = "conv2d";
    let mut inputs = vec![x, weight];
    inputs.extend(bias);
    expect_f32(OP, &inputs)?;
    let device = same_device(OP, &inputs)?;
    expect_rank(OP, "x", x, 4)?;
    expect_rank(OP, "weight", weight, 4)?;
    let (xs, ws) = (x.shape(), weight.shape());
    if xs[1] != ws[1] {
        return Err(Error::shape(
            OP,
            format!("x {xs:?} has {} channels but weight {ws:?} expects {} (weight is [O, C, kh, kw])", xs[1], ws[1]),
        ));
    }
    if let Some(b) = bias {
        if b.shape() != [ws[0]] {
            return Err(Error::shape(OP, format!("bias must be [{}] for weight {ws:?}, found {:?}", ws[0], b.shape())));
        }
    }
    if stride == 0 {
        return Err(Error::invalid(OP, format!("stride must be at least 1, found 0 (x {xs:?}, weight {ws:?})")));
    }
    let g = Conv2dGeom::new([xs[0], xs[1], xs[2], xs[3]], [ws[0], ws[1], ws[2], ws[3]], stride, padding).ok_or_else(|| {
        Error::shape(
            OP,
            format!(
                "kernel {}x{} does not fit the padded input {}x{} (x {xs:?}, weight {ws:?}, padding {padding})",
                ws[2],
                ws[3],
                xs[2] + 2 * padding,
                xs[3] + 2 * padding
            ),
        )
    })?;
    let out_shape = [g.b, g.o, g.ho, g.wo];
    let storage = match device {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::conv2d(
            x.cpu_f32()?,
            weight.cpu_f32()?,
            bias.map(|b| b.cpu_f32()).transpose()?,
            &g,
        ))),
        Device::Gpu => Storage::Gpu(gpu::conv2d(
            x.gpu_storage()?,
            weight.gpu_storage()?,
            bias.map(|b| b.gpu_storage()).transpose()?,
            &g,
        )?),
    };
    let y = Tensor::from_storage(storage, &out_shape, DType::F32);
    let (xc, wc, has_bias) = (x.clone(), weight.clone(), bias.is_some());
    Ok(record(y, OP, &inputs, move |dy| {
        let dx = if xc.requires_grad() { Some(conv2d_backward_input(dy, &wc, &g)?) } else { None };
        let dw = if wc.requires_grad() { Some(conv2d_backward_weight(&xc, dy, &g)?) } else { None };
        let mut out = vec![dx, dw];
        if has_bias {
            out.push(Some(crate::ops::elementwise::sum_to_shape(dy, &[g.o, 1, 1])?.reshape_view(&[g.o])?));
        }
        Ok(out)
    }))
}

/// The input gradient `[B, C, H, W]` of [`conv2d`] with geometry `g`, from `dy` `[B, O, Ho, Wo]`
/// and `weight` (same device): `dx[b,c,iy,ix] = sum dy[b,o,oy,ox] * weight[o,c,ki,kj]` over the
/// taps with `oy*stride + ki - padding = iy` and likewise for x.
pub fn conv2d_backward_input(dy: &Tensor, weight: &Tensor, g: &Conv2dGeom) -> Result<Tensor> {
    let storage = match same_device("conv2d_backward_input", &[dy, weight])? {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::conv2d_backward_input(dy.cpu_f32()?, weight.cpu_f32()?, g))),
        Device::Gpu => Storage::Gpu(gpu::conv2d_backward_input(dy.gpu_storage()?, weight.gpu_storage()?, g)?),
    };
    Ok(Tensor::from_storage(storage, &[g.b, g.c, g.h, g.w], DType::F32))
}

/// The weight gradient `[O, C, kh, kw]` of [`conv2d`] with geometry `g`, from `x` and `dy`:
/// `dw[o,c,ki,kj] = sum_{b,oy,ox} dy[b,o,oy,ox] * x[b, c, oy*stride + ki - padding, ox*stride + kj - padding]`.
pub fn conv2d_backward_weight(x: &Tensor, dy: &Tensor, g: &Conv2dGeom) -> Result<Tensor> {
    let storage = match same_device("conv2d_backward_weight", &[x, dy])? {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::conv2d_backward_weight(x.cpu_f32()?, dy.cpu_f32()?, g))),
        Device::Gpu => Storage::Gpu(gpu::conv2d_backward_weight(x.gpu_storage()?, dy.gpu_storage()?, g)?),
    };
    Ok(Tensor::from_storage(storage, &[g.o, g.c, g.kh, g.kw], DType::F32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, -1.0, 1.0)
    }

    // conv2d is bilinear, so central differences are exact up to rounding: eps 1e-2, atol 2e-3,
    // rtol 1e-2. Cases: ResNet stem (7x7/2 p3), 3x3/1 p1 (with >= 16 channels: the Winograd
    // forward and the flipped-kernel adjoint), 3x3/2 p1, 1x1/2 downsample, odd sizes.
    #[test]
    fn gradcheck_resnet_cases() {
        for (xs, ws, s, p) in [
            ([1, 2, 9, 8], [3, 2, 7, 7], 2, 3),
            ([1, 16, 4, 3], [16, 16, 3, 3], 1, 1),
            ([2, 3, 5, 6], [4, 3, 3, 3], 1, 1),
            ([2, 3, 7, 5], [2, 3, 3, 3], 2, 1),
            ([2, 4, 5, 7], [3, 4, 1, 1], 2, 0),
            ([1, 2, 5, 4], [2, 2, 2, 3], 1, 0),
        ] {
            let (x, w, b) = (rnd(&xs, 1), rnd(&ws, 2), rnd(&[ws[0]], 3));
            gradcheck(|t| conv2d(&t[0], &t[1], Some(&t[2]), s, p), &[x.clone(), w.clone(), b], 1e-2, 2e-3, 1e-2)
                .unwrap_or_else(|e| panic!("conv2d x {xs:?} w {ws:?} s{s} p{p}: {e}"));
            gradcheck(|t| conv2d(&t[0], &t[1], None, s, p), &[x, w], 1e-2, 2e-3, 1e-2)
                .unwrap_or_else(|e| panic!("conv2d x {xs:?} w {ws:?} s{s} p{p} (no bias): {e}"));
        }
    }
}
