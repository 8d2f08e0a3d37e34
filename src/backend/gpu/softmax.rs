//! GPU softmax / log-softmax over rows (`shaders/softmax.wgsl`): one workgroup per row.

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_ROW};
use crate::Result;

crate::uniform! {
    /// `Params` of `softmax.wgsl` and `softmax_backward.wgsl`.
    pub(crate) struct SoftmaxParams = "Params" { rows: u32, d: u32, log: u32 }
}

/// `shaders/softmax.wgsl`.
pub static SHADER: Shader = Shader {
    name: "softmax",
    source: include_str!("../../../shaders/softmax.wgsl"),
    common: &[Common::Reduce],
    uniforms: &[SoftmaxParams::LAYOUT],
};
const ROWS: Kernel = Kernel { shader: &SHADER, entry: "softmax_rows" };

/// Softmax (or log-softmax when `log`) of `rows` rows of length `d` into a new buffer.
pub fn softmax(x: &GpuStorage, rows: usize, d: usize, log: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((rows * d * 4) as u64);
    if rows * d > 0 {
        let params = SoftmaxParams { rows: rows as u32, d: d as u32, log: log as u32 };
        ctx.dispatch(&ROWS, &[x, &y], &params, groups_1d(rows * WG_ROW as usize, WG_ROW));
    }
    Ok(y)
}

/// `shaders/softmax_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "softmax_backward",
    source: include_str!("../../../shaders/softmax_backward.wgsl"),
    common: &[Common::Reduce],
    uniforms: &[SoftmaxParams::LAYOUT],
};
const BACKWARD_ROWS: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "softmax_backward_rows" };

/// Backward of [`softmax`] from the forward output `y` and the upstream gradient `g` (`rows` rows
/// of length `d`) into a new buffer.
pub fn softmax_backward(y: &GpuStorage, g: &GpuStorage, rows: usize, d: usize, log: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let dx = ctx.alloc((rows * d * 4) as u64);
    if rows * d > 0 {
        let params = SoftmaxParams { rows: rows as u32, d: d as u32, log: log as u32 };
        ctx.dispatch(&BACKWARD_ROWS, &[y, g, &dx], &params, groups_1d(rows * WG_ROW as usize, WG_ROW));
    }
    Ok(dx)
}
