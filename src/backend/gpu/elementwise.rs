//! Elementwise kernels on the GPU (`shaders/elementwise.wgsl`).

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::backend::cpu::elementwise::{Binary, Side, SumToPlan, Unary};
use crate::{Error, Result};

const SRC: &str = include_str!("../../../shaders/elementwise.wgsl");
const UNARY: Kernel = Kernel { family: "elementwise", source: SRC, entry: "unary" };
const BINARY: Kernel = Kernel { family: "elementwise", source: SRC, entry: "binary" };
/// The shader's shape/stride slots.
pub const MAX_RANK: usize = 8;

/// `op` on `n` elements.
pub fn unary(x: &GpuStorage, n: usize, op: Unary) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    let (code, a, b) = op.code();
    ctx.dispatch(&UNARY, &[x, &out], &[code, n as u32, a.to_bits(), b.to_bits()], groups_1d(n, 256));
    Ok(out)
}

/// Broadcasting `op(a, b)` over `out_shape` with per-input strides (0 on broadcast axes).
pub fn binary(a: &GpuStorage, b: &GpuStorage, op: Binary, out_shape: &[usize], sa: &[usize], sb: &[usize]) -> Result<GpuStorage> {
    if out_shape.len() > MAX_RANK {
        return Err(Error::shape("binary", format!("gpu broadcasting supports rank <= {MAX_RANK}, found {out_shape:?}")));
    }
    let ctx = context()?;
    let n: usize = out_shape.iter().product();
    let out = ctx.alloc((n * 4) as u64);
    let mut params = vec![op as u32, n as u32, out_shape.len() as u32, 0];
    for src in [out_shape, sa, sb] {
        let mut slots = [0u32; MAX_RANK];
        for (s, &v) in slots.iter_mut().zip(src) {
            *s = v as u32;
        }
        params.extend_from_slice(&slots);
    }
    ctx.dispatch(&BINARY, &[a, b, &out], &params, groups_1d(n, 256));
    Ok(out)
}

const BW_SRC: &str = include_str!("../../../shaders/elementwise_backward.wgsl");
const UNARY_BW: Kernel = Kernel { family: "elementwise_backward", source: BW_SRC, entry: "unary_backward" };
const BINARY_BW: Kernel = Kernel { family: "elementwise_backward", source: BW_SRC, entry: "binary_backward" };
const SUM_TO_THREAD: Kernel = Kernel { family: "elementwise_backward", source: BW_SRC, entry: "sum_to_thread" };
const SUM_TO_GROUP: Kernel = Kernel { family: "elementwise_backward", source: BW_SRC, entry: "sum_to_group" };
/// Below this many summed elements per output a thread per output beats a workgroup per output.
const SUM_THREAD_MAX: usize = 64;

fn slots(src: &[usize]) -> [u32; MAX_RANK] {
    let mut s = [0u32; MAX_RANK];
    for (s, &v) in s.iter_mut().zip(src) {
        *s = v as u32;
    }
    s
}

/// dy * f'(x) on `n` elements.
pub fn unary_backward(x: &GpuStorage, dy: &GpuStorage, n: usize, op: Unary) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    let (code, a, b) = op.code();
    ctx.dispatch(&UNARY_BW, &[x, dy, &out], &[code, n as u32, a.to_bits(), b.to_bits()], groups_1d(n, 256));
    Ok(out)
}

/// The per-element gradient of operand `side` over `out_shape` (see the CPU twin).
#[allow(clippy::too_many_arguments)]
pub fn binary_backward(
    a: &GpuStorage,
    b: &GpuStorage,
    dy: &GpuStorage,
    op: Binary,
    side: Side,
    out_shape: &[usize],
    sa: &[usize],
    sb: &[usize],
) -> Result<GpuStorage> {
    if out_shape.len() > MAX_RANK {
        return Err(Error::shape(op.name(), format!("gpu broadcasting supports rank <= {MAX_RANK}, found {out_shape:?}")));
    }
    let ctx = context()?;
    let n: usize = out_shape.iter().product();
    let out = ctx.alloc((n * 4) as u64);
    let mut params = vec![op as u32, n as u32, out_shape.len() as u32, side as u32];
    for src in [out_shape, sa, sb] {
        params.extend_from_slice(&slots(src));
    }
    ctx.dispatch(&BINARY_BW, &[a, b, dy, &out], &params, groups_1d(n, 256));
    Ok(out)
}

/// Sums `src` over the plan's summed axes.
pub fn sum_to(src: &GpuStorage, plan: &SumToPlan) -> Result<GpuStorage> {
    if plan.kept.len() > MAX_RANK || plan.summed.len() > MAX_RANK {
        return Err(Error::shape("sum_to", format!("gpu sum_to supports rank <= {MAX_RANK}, found {plan:?}")));
    }
    let ctx = context()?;
    let (n_out, n_sum) = (plan.n_out(), plan.n_sum());
    let out = ctx.alloc((n_out * 4) as u64);
    let mut params = vec![n_out as u32, n_sum as u32, plan.kept.len() as u32, plan.summed.len() as u32];
    for axes in [&plan.kept, &plan.summed] {
        let e: Vec<usize> = axes.iter().map(|a| a.0).collect();
        let s: Vec<usize> = axes.iter().map(|a| a.1).collect();
        params.extend_from_slice(&slots(&e));
        params.extend_from_slice(&slots(&s));
    }
    if n_sum <= SUM_THREAD_MAX {
        ctx.dispatch(&SUM_TO_THREAD, &[src, &out], &params, groups_1d(n_out, 256));
    } else {
        // groups_1d(n_out * 256, 256) yields n_out workgroups, split into x/y past 65535.
        ctx.dispatch(&SUM_TO_GROUP, &[src, &out], &params, groups_1d(n_out * 256, 256));
    }
    Ok(out)
}
