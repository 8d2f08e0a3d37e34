//! Batch normalisation on the GPU (`shaders/batch_norm.wgsl`).

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::Result;

crate::uniform! {
    /// `StatParams` of `batch_norm.wgsl`.
    pub(crate) struct BatchStatParams = "StatParams" { b: u32, c: u32, s: u32, _pad: u32 }
}

crate::uniform! {
    /// `ApplyParams` of `batch_norm.wgsl`; flags: bit 0 weight present, bit 1 bias present.
    pub(crate) struct BatchApplyParams = "ApplyParams" {
        n: u32,
        c: u32,
        s: u32,
        flags: u32,
        eps: f32,
        _p0: u32,
        _p1: u32,
        _p2: u32,
    }
}

/// `shaders/batch_norm.wgsl`.
pub static SHADER: Shader = Shader {
    name: "batch_norm",
    source: include_str!("../../../shaders/batch_norm.wgsl"),
    common: &[Common::Reduce],
    uniforms: &[BatchStatParams::LAYOUT, BatchApplyParams::LAYOUT],
};
const STATS: Kernel = Kernel { shader: &SHADER, entry: "bn_stats" };
const APPLY: Kernel = Kernel { shader: &SHADER, entry: "bn_apply" };

/// Per-channel `(mean, biased var)` of `x` laid out `[b, c, s]`, one workgroup per channel.
pub fn stats(x: &GpuStorage, (b, c, s): (usize, usize, usize)) -> Result<(GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let mean = ctx.alloc((c * 4) as u64);
    let var = ctx.alloc((c * 4) as u64);
    let params = BatchStatParams { b: b as u32, c: c as u32, s: s as u32, _pad: 0 };
    ctx.dispatch(&STATS, &[x, &mean, &var], &params, groups_1d(c, 1));
    Ok((mean, var))
}

/// `(x - mean[c]) / sqrt(var[c] + eps) * weight[c] + bias[c]` over `x` laid out `[b, c, s]`.
pub fn normalize(
    x: &GpuStorage,
    (b, c, s): (usize, usize, usize),
    mean: &GpuStorage,
    var: &GpuStorage,
    weight: Option<&GpuStorage>,
    bias: Option<&GpuStorage>,
    eps: f32,
) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = b * c * s;
    let out = ctx.alloc((n * 4) as u64);
    let flags = weight.is_some() as u32 | (bias.is_some() as u32) << 1;
    let params = BatchApplyParams { n: n as u32, c: c as u32, s: s as u32, flags, eps, ..Default::default() };
    let (w, bb) = (ctx.or_placeholder(weight), ctx.or_placeholder(bias));
    ctx.dispatch(&APPLY, &[x, mean, var, w, bb, &out], &params, groups_1d(n, WG_1D));
    Ok(out)
}
