//! GPU AdaLN modulation and gated residual (`shaders/adaln.wgsl`).

use super::{context, f32_word, groups_1d, GpuStorage, Kernel};
use crate::Result;

fn kernel(entry: &'static str) -> Kernel {
    Kernel { family: "adaln", source: include_str!("../../../shaders/adaln.wgsl"), entry }
}

/// `LN(x) * (1 + scale[b]) + shift[b]` for `rows = B * L` rows of length `d` into a new buffer.
pub fn adaln(x: &GpuStorage, rows: usize, l: usize, d: usize, shift: &GpuStorage, scale: &GpuStorage, eps: f32) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((rows * d * 4) as u64);
    if rows * d > 0 {
        let params = [rows as u32, d as u32, l as u32, f32_word(eps), (rows * d) as u32];
        ctx.dispatch(&kernel("adaln_rows"), &[x, shift, scale, &y], &params, groups_1d(rows * 128, 128));
    }
    Ok(y)
}

/// `x + gate[b] * y` over `numel = B * L * d` elements into a new buffer.
pub fn gated_residual(x: &GpuStorage, gate: &GpuStorage, y: &GpuStorage, numel: usize, l: usize, d: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let params = [0, d as u32, l as u32, 0, numel as u32];
        ctx.dispatch(&kernel("gated_residual"), &[x, gate, y, &out], &params, groups_1d(numel, 256));
    }
    Ok(out)
}
