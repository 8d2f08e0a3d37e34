//! GPU reductions over the middle axis of `[outer, n, inner]` (`shaders/reduce.wgsl`).

use super::{context, f32_word, groups_1d, GpuStorage, Kernel};
use crate::Result;

const SRC: &str = include_str!("../../../shaders/reduce.wgsl");
const WG: u32 = 128;

fn kernel(entry: &'static str) -> Kernel {
    Kernel { family: "reduce", source: SRC, entry }
}

/// A workgroup per output pays off once the axis fills a good part of it, or when there are too
/// few outputs to keep the device busy with one invocation each.
fn use_group(n: usize, outputs: usize) -> bool {
    n >= 64 || (n >= 16 && outputs < 4096)
}

fn groups_for(group: bool, outputs: usize) -> [u32; 3] {
    if group {
        groups_1d(outputs * WG as usize, WG)
    } else {
        groups_1d(outputs, WG)
    }
}

/// `sum_k x[o, k, i] / divisor` into a new `[outer * inner]` buffer.
pub fn sum(x: &GpuStorage, outer: usize, n: usize, inner: usize, divisor: f32) -> Result<GpuStorage> {
    let ctx = context()?;
    let outputs = outer * inner;
    let out = ctx.alloc((outputs * 4) as u64);
    let group = use_group(n, outputs);
    let len = (outer * n * inner) as u32;
    let params = [outer as u32, n as u32, inner as u32, len, f32_word(divisor)];
    ctx.dispatch(&kernel(if group { "sum_group" } else { "sum_thread" }), &[x, &out], &params, groups_for(group, outputs));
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
    let params = [parts as u32, CHUNK as u32, 1, len as u32, f32_word(1.0)];
    ctx.dispatch(&kernel("sum_group"), &[x, &partial], &params, groups_1d(parts * WG as usize, WG));
    sum(&partial, 1, parts, 1, 1.0)
}

/// Maximum and argmax over the middle axis (`n >= 1`): new f32 and u32 `[outer * inner]` buffers.
pub fn max(x: &GpuStorage, outer: usize, n: usize, inner: usize) -> Result<(GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let outputs = outer * inner;
    let vals = ctx.alloc((outputs * 4) as u64);
    let idx = ctx.alloc((outputs * 4) as u64);
    let group = use_group(n, outputs);
    let params = [outer as u32, n as u32, inner as u32, (outer * n * inner) as u32, f32_word(1.0)];
    ctx.dispatch(
        &kernel(if group { "max_group" } else { "max_thread" }),
        &[x, &vals, &idx],
        &params,
        groups_for(group, outputs),
    );
    Ok((vals, idx))
}

/// Backward of [`max`]: `dy` and `argmax` `[outer * inner]` into a new `[outer, n, inner]` buffer
/// holding `dy` at each argmax, zeros elsewhere.
pub fn max_backward(dy: &GpuStorage, argmax: &GpuStorage, outer: usize, n: usize, inner: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let numel = outer * n * inner;
    let dx = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let k = Kernel { family: "reduce_backward", source: include_str!("../../../shaders/reduce_backward.wgsl"), entry: "max_backward" };
        ctx.dispatch(&k, &[dy, argmax, &dx], &[outer as u32, n as u32, inner as u32], groups_1d(numel, 256));
    }
    Ok(dx)
}
