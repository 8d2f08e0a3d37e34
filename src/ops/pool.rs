//! 2-D pooling over `[B, C, H, W]`: max (with argmax for backward), average, global average.

use super::{expect_f32, expect_rank};
use crate::backend::cpu::pool as cpu;
pub use crate::backend::cpu::pool::PoolGeom;
use crate::backend::gpu::pool as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// The pooling geometry of `x` or an error naming `op` and the shape.
fn geom(op: &'static str, x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<PoolGeom> {
    expect_f32(op, &[x])?;
    expect_rank(op, "x", x, 4)?;
    let s = x.shape();
    if kernel == 0 || stride == 0 {
        return Err(Error::invalid(op, format!("kernel and stride must be at least 1, found kernel {kernel}, stride {stride} (x {s:?})")));
    }
    // PyTorch's rule: it keeps every window overlapping the input, so max never sees only padding.
    if padding > kernel / 2 {
        return Err(Error::invalid(op, format!("padding {padding} must be at most half the kernel {kernel} (x {s:?})")));
    }
    let (h, w) = (s[2], s[3]);
    if h + 2 * padding < kernel || w + 2 * padding < kernel {
        return Err(Error::shape(
            op,
            format!("kernel {kernel}x{kernel} does not fit the padded input {}x{} (x {s:?}, padding {padding})", h + 2 * padding, w + 2 * padding),
        ));
    }
    let ho = (h + 2 * padding - kernel) / stride + 1;
    let wo = (w + 2 * padding - kernel) / stride + 1;
    Ok(PoolGeom { planes: s[0] * s[1], h, w, kernel, stride, padding, ho, wo })
}

/// PyTorch's `max_pool2d(return_indices=True)` (dilation 1, floor mode): square `kernel` window,
/// `Ho = (H + 2 padding - kernel) / stride + 1`; padding counts as -inf, so only input elements
/// win. Returns `(y [B, C, Ho, Wo], argmax)` with argmax a U32 tensor of the same shape holding
/// `iy * W + ix`, the winner's flat index within its input plane; ties go to the first element
/// in row-major window order. `padding <= kernel / 2` as in PyTorch; NaN handling is unspecified.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<(Tensor, Tensor)> {
    let g = geom("max_pool2d", x, kernel, stride, padding)?;
    let s = x.shape();
    let out = [s[0], s[1], g.ho, g.wo];
    let (y, idx) = match x.device() {
        Device::Cpu => {
            let (y, i) = cpu::max_pool2d(x.cpu_f32()?, &g);
            (Storage::Cpu(CpuStorage::F32(y)), Storage::Cpu(CpuStorage::U32(i)))
        }
        Device::Gpu => {
            let (y, i) = gpu::max_pool2d(x.gpu_storage()?, &g)?;
            (Storage::Gpu(y), Storage::Gpu(i))
        }
    };
    Ok((Tensor::from_storage(y, &out, DType::F32), Tensor::from_storage(idx, &out, DType::U32)))
}

/// PyTorch's `avg_pool2d` with its defaults (`count_include_pad=True`, floor mode): the window
/// sum, padded taps reading 0, divided by `kernel * kernel` always. `padding <= kernel / 2`.
pub fn avg_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let g = geom("avg_pool2d", x, kernel, stride, padding)?;
    let s = x.shape();
    let storage = match x.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::avg_pool2d(x.cpu_f32()?, &g))),
        Device::Gpu => Storage::Gpu(gpu::avg_pool2d(x.gpu_storage()?, &g)?),
    };
    Ok(Tensor::from_storage(storage, &[s[0], s[1], g.ho, g.wo], DType::F32))
}

/// Mean over the spatial axes: `[B, C, H, W]` -> `[B, C]` (ResNet's final pooling).
/// Errors for an empty spatial extent (H * W = 0).
pub fn global_avg_pool(x: &Tensor) -> Result<Tensor> {
    const OP: &str = "global_avg_pool";
    expect_f32(OP, &[x])?;
    expect_rank(OP, "x", x, 4)?;
    let s = x.shape();
    let (planes, hw) = (s[0] * s[1], s[2] * s[3]);
    if hw == 0 {
        return Err(Error::shape(OP, format!("x {s:?} has no spatial elements to average")));
    }
    let storage = match x.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::global_avg_pool(x.cpu_f32()?, planes, hw))),
        Device::Gpu => Storage::Gpu(gpu::global_avg_pool(x.gpu_storage()?, planes, hw)?),
    };
    Ok(Tensor::from_storage(storage, &[s[0], s[1]], DType::F32))
}
