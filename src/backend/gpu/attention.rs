//! Fused attention on the GPU (`shaders/attention.wgsl`); CPU twin `backend::cpu::attention`.

use super::prelude::Common;
use super::{context, for_each_chunk, GpuStorage, Kernel, Shader, Uniform};
use crate::backend::desc::AttnShape;
use crate::Result;

/// Query rows per forward workgroup (`ATTN_ROWS`, the shader's BR).
pub const ROWS: usize = 64;
/// Rows (queries or keys) per backward workgroup (`ATTN_BW_ROWS`, the shader's WG).
pub const BW_ROWS: usize = 64;
/// Largest head dim the kernels hold in registers and workgroup memory (`ATTN_MAX_HEAD_DIM`).
pub const MAX_HEAD_DIM: usize = 128;

crate::uniform! {
    /// `Params` of `attention.wgsl` and `attention_backward.wgsl`.
    pub(crate) struct AttnParams = "Params" {
        l: u32,
        s: u32,
        d: u32,
        has_mask: u32,
        scale: f32,
        bh0: u32,
    }
}

/// `shaders/attention.wgsl`.
pub static SHADER: Shader = Shader {
    name: "attention",
    source: include_str!("../../../shaders/attention.wgsl"),
    common: &[Common::AttnParams],
    uniforms: &[AttnParams::LAYOUT],
};
const KERNEL: Kernel = Kernel { shader: &SHADER, entry: "attention" };

fn params(sh: &AttnShape, has_mask: bool, bh0: usize) -> AttnParams {
    let scale = 1.0 / (sh.d as f32).sqrt();
    AttnParams { l: sh.l as u32, s: sh.s as u32, d: sh.d as u32, has_mask: has_mask as u32, scale, bh0: bh0 as u32 }
}

/// Records the attention pass and returns the output buffer ([bh, L, D]); the caller checked
/// D <= MAX_HEAD_DIM and the mask's shape.
pub fn attention(
    sh: &AttnShape,
    q: &GpuStorage,
    k: &GpuStorage,
    v: &GpuStorage,
    mask: Option<&GpuStorage>,
) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((sh.bh * sh.l * sh.d * 4) as u64);
    if sh.bh * sh.l * sh.d == 0 {
        return Ok(out);
    }
    let mask_buf = ctx.or_placeholder(mask);
    let gx = sh.l.div_ceil(ROWS) as u32;
    for_each_chunk(sh.bh, |z0, nz| {
        ctx.dispatch(&KERNEL, &[q, k, v, mask_buf, &out], &params(sh, mask.is_some(), z0), [gx, nz as u32, 1]);
    });
    Ok(out)
}

/// `shaders/attention_backward.wgsl`.
pub static BACKWARD_SHADER: Shader = Shader {
    name: "attention_backward",
    source: include_str!("../../../shaders/attention_backward.wgsl"),
    common: &[Common::AttnParams],
    uniforms: &[AttnParams::LAYOUT],
};
const BW_STATS: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "attention_backward_stats" };
const BW_DKDV: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "attention_backward_dkdv" };
const BW_DQ: Kernel = Kernel { shader: &BACKWARD_SHADER, entry: "attention_backward_dq" };

/// Records the three backward passes (row stats, dK/dV over key tiles, dQ over query tiles) and
/// returns (dq [bh, L, D], dk, dv [bh, S, D]); `o` is the forward output, `d_o` its gradient.
/// Scratch is only the [bh, L, 2] row statistics; the caller checked D <= MAX_HEAD_DIM and
/// handles empty problems (their gradients are zeros, which this does not write).
pub fn attention_backward(
    sh: &AttnShape,
    q: &GpuStorage,
    k: &GpuStorage,
    v: &GpuStorage,
    mask: Option<&GpuStorage>,
    o: &GpuStorage,
    d_o: &GpuStorage,
) -> Result<(GpuStorage, GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let dq = ctx.alloc((sh.bh * sh.l * sh.d * 4).max(4) as u64);
    let dk = ctx.alloc((sh.bh * sh.s * sh.d * 4).max(4) as u64);
    let dv = ctx.alloc((sh.bh * sh.s * sh.d * 4).max(4) as u64);
    if sh.bh * sh.l * sh.s * sh.d == 0 {
        // The caller returns zeros itself for empty problems; nothing to record.
        return Ok((dq, dk, dv));
    }
    let stats = ctx.alloc((sh.bh * sh.l * 2 * 4) as u64);
    let mask_buf = ctx.or_placeholder(mask);
    let (gl, gs) = (sh.l.div_ceil(BW_ROWS) as u32, sh.s.div_ceil(BW_ROWS) as u32);
    for_each_chunk(sh.bh, |z0, nz| {
        let params = params(sh, mask.is_some(), z0);
        ctx.dispatch(&BW_STATS, &[q, k, mask_buf, o, d_o, &stats], &params, [gl, nz as u32, 1]);
        ctx.dispatch(&BW_DKDV, &[q, k, v, mask_buf, d_o, &stats, &dk, &dv], &params, [gs, nz as u32, 1]);
        ctx.dispatch(&BW_DQ, &[q, k, v, mask_buf, d_o, &stats, &dq], &params, [gl, nz as u32, 1]);
    });
    Ok((dq, dk, dv))
}
