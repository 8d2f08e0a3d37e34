//! Fused attention on the GPU (`shaders/attention.wgsl`); CPU twin `backend::cpu::attention`.

use super::{context, GpuStorage, Kernel};
use crate::backend::cpu::attention::AttnShape;
use crate::Result;

const KERNEL: Kernel =
    Kernel { family: "attention", source: include_str!("../../../shaders/attention.wgsl"), entry: "attention" };

/// Query rows per workgroup (BR in the shader).
const ROWS: usize = 64;
/// Largest workgroup count per dimension; more (batch, head) pairs take several dispatches.
const MAX_GROUPS: usize = 65535;

/// Records the attention pass and returns the output buffer ([bh, L, D]); the caller checked
/// D <= 128 and the mask's shape.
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
    // The mask binding needs a buffer even without a mask: a 4-byte one that is never read (a
    // separate buffer rather than q again, so no buffer is viewed as both f32 and u32).
    let dummy;
    let mask_buf = match mask {
        Some(m) => m,
        None => {
            dummy = ctx.alloc(4);
            &dummy
        }
    };
    let gx = sh.l.div_ceil(ROWS) as u32;
    let scale = 1.0 / (sh.d as f32).sqrt();
    let mut z0 = 0;
    while z0 < sh.bh {
        let nz = (sh.bh - z0).min(MAX_GROUPS);
        let params = [sh.l as u32, sh.s as u32, sh.d as u32, mask.is_some() as u32, scale.to_bits(), z0 as u32];
        ctx.dispatch(&KERNEL, &[q, k, v, mask_buf, &out], &params, [gx, nz as u32, 1]);
        z0 += nz;
    }
    Ok(out)
}

const BW_SOURCE: &str = include_str!("../../../shaders/attention_backward.wgsl");
const BW_STATS: Kernel = Kernel { family: "attention_backward", source: BW_SOURCE, entry: "attention_backward_stats" };
const BW_DKDV: Kernel = Kernel { family: "attention_backward", source: BW_SOURCE, entry: "attention_backward_dkdv" };
const BW_DQ: Kernel = Kernel { family: "attention_backward", source: BW_SOURCE, entry: "attention_backward_dq" };
/// Rows (queries or keys) per backward workgroup (WG in the shader).
const BW_ROWS: usize = 64;

/// Records the three backward passes (row stats, dK/dV over key tiles, dQ over query tiles) and
/// returns (dq [bh, L, D], dk, dv [bh, S, D]); `o` is the forward output, `d_o` its gradient.
/// Scratch is only the [bh, L, 2] row statistics; the caller checked D <= 128 and handles empty
/// problems (their gradients are zeros, which this does not write).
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
    let dummy;
    let mask_buf = match mask {
        Some(m) => m,
        None => {
            dummy = ctx.alloc(4);
            &dummy
        }
    };
    let scale = 1.0 / (sh.d as f32).sqrt();
    let (gl, gs) = (sh.l.div_ceil(BW_ROWS) as u32, sh.s.div_ceil(BW_ROWS) as u32);
    let mut z0 = 0;
    while z0 < sh.bh {
        let nz = (sh.bh - z0).min(MAX_GROUPS);
        let params = [sh.l as u32, sh.s as u32, sh.d as u32, mask.is_some() as u32, scale.to_bits(), z0 as u32];
        ctx.dispatch(&BW_STATS, &[q, k, mask_buf, o, d_o, &stats], &params, [gl, nz as u32, 1]);
        ctx.dispatch(&BW_DKDV, &[q, k, v, mask_buf, d_o, &stats, &dk, &dv], &params, [gs, nz as u32, 1]);
        ctx.dispatch(&BW_DQ, &[q, k, v, mask_buf, d_o, &stats, &dq], &params, [gl, nz as u32, 1]);
        z0 += nz;
    }
    Ok((dq, dk, dv))
}
