//! 2-D convolution on the GPU (`shaders/conv2d.wgsl`, tiled implicit GEMM).

use super::prelude::Common;
use super::{context, for_each_chunk, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::backend::desc::Conv2dGeom;
use crate::{Error, Result};

/// Output pixels and channels per workgroup tile (`CONV2D_TILE`, the shader's BN and BM).
pub const TILE: usize = 64;

crate::uniform! {
    /// `Params` of `conv2d.wgsl`.
    pub(crate) struct ConvParams = "Params" {
        b: u32,
        c: u32,
        h: u32,
        w: u32,
        o: u32,
        kh: u32,
        kw: u32,
        stride: u32,
        pad: u32,
        ho: u32,
        wo: u32,
        has_bias: u32,
        n_total: u32,
        n_offset: u32,
        k_total: u32,
        _pad: u32,
    }
}

/// `shaders/conv2d.wgsl`.
pub static SHADER: Shader = Shader {
    name: "conv2d",
    source: include_str!("../../../shaders/conv2d.wgsl"),
    common: &[],
    uniforms: &[ConvParams::LAYOUT],
};
const CONV2D: Kernel = Kernel { shader: &SHADER, entry: "conv2d" };

/// `[b, o, ho, wo]` output of the convolution of `x` `[b, c, h, w]` with `weight` `[o, c, kh, kw]`.
pub fn conv2d(x: &GpuStorage, weight: &GpuStorage, bias: Option<&GpuStorage>, g: &Conv2dGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n_total = g.b * g.pixels();
    let out = ctx.alloc((n_total * g.o * 4) as u64);
    let sizes = [g.b * g.c * g.h * g.w, n_total * g.o, g.o * g.depth()];
    if sizes.iter().any(|&s| s > u32::MAX as usize) {
        return Err(Error::invalid("conv2d", format!("gpu indices are u32; a tensor of this conv has more than 2^32 elements ({g:?})")));
    }
    let bias_buf = ctx.or_placeholder(bias);
    let m_groups = g.o.div_ceil(TILE) as u32;
    let u = |v: usize| v as u32;
    for_each_chunk(n_total.div_ceil(TILE), |first, groups| {
        let params = ConvParams {
            b: u(g.b),
            c: u(g.c),
            h: u(g.h),
            w: u(g.w),
            o: u(g.o),
            kh: u(g.kh),
            kw: u(g.kw),
            stride: u(g.stride),
            pad: u(g.padding),
            ho: u(g.ho),
            wo: u(g.wo),
            has_bias: bias.is_some() as u32,
            n_total: u(n_total),
            n_offset: u(first * TILE),
            k_total: u(g.depth()),
            _pad: 0,
        };
        ctx.dispatch(&CONV2D, &[x, weight, bias_buf, &out], &params, [groups as u32, m_groups, 1]);
    });
    Ok(out)
}

crate::uniform! {
    /// `Params` of `conv2d_backward.wgsl`.
    pub(crate) struct ConvBackwardParams = "Params" {
        b: u32,
        c: u32,
        h: u32,
        w: u32,
        o: u32,
        kh: u32,
        kw: u32,
        stride: u32,
        pad: u32,
        ho: u32,
        wo: u32,
        _p0: u32,
    }
}

/// `shaders/conv2d_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "conv2d_backward",
    source: include_str!("../../../shaders/conv2d_backward.wgsl"),
    common: &[Common::Reduce],
    uniforms: &[ConvBackwardParams::LAYOUT],
};
const BACKWARD_INPUT: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "conv2d_backward_input" };
const BACKWARD_WEIGHT: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "conv2d_backward_weight" };

fn backward_params(g: &Conv2dGeom) -> ConvBackwardParams {
    let u = |v: usize| v as u32;
    ConvBackwardParams {
        b: u(g.b),
        c: u(g.c),
        h: u(g.h),
        w: u(g.w),
        o: u(g.o),
        kh: u(g.kh),
        kw: u(g.kw),
        stride: u(g.stride),
        pad: u(g.padding),
        ho: u(g.ho),
        wo: u(g.wo),
        _p0: 0,
    }
}

/// Input gradient `[b, c, h, w]` from `dy` `[b, o, ho, wo]` and `weight`.
pub fn conv2d_backward_input(dy: &GpuStorage, weight: &GpuStorage, g: &Conv2dGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.b * g.c * g.h * g.w;
    let dx = ctx.alloc((n.max(1) * 4) as u64);
    ctx.dispatch(&BACKWARD_INPUT, &[dy, weight, &dx], &backward_params(g), groups_1d(n, WG_1D));
    Ok(dx)
}

/// Weight gradient `[o, c, kh, kw]` from `x` and `dy` (one workgroup per weight element).
pub fn conv2d_backward_weight(x: &GpuStorage, dy: &GpuStorage, g: &Conv2dGeom) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = g.o * g.depth();
    let dw = ctx.alloc((n.max(1) * 4) as u64);
    ctx.dispatch(&BACKWARD_WEIGHT, &[x, dy, &dw], &backward_params(g), groups_1d(n, 1));
    Ok(dw)
}
