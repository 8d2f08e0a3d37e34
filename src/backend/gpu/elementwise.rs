//! Elementwise kernels on the GPU (`shaders/elementwise.wgsl`).

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::backend::desc::{Binary, Side, SumToPlan, Unary};
use crate::{Error, Result};

pub use super::MAX_RANK;

crate::uniform! {
    /// `UnaryParams` of `elementwise.wgsl` and `elementwise_backward.wgsl`.
    pub(crate) struct UnaryParams = "UnaryParams" { op: u32, n: u32, a: f32, b: f32 }
}

crate::uniform! {
    /// `BinaryParams` of both elementwise shaders (`side` is padding in the forward one).
    pub(crate) struct BinaryParams = "BinaryParams" {
        op: u32,
        n: u32,
        rank: u32,
        side: u32,
        shape: [u32; MAX_RANK],
        sa: [u32; MAX_RANK],
        sb: [u32; MAX_RANK],
    }
}

crate::uniform! {
    /// `SumParams` of `elementwise_backward.wgsl`.
    pub(crate) struct SumParams = "SumParams" {
        n_out: u32,
        n_sum: u32,
        n_kept_axes: u32,
        n_sum_axes: u32,
        kept_e: [u32; MAX_RANK],
        kept_s: [u32; MAX_RANK],
        sum_e: [u32; MAX_RANK],
        sum_s: [u32; MAX_RANK],
    }
}

/// `shaders/elementwise.wgsl`.
pub static SHADER: Shader = Shader {
    name: "elementwise",
    source: include_str!("../../../shaders/elementwise.wgsl"),
    common: &[Common::Activation, Common::Broadcast],
    uniforms: &[UnaryParams::LAYOUT, BinaryParams::LAYOUT],
};
const UNARY: Kernel = Kernel { shader: &SHADER, entry: "unary" };
const BINARY: Kernel = Kernel { shader: &SHADER, entry: "binary" };

fn slots(src: impl IntoIterator<Item = usize>) -> [u32; MAX_RANK] {
    let mut s = [0u32; MAX_RANK];
    for (s, v) in s.iter_mut().zip(src) {
        *s = v as u32;
    }
    s
}

fn unary_params(op: Unary, n: usize) -> UnaryParams {
    let (code, a, b) = op.code();
    UnaryParams { op: code, n: n as u32, a, b }
}

fn binary_params(what: &'static str, op: Binary, side: Side, out_shape: &[usize], sa: &[usize], sb: &[usize]) -> Result<BinaryParams> {
    if out_shape.len() > MAX_RANK {
        return Err(Error::shape(what, format!("gpu broadcasting supports rank <= {MAX_RANK}, found {out_shape:?}")));
    }
    Ok(BinaryParams {
        op: op as u32,
        n: out_shape.iter().product::<usize>() as u32,
        rank: out_shape.len() as u32,
        side: side as u32,
        shape: slots(out_shape.iter().copied()),
        sa: slots(sa.iter().copied()),
        sb: slots(sb.iter().copied()),
    })
}

/// `op` on `n` elements.
pub fn unary(x: &GpuStorage, n: usize, op: Unary) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&UNARY, &[x, &out], &unary_params(op, n), groups_1d(n, WG_1D));
    Ok(out)
}

/// Broadcasting `op(a, b)` over `out_shape` with per-input strides (0 on broadcast axes).
pub fn binary(a: &GpuStorage, b: &GpuStorage, op: Binary, out_shape: &[usize], sa: &[usize], sb: &[usize]) -> Result<GpuStorage> {
    // The forward shader reads no side; Lhs (0) fills its padding word.
    let params = binary_params("binary", op, Side::Lhs, out_shape, sa, sb)?;
    let ctx = context()?;
    let n: usize = out_shape.iter().product();
    let out = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&BINARY, &[a, b, &out], &params, groups_1d(n, WG_1D));
    Ok(out)
}

/// `shaders/elementwise_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "elementwise_backward",
    source: include_str!("../../../shaders/elementwise_backward.wgsl"),
    common: &[Common::Activation, Common::Reduce, Common::Broadcast],
    uniforms: &[UnaryParams::LAYOUT, BinaryParams::LAYOUT, SumParams::LAYOUT],
};
const UNARY_BW: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "unary_backward" };
const BINARY_BW: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "binary_backward" };
const SUM_TO_THREAD: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "sum_to_thread" };
const SUM_TO_GROUP: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "sum_to_group" };
/// Below this many summed elements per output a thread per output beats a workgroup per output.
const SUM_THREAD_MAX: usize = 64;

/// dy * f'(x) on `n` elements.
pub fn unary_backward(x: &GpuStorage, dy: &GpuStorage, n: usize, op: Unary) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&UNARY_BW, &[x, dy, &out], &unary_params(op, n), groups_1d(n, WG_1D));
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
    let params = binary_params(op.name(), op, side, out_shape, sa, sb)?;
    let ctx = context()?;
    let n: usize = out_shape.iter().product();
    let out = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&BINARY_BW, &[a, b, dy, &out], &params, groups_1d(n, WG_1D));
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
    let params = SumParams {
        n_out: n_out as u32,
        n_sum: n_sum as u32,
        n_kept_axes: plan.kept.len() as u32,
        n_sum_axes: plan.summed.len() as u32,
        kept_e: slots(plan.kept.iter().map(|a| a.0)),
        kept_s: slots(plan.kept.iter().map(|a| a.1)),
        sum_e: slots(plan.summed.iter().map(|a| a.0)),
        sum_s: slots(plan.summed.iter().map(|a| a.1)),
    };
    if n_sum <= SUM_THREAD_MAX {
        ctx.dispatch(&SUM_TO_THREAD, &[src, &out], &params, groups_1d(n_out, WG_1D));
    } else {
        // groups_1d(n_out * WG_1D, WG_1D) yields n_out workgroups, split into x/y past 65535.
        ctx.dispatch(&SUM_TO_GROUP, &[src, &out], &params, groups_1d(n_out * WG_1D as usize, WG_1D));
    }
    Ok(out)
}
