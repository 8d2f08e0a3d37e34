//! 2-D pooling on the GPU (`shaders/pool.wgsl`).

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::backend::desc::PoolGeom;
use crate::Result;

crate::uniform! {
    /// `Params` of `pool.wgsl` and `pool_backward.wgsl`.
    pub(crate) struct PoolParams = "Params" {
        planes: u32,
        h: u32,
        w: u32,
        kernel: u32,
        stride: u32,
        pad: u32,
        ho: u32,
        wo: u32,
    }
}

crate::uniform! {
    /// `GlobalParams` of `pool.wgsl`.
    pub(crate) struct GlobalParams = "GlobalParams" { planes: u32, hw: u32, _p0: u32, _p1: u32 }
}

/// `shaders/pool.wgsl`.
pub static SHADER: Shader = Shader {
    name: "pool",
    source: include_str!("../../../shaders/pool.wgsl"),
    common: &[Common::PoolParams],
    uniforms: &[PoolParams::LAYOUT, GlobalParams::LAYOUT],
};
const MAX: Kernel = Kernel { shader: &SHADER, entry: "max_pool" };
const AVG: Kernel = Kernel { shader: &SHADER, entry: "avg_pool" };
const GLOBAL: Kernel = Kernel { shader: &SHADER, entry: "global_avg" };

fn params(g: &PoolGeom) -> PoolParams {
    let u = |v: usize| v as u32;
    PoolParams {
        planes: u(g.planes),
        h: u(g.h),
        w: u(g.w),
        kernel: u(g.kernel),
        stride: u(g.stride),
        pad: u(g.padding),
        ho: u(g.ho),
        wo: u(g.wo),
    }
}

/// Window max and its flat in-plane index (u32), `[planes, ho, wo]` each.
pub fn max_pool2d(x: &GpuStorage, g: &PoolGeom) -> Result<(GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let n = g.planes * g.ho * g.wo;
    let y = ctx.alloc((n * 4) as u64);
    let idx = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&MAX, &[x, &y, &idx], &params(g), groups_1d(n, WG_1D));
    Ok((y, idx))
}

/// Window mean over kernel^2 taps, padding counted as zeros.
pub fn avg_pool2d(x: &GpuStorage, g: &PoolGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.planes * g.ho * g.wo;
    let y = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&AVG, &[x, &y], &params(g), groups_1d(n, WG_1D));
    Ok(y)
}

/// Mean of each of `planes` planes of `hw` elements.
pub fn global_avg_pool(x: &GpuStorage, planes: usize, hw: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((planes * 4) as u64);
    let params = GlobalParams { planes: planes as u32, hw: hw as u32, _p0: 0, _p1: 0 };
    ctx.dispatch(&GLOBAL, &[x, &y], &params, groups_1d(planes, WG_1D));
    Ok(y)
}

/// `shaders/pool_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "pool_backward",
    source: include_str!("../../../shaders/pool_backward.wgsl"),
    common: &[Common::PoolParams],
    uniforms: &[PoolParams::LAYOUT],
};
const MAX_BACKWARD: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "max_pool2d_backward" };
const AVG_BACKWARD: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "avg_pool2d_backward" };

/// Input gradient `[planes, h, w]` of max pooling from `dy` and the saved argmax.
pub fn max_pool2d_backward(dy: &GpuStorage, idx: &GpuStorage, g: &PoolGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.planes * g.h * g.w;
    let dx = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&MAX_BACKWARD, &[dy, idx, &dx], &params(g), groups_1d(n, WG_1D));
    Ok(dx)
}

/// Input gradient `[planes, h, w]` of average pooling (count_include_pad).
pub fn avg_pool2d_backward(dy: &GpuStorage, g: &PoolGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.planes * g.h * g.w;
    let dx = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&AVG_BACKWARD, &[dy, &dx], &params(g), groups_1d(n, WG_1D));
    Ok(dx)
}
