//! Group normalisation on the GPU (`shaders/group_norm.wgsl`).

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::Result;

crate::uniform! {
    /// `StatParams` of `group_norm.wgsl`: runs (b * groups), elements per run, eps.
    pub(crate) struct GroupStatParams = "StatParams" { runs: u32, len: u32, eps: f32, _pad: u32 }
}

crate::uniform! {
    /// `ApplyParams` of `group_norm.wgsl`; flags: bit 0 weight present, bit 1 bias present.
    pub(crate) struct GroupApplyParams = "ApplyParams" {
        n: u32,
        c: u32,
        s: u32,
        len: u32,
        flags: u32,
        _p0: u32,
        _p1: u32,
        _p2: u32,
    }
}

/// `shaders/group_norm.wgsl`.
pub static SHADER: Shader = Shader {
    name: "group_norm",
    source: include_str!("../../../shaders/group_norm.wgsl"),
    common: &[Common::Reduce],
    uniforms: &[GroupStatParams::LAYOUT, GroupApplyParams::LAYOUT],
};
const STATS: Kernel = Kernel { shader: &SHADER, entry: "gn_stats" };
const APPLY: Kernel = Kernel { shader: &SHADER, entry: "gn_apply" };

/// Group norm of `x` laid out `[b, c, s]` with `groups` dividing `c` (checked by the op).
pub fn group_norm(
    x: &GpuStorage,
    (b, c, s): (usize, usize, usize),
    groups: usize,
    weight: Option<&GpuStorage>,
    bias: Option<&GpuStorage>,
    eps: f32,
) -> Result<GpuStorage> {
    let ctx = context()?;
    let n = b * c * s;
    let out = ctx.alloc((n * 4) as u64);
    if n == 0 {
        return Ok(out);
    }
    let (runs, len) = (b * groups, c / groups * s);
    let stats = ctx.alloc((runs * 2 * 4) as u64);
    let stat_params = GroupStatParams { runs: runs as u32, len: len as u32, eps, _pad: 0 };
    ctx.dispatch(&STATS, &[x, &stats], &stat_params, groups_1d(runs, 1));
    let flags = weight.is_some() as u32 | (bias.is_some() as u32) << 1;
    let params = GroupApplyParams { n: n as u32, c: c as u32, s: s as u32, len: len as u32, flags, ..Default::default() };
    let (w, bb) = (ctx.or_placeholder(weight), ctx.or_placeholder(bias));
    ctx.dispatch(&APPLY, &[x, &stats, w, bb, &out], &params, groups_1d(n, WG_1D));
    Ok(out)
}
