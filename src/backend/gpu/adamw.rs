//! Optimiser kernels on the GPU (`shaders/adamw.wgsl`).

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::backend::cpu::adamw::AdamWStep;
use crate::Result;

const SRC: &str = include_str!("../../../shaders/adamw.wgsl");
const ADAMW: Kernel = Kernel { family: "adamw", source: SRC, entry: "adamw" };
const EMA: Kernel = Kernel { family: "adamw", source: SRC, entry: "ema" };

/// One fused AdamW step over `n` elements: returns (p', m', v'). `scale` is a one-element buffer
/// multiplying the gradient (global-norm clipping computed on the device), or `None` for 1.
#[allow(clippy::too_many_arguments)]
pub fn adamw(
    p: &GpuStorage,
    g: &GpuStorage,
    m: &GpuStorage,
    v: &GpuStorage,
    scale: Option<&GpuStorage>,
    n: usize,
    h: &AdamWStep,
) -> Result<(GpuStorage, GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let bytes = (n * 4) as u64;
    let (po, mo, vo) = (ctx.alloc(bytes), ctx.alloc(bytes), ctx.alloc(bytes));
    let params = [
        n as u32,
        scale.is_some() as u32,
        h.lr.to_bits(),
        h.beta1.to_bits(),
        h.beta2.to_bits(),
        h.eps.to_bits(),
        h.weight_decay.to_bits(),
        h.bias_correction1.to_bits(),
        h.bias_correction2_sqrt.to_bits(),
    ];
    ctx.dispatch(&ADAMW, &[p, g, m, v, scale.unwrap_or(g), &po, &mo, &vo], &params, groups_1d(n, 256));
    Ok((po, mo, vo))
}

/// shadow + (1 - decay) (p - shadow) over `n` elements.
pub fn ema(shadow: &GpuStorage, p: &GpuStorage, n: usize, decay: f32) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&EMA, &[shadow, p, &out], &[n as u32, decay.to_bits()], groups_1d(n, 256));
    Ok(out)
}
