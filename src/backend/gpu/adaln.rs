//! GPU AdaLN modulation and gated residual (`shaders/adaln.wgsl`).

use super::prelude::Common;
use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D, WG_ROW};
use crate::Result;

crate::uniform! {
    /// `Params` of `adaln.wgsl`.
    pub(crate) struct AdalnParams = "Params" { rows: u32, d: u32, l: u32, eps: f32, numel: u32 }
}

/// `shaders/adaln.wgsl`.
pub static SHADER: Shader = Shader {
    name: "adaln",
    source: include_str!("../../../shaders/adaln.wgsl"),
    common: &[Common::Reduce, Common::RowStats],
    uniforms: &[AdalnParams::LAYOUT],
};
const ROWS: Kernel = Kernel { shader: &SHADER, entry: "adaln_rows" };
const GATED_RESIDUAL: Kernel = Kernel { shader: &SHADER, entry: "gated_residual" };

/// `LN(x) * (1 + scale[b]) + shift[b]` for `rows = B * L` rows of length `d` into a new buffer.
pub fn adaln(x: &GpuStorage, rows: usize, l: usize, d: usize, shift: &GpuStorage, scale: &GpuStorage, eps: f32) -> Result<GpuStorage> {
    let ctx = context()?;
    let y = ctx.alloc((rows * d * 4) as u64);
    if rows * d > 0 {
        let params = AdalnParams { rows: rows as u32, d: d as u32, l: l as u32, eps, numel: (rows * d) as u32 };
        ctx.dispatch(&ROWS, &[x, shift, scale, &y], &params, groups_1d(rows * WG_ROW as usize, WG_ROW));
    }
    Ok(y)
}

/// `x + gate[b] * y` over `numel = B * L * d` elements into a new buffer.
pub fn gated_residual(x: &GpuStorage, gate: &GpuStorage, y: &GpuStorage, numel: usize, l: usize, d: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((numel * 4) as u64);
    if numel > 0 {
        let params = AdalnParams { rows: 0, d: d as u32, l: l as u32, eps: 0.0, numel: numel as u32 };
        ctx.dispatch(&GATED_RESIDUAL, &[x, gate, y, &out], &params, groups_1d(numel, WG_1D));
    }
    Ok(out)
}
