//! GPU data movement (`shaders/layout.wgsl`): kernels copy 32-bit words, so they serve f32 and
//! u32 tensors alike. One invocation per output element.

use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::{Error, Result};

/// Dims the strided kernel takes (the ops coalesce shapes first, so this is rarely reached).
pub use super::MAX_RANK;

crate::uniform! {
    /// `Strided` of `layout.wgsl`.
    pub(crate) struct StridedParams = "Strided" {
        numel: u32,
        base: u32,
        rank: u32,
        _pad: u32,
        sh: [u32; MAX_RANK],
        st: [u32; MAX_RANK],
    }
}

crate::uniform! {
    /// `Concat` of `layout.wgsl`.
    pub(crate) struct ConcatParams = "Concat" { outer: u32, n: u32, inner: u32, big_n: u32, at: u32 }
}

crate::uniform! {
    /// `Gather` of `layout.wgsl`.
    pub(crate) struct GatherParams = "Gather" { outer: u32, n: u32, inner: u32, m: u32, batched: u32 }
}

/// `shaders/layout.wgsl`.
pub static SHADER: Shader = Shader {
    name: "layout",
    source: include_str!("../../../shaders/layout.wgsl"),
    common: &[],
    uniforms: &[StridedParams::LAYOUT, ConcatParams::LAYOUT, GatherParams::LAYOUT],
};

fn kernel(entry: &'static str) -> Kernel {
    Kernel { shader: &SHADER, entry }
}

/// A new buffer of `shape` where element `q` (multi-index `i`) is `src[base + sum_d i_d * strides_d]`.
pub fn strided_copy(src: &GpuStorage, shape: &[usize], strides: &[usize], base: usize) -> Result<GpuStorage> {
    if shape.len() > MAX_RANK {
        return Err(Error::invalid("layout", format!("at most {MAX_RANK} dims after merging, found shape {shape:?}")));
    }
    let ctx = context()?;
    let numel: usize = shape.iter().product();
    let out = ctx.alloc((numel * 4) as u64);
    let mut params = StridedParams { numel: numel as u32, base: base as u32, rank: shape.len() as u32, ..Default::default() };
    for (d, (&n, &s)) in shape.iter().zip(strides).enumerate() {
        params.sh[d] = n as u32;
        params.st[d] = s as u32;
    }
    ctx.dispatch(&kernel("strided"), &[src, &out], &params, groups_1d(numel, WG_1D));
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
        let params = ConcatParams { outer: outer as u32, n: n as u32, inner: inner as u32, big_n: big_n as u32, at: at as u32 };
        ctx.dispatch(&kernel("concat_into"), &[src, &out], &params, groups_1d(outer * n * inner, WG_1D));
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
    let params = GatherParams { outer: outer as u32, n: n as u32, inner: inner as u32, m: m as u32, batched: batched as u32 };
    ctx.dispatch(&kernel("gather"), &[src, idx, &out], &params, groups_1d(numel, WG_1D));
    Ok(out)
}

crate::uniform! {
    /// `SliceBw` of `layout_backward.wgsl`.
    pub(crate) struct SliceBackwardParams = "SliceBw" { outer: u32, n: u32, inner: u32, start: u32, len: u32 }
}

crate::uniform! {
    /// `GatherBw` of `layout_backward.wgsl`.
    pub(crate) struct GatherBackwardParams = "GatherBw" { outer: u32, n: u32, inner: u32, m: u32, batched: u32, chunks: u32 }
}

/// `shaders/layout_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "layout_backward",
    source: include_str!("../../../shaders/layout_backward.wgsl"),
    common: &[],
    uniforms: &[SliceBackwardParams::LAYOUT, GatherBackwardParams::LAYOUT],
};

fn bw_kernel(entry: &'static str) -> Kernel {
    Kernel { shader: &BACKWARD_SHADER, entry }
}

/// Backward of a slice: `dy` `[outer, len, inner]` into zeros `[outer, n, inner]` at row `start`.
pub fn slice_backward(dy: &GpuStorage, outer: usize, n: usize, inner: usize, start: usize, len: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * n * inner;
    let out = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let params =
            SliceBackwardParams { outer: outer as u32, n: n as u32, inner: inner as u32, start: start as u32, len: len as u32 };
        ctx.dispatch(&bw_kernel("slice_backward"), &[dy, &out], &params, groups_1d(numel, WG_1D));
    }
    Ok(out)
}

/// Inner elements one `gather_backward` invocation handles (`GATHER_BW_CHUNK`, the shader's CH).
pub const GATHER_BW_CHUNK: usize = 16;

/// Backward of [`gather`] (scatter-add as a deterministic gather over the indices): new
/// `[outer, n, inner]` buffer, see the CPU twin for the semantics.
pub fn gather_backward(dy: &GpuStorage, outer: usize, n: usize, inner: usize, idx: &GpuStorage, m: usize, batched: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * n * inner;
    let out = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let chunks = inner.div_ceil(GATHER_BW_CHUNK);
        let params = GatherBackwardParams {
            outer: outer as u32,
            n: n as u32,
            inner: inner as u32,
            m: m as u32,
            batched: batched as u32,
            chunks: chunks as u32,
        };
        ctx.dispatch(&bw_kernel("gather_backward"), &[dy, idx, &out], &params, groups_1d(outer * n * chunks, WG_1D));
    }
    Ok(out)
}
