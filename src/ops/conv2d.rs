//! 2-D convolution (NCHW, groups = 1, zero padding).

use super::{expect_f32, expect_rank, same_device};
use crate::backend::cpu::conv2d as cpu;
pub use crate::backend::cpu::conv2d::Conv2dGeom;
use crate::backend::gpu::conv2d as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Cross-correlation as PyTorch's `conv2d` (groups = 1): `x` `[B, C, H, W]`, `weight`
/// `[O, C, kh, kw]`, optional `bias` `[O]` -> `[B, O, Ho, Wo]` with
/// `Ho = (H + 2 padding - kh) / stride + 1` (floor) and likewise `Wo`;
/// `y[b,o,i,j] = bias[o] + sum_{c,ki,kj} x[b, c, i*stride + ki - padding, j*stride + kj - padding] * weight[o,c,ki,kj]`,
/// taps in the padding reading 0. Errors (naming the shapes) on a channel mismatch, a kernel
/// larger than the padded input, a zero stride, a bias that is not `[O]`, mixed devices.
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
    Ok(Tensor::from_storage(storage, &out_shape, DType::F32))
}
