//! 2-D pooling on the GPU (`shaders/pool.wgsl`).

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::backend::cpu::pool::PoolGeom;
use crate::Result;

const SRC: &str = include_str!("../../../shaders/pool.wgsl");
const MAX: Kernel = Kernel { family: "pool", source: SRC, entry: "max_pool" };
const AVG: Kernel = Kernel { family: "pool", source: SRC, entry: "avg_pool" };
const GLOBAL: Kernel = Kernel { family: "pool", source: SRC, entry: "global_avg" };

fn params(g: &PoolGeom) -> [u32; 8] {
    [g.planes, g.h, g.w, g.kernel, g.stride, g.padding, g.ho, g.wo].map(|v| v as u32)
}

/// Window max and its flat in-plane index (u32), `[planes, ho, wo]` each.
pub fn max_pool2d(x: &GpuStorage, g: &PoolGeom) -> Result<(GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let n = g.planes * g.ho * g.wo;
    let y = ctx.alloc((n * 4) as u64);
    let idx = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&MAX, &[x, &y, &idx], &params(g), groups_1d(n, 256));
    Ok((y, idx))
}

/// Window mean over kernel^2 taps, padding counted as zeros.
pub fn avg_pool2d(x: &GpuStorage, g: &PoolGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.planes * g.ho * g.wo;
    let y = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&AVG, &[x, &y], &params(g), groups_1d(n, 256));
    Ok(y)
}

/// Mean of each of `planes` planes of `hw` elements.
pub fn global_avg_pool(x: &GpuStorage, planes: usize, hw: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((planes * 4) as u64);
    ctx.dispatch(&GLOBAL, &[x, &y], &[planes as u32, hw as u32, 0, 0], groups_1d(planes, 256));
    Ok(y)
}

const BACKWARD_SRC: &str = include_str!("../../../shaders/pool_backward.wgsl");
const MAX_BACKWARD: Kernel = Kernel { family: "pool_backward", source: BACKWARD_SRC, entry: "max_pool2d_backward" };
const AVG_BACKWARD: Kernel = Kernel { family: "pool_backward", source: BACKWARD_SRC, entry: "avg_pool2d_backward" };

/// Input gradient `[planes, h, w]` of max pooling from `dy` and the saved argmax.
pub fn max_pool2d_backward(dy: &GpuStorage, idx: &GpuStorage, g: &PoolGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.planes * g.h * g.w;
    let dx = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&MAX_BACKWARD, &[dy, idx, &dx], &params(g), groups_1d(n, 256));
    Ok(dx)
}

/// Input gradient `[planes, h, w]` of average pooling (count_include_pad).
pub fn avg_pool2d_backward(dy: &GpuStorage, g: &PoolGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.planes * g.h * g.w;
    let dx = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&AVG_BACKWARD, &[dy, &dx], &params(g), groups_1d(n, 256));
    Ok(dx)
}
