//! GPU reductions over the middle axis of `[outer, n, inner]` (`shaders/reduce.wgsl`).

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D, WG_ROW};
use crate::Result;

crate::uniform! {
    /// `Params` of `reduce.wgsl`.
    pub(crate) struct ReduceParams = "Params" { outer: u32, n: u32, inner: u32, len: u32, divisor: f32 }
}

/// `shaders/reduce.wgsl`.
pub static SHADER: Shader = Shader {
    name: "reduce",
    source: include_str!("../../../shaders/reduce.wgsl"),
    common: &[Common::Reduce],
    uniforms: &[ReduceParams::LAYOUT],
};

fn kernel(entry: &'static str) -> Kernel {
    Kernel { shader: &SHADER, entry }
}

/// A workgroup per output pays off once the axis fills a good part of it, or when there are too
/// few outputs to keep the device busy with one invocation each.
fn use_group(n: usize, outputs: usize) -> bool {
    n >= 64 || (n >= 16 && outputs < 4096)
}

fn groups_for(group: bool, outputs: usize) -> [u32; 3] {
    if group {
        groups_1d(outputs * WG_ROW as usize, WG_ROW)
    } else {
        groups_1d(outputs, WG_ROW)
    }
}

fn params(outer: usize, n: usize, inner: usize, len: usize, divisor: f32) -> ReduceParams {
    ReduceParams { outer: outer as u32, n: n as u32, inner: inner as u32, len: len as u32, divisor }
}

/// `sum_k x[o, k, i] / divisor` into a new `[outer * inner]` buffer.
pub fn sum(x: &GpuStorage, outer: usize, n: usize, inner: usize, divisor: f32) -> Result<GpuStorage> {
    let ctx = context()?;
    let outputs = outer * inner;
    let out = ctx.alloc((outputs * 4) as u64);
    let group = use_group(n, outputs);
    let p = params(outer, n, inner, outer * n * inner, divisor);
    ctx.dispatch(&kernel(if group { "sum_group" } else { "sum_thread" }), &[x, &out], &p, groups_for(group, outputs));
    Ok(out)
}

/// The sum of the first `len` elements into a new one-element buffer: workgroups sum chunks into
/// partials, then one workgroup sums the partials (two dispatches, no read-back).
pub fn sum_all(x: &GpuStorage, len: usize) -> Result<GpuStorage> {
    const CHUNK: usize = 8192;
    if len <= CHUNK {
        return sum(x, 1, len, 1, 1.0);
    }
    let ctx = context()?;
    let parts = len.div_ceil(CHUNK);
    let partial = ctx.alloc((parts * 4) as u64);
    let p = params(parts, CHUNK, 1, len, 1.0);
    ctx.dispatch(&kernel("sum_group"), &[x, &partial], &p, groups_1d(parts * WG_ROW as usize, WG_ROW));
    sum(&partial, 1, parts, 1, 1.0)
}

/// Maximum and argmax over the middle axis (`n >= 1`): new f32 and u32 `[outer * inner]` buffers.
pub fn max(x: &GpuStorage, outer: usize, n: usize, inner: usize) -> Result<(GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let outputs = outer * inner;
    let vals = ctx.alloc((outputs * 4) as u64);
    let idx = ctx.alloc((outputs * 4) as u64);
    let group = use_group(n, outputs);
    let p = params(outer, n, inner, outer * n * inner, 1.0);
    ctx.dispatch(&kernel(if group { "max_group" } else { "max_thread" }), &[x, &vals, &idx], &p, groups_for(group, outputs));
    Ok((vals, idx))
}

crate::uniform! {
    /// `MaxBw` of `reduce_backward.wgsl`.
    pub(crate) struct MaxBackwardParams = "MaxBw" { outer: u32, n: u32, inner: u32 }
}

/// `shaders/reduce_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "reduce_backward",
    source: include_str!("../../../shaders/reduce_backward.wgsl"),
    common: &[],
    uniforms: &[MaxBackwardParams::LAYOUT],
};
const MAX_BACKWARD: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "max_backward" };

/// Backward of [`max`]: `dy` and `argmax` `[outer * inner]` into a new `[outer, n, inner]` buffer
/// holding `dy` at each argmax, zeros elsewhere.
pub fn max_backward(dy: &GpuStorage, argmax: &GpuStorage, outer: usize, n: usize, inner: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * n * inner;
    let dx = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let p = MaxBackwardParams { outer: outer as u32, n: n as u32, inner: inner as u32 };
        ctx.dispatch(&MAX_BACKWARD, &[dy, argmax, &dx], &p, groups_1d(numel, WG_1D));
    }
    Ok(dx)
}
