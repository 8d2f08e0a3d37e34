//! Batch normalisation on the GPU (`shaders/batch_norm.wgsl`).

use super::{context, f32_word, groups_1d, GpuStorage, Kernel};
use crate::Result;

const SRC: &str = include_str!("../../../shaders/batch_norm.wgsl");
const STATS: Kernel = Kernel { family: "batch_norm", source: SRC, entry: "bn_stats" };
const APPLY: Kernel = Kernel { family: "batch_norm", source: SRC, entry: "bn_apply" };

/// Per-channel `(mean, biased var)` of `x` laid out `[b, c, s]`, one workgroup per channel.
pub fn stats(x: &GpuStorage, (b, c, s): (usize, usize, usize)) -> Result<(GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let mean = ctx.alloc((c * 4) as u64);
    let var = ctx.alloc((c * 4) as u64);
    ctx.dispatch(&STATS, &[x, &mean, &var], &[b as u32, c as u32, s as u32, 0], groups_1d(c, 1));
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
    // Absent affine parameters are flagged off; the shader never reads what stands in for them.
    let flags = weight.is_some() as u32 | (bias.is_some() as u32) << 1;
    let (w, bb) = (weight.unwrap_or(mean), bias.unwrap_or(mean));
    let params = [n as u32, c as u32, s as u32, flags, f32_word(eps), 0, 0, 0];
    ctx.dispatch(&APPLY, &[x, mean, var, w, bb, &out], &params, groups_1d(n, 256));
    Ok(out)
}
