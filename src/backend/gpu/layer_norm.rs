//! GPU layer norm / RMS norm (`shaders/layer_norm.wgsl`): one workgroup per row.

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_ROW};
use crate::Result;

crate::uniform! {
    /// `Params` of `layer_norm.wgsl` and `layer_norm_backward.wgsl`. flags: bit 0 weight given,
    /// bit 1 bias given, bit 2 RMS norm.
    pub(crate) struct NormParams = "Params" { rows: u32, d: u32, eps: f32, flags: u32 }
}

/// `shaders/layer_norm.wgsl`.
pub static SHADER: Shader = Shader {
    name: "layer_norm",
    source: include_str!("../../../shaders/layer_norm.wgsl"),
    common: &[Common::Reduce, Common::RowStats, Common::NormParams],
    uniforms: &[NormParams::LAYOUT],
};
const ROWS: Kernel = Kernel { shader: &SHADER, entry: "layer_norm_rows" };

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
    ctx.dispatch(
        &ROWS,
        &[x, ctx.or_placeholder(w), ctx.or_placeholder(b), &y],
        &NormParams { rows: rows as u32, d: d as u32, eps, flags },
        groups_1d(rows * WG_ROW as usize, WG_ROW),
    );
    Ok(y)
}

/// `shaders/layer_norm_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "layer_norm_backward",
    source: include_str!("../../../shaders/layer_norm_backward.wgsl"),
    common: &[Common::Reduce, Common::RowStats, Common::NormParams],
    uniforms: &[NormParams::LAYOUT],
};
const BACKWARD_ROWS: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "layer_norm_backward_rows" };

/// `dx` from `x` and `g = dL/dxhat` (see `cpu::layer_norm::normalize_backward`).
pub fn normalize_backward(x: &GpuStorage, g: &GpuStorage, rows: usize, d: usize, eps: f32, rms: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let dx = ctx.alloc((rows * d * 4) as u64);
    if rows * d == 0 {
        return Ok(dx);
    }
    let params = NormParams { rows: rows as u32, d: d as u32, eps, flags: (rms as u32) << 2 };
    ctx.dispatch(&BACKWARD_ROWS, &[x, g, &dx], &params, groups_1d(rows * WG_ROW as usize, WG_ROW));
    Ok(dx)
}
