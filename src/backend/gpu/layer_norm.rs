//! GPU layer norm / RMS norm (`shaders/layer_norm.wgsl`): one workgroup per row.

use super::{context, f32_word, groups_1d, GpuStorage, Kernel};
use crate::Result;

const WG: u32 = 128;

/// Normalises `rows` rows of length `d` into a new buffer (see `cpu::layer_norm::normalize`).
pub fn normalize(
    x: &GpuStorage,
    rows: usize,
    d: usize,
    w: Option<&GpuStorage>,
    b: Option<&GpuStorage>,
    eps: f32,
    rms: bool,
) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((rows * d * 4) as u64);
    if rows * d == 0 {
        return Ok(y);
    }
    let flags = w.is_some() as u32 | (b.is_some() as u32) << 1 | (rms as u32) << 2;
    let k = Kernel { family: "layer_norm", source: include_str!("../../../shaders/layer_norm.wgsl"), entry: "layer_norm_rows" };
    // absent affine parts are bound to x (never read: the flags say so)
    ctx.dispatch(
        &k,
        &[x, w.unwrap_or(x), b.unwrap_or(x), &y],
        &[rows as u32, d as u32, f32_word(eps), flags],
        groups_1d(rows * WG as usize, WG),
    );
    Ok(y)
}

/// `dx` from `x` and `g = dL/dxhat` (see `cpu::layer_norm::normalize_backward`).
pub fn normalize_backward(x: &GpuStorage, g: &GpuStorage, rows: usize, d: usize, eps: f32, rms: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let dx = ctx.alloc((rows * d * 4) as u64);
    if rows * d == 0 {
        return Ok(dx);
    }
    let k = Kernel {
        family: "layer_norm_backward",
        source: include_str!("../../../shaders/layer_norm_backward.wgsl"),
        entry: "layer_norm_backward_rows",
    };
    ctx.dispatch(&k, &[x, g, &dx], &[rows as u32, d as u32, f32_word(eps), (rms as u32) << 2], groups_1d(rows * WG as usize, WG));
    Ok(dx)
}
