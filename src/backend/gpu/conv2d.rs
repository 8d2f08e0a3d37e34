//! 2-D convolution on the GPU (`shaders/conv2d.wgsl`, tiled implicit GEMM).

use super::{context, GpuStorage, Kernel};
use crate::backend::cpu::conv2d::Conv2dGeom;
use crate::{Error, Result};

const SRC: &str = include_str!("../../../shaders/conv2d.wgsl");
const CONV2D: Kernel = Kernel { family: "conv2d", source: SRC, entry: "conv2d" };
/// Output pixels and channels per workgroup tile (the shader's BN and BM).
const TILE: usize = 64;
/// Workgroups per dispatch along x (the WebGPU limit); larger batches take several dispatches.
const MAX_GROUPS: usize = 65535;

/// `[b, o, ho, wo]` output of the convolution of `x` `[b, c, h, w]` with `weight` `[o, c, kh, kw]`.
pub fn conv2d(x: &GpuStorage, weight: &GpuStorage, bias: Option<&GpuStorage>, g: &Conv2dGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n_total = g.b * g.pixels();
    let out = ctx.alloc((n_total * g.o * 4) as u64);
    let sizes = [g.b * g.c * g.h * g.w, n_total * g.o, g.o * g.depth()];
    if sizes.iter().any(|&s| s > u32::MAX as usize) {
        return Err(Error::invalid("conv2d", format!("gpu indices are u32; a tensor of this conv has more than 2^32 elements ({g:?})")));
    }
    // Without a bias the shader still needs something at binding 2; it never reads it then.
    let bias_buf = bias.unwrap_or(weight);
    let m_groups = g.o.div_ceil(TILE) as u32;
    let mut offset = 0;
    while offset < n_total {
        let groups = (n_total - offset).div_ceil(TILE).min(MAX_GROUPS);
        let params = [
            g.b, g.c, g.h, g.w, g.o, g.kh, g.kw, g.stride, g.padding, g.ho, g.wo,
            bias.is_some() as usize, n_total, offset, g.depth(), 0,
        ]
        .map(|v| v as u32);
        ctx.dispatch(&CONV2D, &[x, weight, bias_buf, &out], &params, [groups as u32, m_groups, 1]);
        offset += groups * TILE;
    }
    Ok(out)
}

const BACKWARD_SRC: &str = include_str!("../../../shaders/conv2d_backward.wgsl");
const BACKWARD_INPUT: Kernel = Kernel { family: "conv2d_backward", source: BACKWARD_SRC, entry: "conv2d_backward_input" };
const BACKWARD_WEIGHT: Kernel = Kernel { family: "conv2d_backward", source: BACKWARD_SRC, entry: "conv2d_backward_weight" };

fn backward_params(g: &Conv2dGeom) -> [u32; 12] {
    [g.b, g.c, g.h, g.w, g.o, g.kh, g.kw, g.stride, g.padding, g.ho, g.wo, 0].map(|v| v as u32)
}

/// Input gradient `[b, c, h, w]` from `dy` `[b, o, ho, wo]` and `weight`.
pub fn conv2d_backward_input(dy: &GpuStorage, weight: &GpuStorage, g: &Conv2dGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.b * g.c * g.h * g.w;
    let dx = ctx.alloc((n.max(1) * 4) as u64);
    ctx.dispatch(&BACKWARD_INPUT, &[dy, weight, &dx], &backward_params(g), super::groups_1d(n, 256));
    Ok(dx)
}

/// Weight gradient `[o, c, kh, kw]` from `x` and `dy` (one workgroup per weight element).
pub fn conv2d_backward_weight(x: &GpuStorage, dy: &GpuStorage, g: &Conv2dGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.o * g.depth();
    let dw = ctx.alloc((n.max(1) * 4) as u64);
    ctx.dispatch(&BACKWARD_WEIGHT, &[x, dy, &dw], &backward_params(g), super::groups_1d(n, 1));
    Ok(dw)
}
