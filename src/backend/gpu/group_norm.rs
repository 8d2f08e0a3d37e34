//! Group normalisation on the GPU (`shaders/group_norm.wgsl`).

use super::{context, f32_word, groups_1d, GpuStorage, Kernel};
use crate::Result;

const SRC: &str = include_str!("../../../shaders/group_norm.wgsl");
const STATS: Kernel = Kernel { family: "group_norm", source: SRC, entry: "gn_stats" };
const APPLY: Kernel = Kernel { family: "group_norm", source: SRC, entry: "gn_apply" };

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
    ctx.dispatch(&STATS, &[x, &stats], &[runs as u32, len as u32, f32_word(eps), 0], groups_1d(runs, 1));
    // Absent affine parameters are flagged off; the shader never reads what stands in for them.
    let flags = weight.is_some() as u32 | (bias.is_some() as u32) << 1;
    let (w, bb) = (weight.unwrap_or(&stats), bias.unwrap_or(&stats));
    let params = [n as u32, c as u32, s as u32, len as u32, flags, 0, 0, 0];
    ctx.dispatch(&APPLY, &[x, &stats, w, bb, &out], &params, groups_1d(n, 256));
    Ok(out)
}
