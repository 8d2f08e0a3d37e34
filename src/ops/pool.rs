//! 2-D pooling over `[B, C, H, W]`: max (with argmax for backward), average, global average.

use super::{expect_f32, expect_rank};
use crate::autograd::record;
use crate::backend::cpu::pool as cpu;
pub use crate::backend::desc::PoolGeom;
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
/// Backward (`y` only; argmax is not differentiable): each input element gathers `dy` of the
/// windows whose argmax it is (`max_pool2d_backward`, deterministic, no atomics).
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
    let (y, idx) = (Tensor::from_storage(y, &out, DType::F32), Tensor::from_storage(idx, &out, DType::U32));
    let (saved, in_shape) = (idx.clone(), s.to_vec());
    let y = record(y, "max_pool2d", &[x], move |dy| Ok(vec![Some(max_pool2d_backward(dy, &saved, &in_shape, &g)?)]));
    Ok((y, idx))
}

/// The input gradient `[B, C, H, W]` of `max_pool2d` from `dy` and its saved argmax (both
/// `[B, C, Ho, Wo]`, same device); `g` is the forward's geometry.
pub fn max_pool2d_backward(dy: &Tensor, idx: &Tensor, x_shape: &[usize], g: &PoolGeom) -> Result<Tensor> {
    let storage = match dy.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::max_pool2d_backward(dy.cpu_f32()?, idx.cpu_u32()?, g))),
        Device::Gpu => Storage::Gpu(gpu::max_pool2d_backward(dy.gpu_storage()?, idx.gpu_storage()?, g)?),
    };
    Ok(Tensor::from_storage(storage, x_shape, DType::F32))
}

/// PyTorch's `avg_pool2d` with its defaults (`count_include_pad=True`, floor mode): the window
/// sum, padded taps reading 0, divided by `kernel * kernel` always. `padding <= kernel / 2`.
/// Backward: each input element gathers `dy / kernel^2` of the windows containing it.
pub fn avg_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let g = geom("avg_pool2d", x, kernel, stride, padding)?;
    let s = x.shape();
    let storage = match x.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::avg_pool2d(x.cpu_f32()?, &g))),
        Device::Gpu => Storage::Gpu(gpu::avg_pool2d(x.gpu_storage()?, &g)?),
    };
    let y = Tensor::from_storage(storage, &[s[0], s[1], g.ho, g.wo], DType::F32);
    let in_shape = s.to_vec();
    Ok(record(y, "avg_pool2d", &[x], move |dy| {
        let storage = match dy.device() {
            Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::avg_pool2d_backward(dy.cpu_f32()?, &g))),
            Device::Gpu => Storage::Gpu(gpu::avg_pool2d_backward(dy.gpu_storage()?, &g)?),
        };
        Ok(vec![Some(Tensor::from_storage(storage, &in_shape, DType::F32))])
    }))
}

/// Mean over the spatial axes: `[B, C, H, W]` -> `[B, C]` (ResNet's final pooling).
/// Errors for an empty spatial extent (H * W = 0). Backward: `dy / (H W)` broadcast over the plane.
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
    let y = Tensor::from_storage(storage, &[s[0], s[1]], DType::F32);
    let in_shape = s.to_vec();
    Ok(record(y, OP, &[x], move |dy| {
        let scaled = crate::ops::elementwise::mul_scalar(dy, 1.0 / hw as f32)?;
        let plane = scaled.reshape_view(&[in_shape[0], in_shape[1], 1, 1])?;
        Ok(vec![Some(crate::ops::layout::broadcast_to(&plane, &in_shape)?)])
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    /// Distinct values (a shuffled ramp plus noise) so max-pool ties and near-ties never occur:
    /// neighbours differ by >= 0.05 > eps, so a perturbation never changes an argmax.
    fn distinct(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut rng = crate::testutil::Rng::new(seed);
        let mut v: Vec<f32> = (0..n).map(|i| i as f32 * 0.05 - n as f32 * 0.025).collect();
        for i in (1..n).rev() {
            v.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        Tensor::from_vec(v, shape, Device::Cpu).unwrap()
    }

    // Pooling is piecewise linear, so central differences are exact up to f32 rounding:
    // eps 1e-2 (below half the 0.05 value gap), atol 2e-3, rtol 1e-2.
    #[test]
    fn gradcheck_max_pool2d() {
        for (shape, k, s, p) in [([2, 3, 7, 6], 3, 2, 1), ([1, 2, 5, 5], 2, 2, 0), ([2, 1, 6, 7], 3, 1, 1), ([1, 1, 4, 4], 4, 4, 2)] {
            gradcheck(|t| Ok(max_pool2d(&t[0], k, s, p)?.0), &[distinct(&shape, 3)], 1e-2, 2e-3, 1e-2)
                .unwrap_or_else(|e| panic!("max_pool2d {shape:?} k{k} s{s} p{p}: {e}"));
        }
    }

    #[test]
    fn gradcheck_avg_pool2d_and_global() {
        for (shape, k, s, p) in [([2, 3, 7, 6], 3, 2, 1), ([1, 2, 5, 5], 2, 2, 0), ([2, 1, 6, 7], 3, 1, 1)] {
            gradcheck(|t| avg_pool2d(&t[0], k, s, p), &[distinct(&shape, 5)], 1e-2, 2e-3, 1e-2)
                .unwrap_or_else(|e| panic!("avg_pool2d {shape:?} k{k} s{s} p{p}: {e}"));
        }
        gradcheck(|t| global_avg_pool(&t[0]), &[distinct(&[2, 3, 4, 5], 7)], 1e-2, 2e-3, 1e-2).unwrap();
    }

    #[test]
    fn max_pool_ties_send_the_gradient_to_the_argmax_only() {
        let x = Tensor::from_vec(vec![1.0; 16], &[1, 1, 4, 4], Device::Cpu).unwrap();
        x.set_requires_grad(true);
        let (y, _) = max_pool2d(&x, 3, 2, 1).unwrap();
        let g = crate::autograd::backward(&crate::ops::elementwise::sum_to_shape(&y, &[1]).unwrap()).unwrap();
        // Windows (0,0),(0,1),(1,0),(1,1) start at -1 and 1: the first in-bounds element of each wins.
        let mut want = vec![0.0; 16];
        want[0] = 1.0;
        want[1] = 1.0;
        want[4] = 1.0;
        want[5] = 1.0;
        assert_eq!(g.get(&x).unwrap().to_vec_f32().unwrap(), want);
    }
}
