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
