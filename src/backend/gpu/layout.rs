//! GPU data movement (`shaders/layout.wgsl`): kernels copy 32-bit words, so they serve f32 and
//! u32 tensors alike. One invocation per output element.

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::{Error, Result};

const WG: u32 = 256;
/// Dims the strided kernel takes (the ops coalesce shapes first, so this is rarely reached).
pub const MAX_RANK: usize = 8;

fn kernel(entry: &'static str) -> Kernel {
    Kernel { family: "layout", source: include_str!("../../../shaders/layout.wgsl"), entry }
}

/// A new buffer of `shape` where element `q` (multi-index `i`) is `src[base + sum_d i_d * strides_d]`.
pub fn strided_copy(src: &GpuStorage, shape: &[usize], strides: &[usize], base: usize) -> Result<GpuStorage> {
    if shape.len() > MAX_RANK {
        return Err(Error::invalid("layout", format!("at most {MAX_RANK} dims after merging, found shape {shape:?}")));
    }
    let ctx = context()?;
    let numel: usize = shape.iter().product();
    let out = ctx.alloc((numel * 4) as u64);
    let mut params = vec![0u32; 4 + 2 * MAX_RANK];
    params[0] = numel as u32;
    params[1] = base as u32;
    params[2] = shape.len() as u32;
    for (d, (&n, &s)) in shape.iter().zip(strides).enumerate() {
        params[4 + d] = n as u32;
        params[4 + MAX_RANK + d] = s as u32;
    }
    ctx.dispatch(&kernel("strided"), &[src, &out], &params, groups_1d(numel, WG));
    Ok(out)
}

/// Concatenation of `[outer, n_i, inner]` buffers along the middle axis into a new buffer: one
/// dispatch per part, each writing its own slab.
pub fn concat(parts: &[(&GpuStorage, usize)], outer: usize, inner: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let big_n: usize = parts.iter().map(|p| p.1).sum();
    let out = ctx.alloc((outer * big_n * inner * 4) as u64);
    let mut at = 0;
    for &(src, n) in parts {
        let params = [outer as u32, n as u32, inner as u32, big_n as u32, at as u32];
        ctx.dispatch(&kernel("concat_into"), &[src, &out], &params, groups_1d(outer * n * inner, WG));
        at += n;
    }
    Ok(out)
}

/// `out[o, j, :] = src[o, idx[k], :]` with `k = j`, or `o * m + j` when `batched`; indices past
/// `n - 1` are clamped to it.
pub fn gather(src: &GpuStorage, outer: usize, n: usize, inner: usize, idx: &GpuStorage, m: usize, batched: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * m * inner;
    let out = ctx.alloc((numel * 4) as u64);
    let params = [outer as u32, n as u32, inner as u32, m as u32, batched as u32];
    ctx.dispatch(&kernel("gather"), &[src, idx, &out], &params, groups_1d(numel, WG));
    Ok(out)
}

fn bw_kernel(entry: &'static str) -> Kernel {
    Kernel { family: "layout_backward", source: include_str!("../../../shaders/layout_backward.wgsl"), entry }
}

/// Backward of a slice: `dy` `[outer, len, inner]` into zeros `[outer, n, inner]` at row `start`.
pub fn slice_backward(dy: &GpuStorage, outer: usize, n: usize, inner: usize, start: usize, len: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * n * inner;
    let out = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let params = [outer as u32, n as u32, inner as u32, start as u32, len as u32];
        ctx.dispatch(&bw_kernel("slice_backward"), &[dy, &out], &params, groups_1d(numel, WG));
    }
    Ok(out)
}

/// Inner elements one `gather_backward` invocation handles (the shader's `CH`).
const GATHER_BW_CHUNK: usize = 16;

/// Backward of [`gather`] (scatter-add as a deterministic gather over the indices): new
/// `[outer, n, inner]` buffer, see the CPU twin for the semantics.
pub fn gather_backward(dy: &GpuStorage, outer: usize, n: usize, inner: usize, idx: &GpuStorage, m: usize, batched: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * n * inner;
    let out = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let chunks = inner.div_ceil(GATHER_BW_CHUNK);
        let params = [outer as u32, n as u32, inner as u32, m as u32, batched as u32, chunks as u32];
        ctx.dispatch(&bw_kernel("gather_backward"), &[dy, idx, &out], &params, groups_1d(outer * n * chunks, WG));
    }
    Ok(out)
}
