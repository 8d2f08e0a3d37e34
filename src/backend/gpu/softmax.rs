//! GPU softmax / log-softmax over rows (`shaders/softmax.wgsl`): one workgroup per row.

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::Result;

const WG: u32 = 128;

/// Softmax (or log-softmax when `log`) of `rows` rows of length `d` into a new buffer.
pub fn softmax(x: &GpuStorage, rows: usize, d: usize, log: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((rows * d * 4) as u64);
    if rows * d > 0 {
        let k = Kernel { family: "softmax", source: include_str!("../../../shaders/softmax.wgsl"), entry: "softmax_rows" };
        ctx.dispatch(&k, &[x, &y], &[rows as u32, d as u32, log as u32], groups_1d(rows * WG as usize, WG));
    }
    Ok(y)
}

/// Backward of [`softmax`] from the forward output `y` and the upstream gradient `g` (`rows` rows
/// of length `d`) into a new buffer.
pub fn softmax_backward(y: &GpuStorage, g: &GpuStorage, rows: usize, d: usize, log: bool) -> Result<GpuStorage> {
    let ctx = context()?;
    let dx = ctx.alloc((rows * d * 4) as u64);
    if rows * d > 0 {
        let k = Kernel {
            family: "softmax_backward",
            source: include_str!("../../../shaders/softmax_backward.wgsl"),
            entry: "softmax_backward_rows",
        };
        ctx.dispatch(&k, &[y, g, &dx], &[rows as u32, d as u32, log as u32], groups_1d(rows * WG as usize, WG));
    }
    Ok(dx)
}
