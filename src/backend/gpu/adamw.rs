//! Optimiser kernels on the GPU (`shaders/adamw.wgsl`).

use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::backend::desc::AdamWStep;
use crate::Result;

crate::uniform! {
    /// `AdamWParams` of `adamw.wgsl`.
    pub(crate) struct AdamWParams = "AdamWParams" {
        n: u32,
        use_scale: u32,
        lr: f32,
        beta1: f32,
        beta2: f32,
        eps: f32,
        weight_decay: f32,
        bias_correction1: f32,
        bias_correction2_sqrt: f32,
    }
}

crate::uniform! {
    /// `EmaParams` of `adamw.wgsl`.
    pub(crate) struct EmaParams = "EmaParams" { n: u32, decay: f32 }
}

/// `shaders/adamw.wgsl`.
pub static SHADER: Shader = Shader {
    name: "adamw",
    source: include_str!("../../../shaders/adamw.wgsl"),
    common: &[],
    uniforms: &[AdamWParams::LAYOUT, EmaParams::LAYOUT],
};
const ADAMW: Kernel = Kernel { shader: &SHADER, entry: "adamw" };
const EMA: Kernel = Kernel { shader: &SHADER, entry: "ema" };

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
    let params = AdamWParams {
        n: n as u32,
        use_scale: scale.is_some() as u32,
        lr: h.lr,
        beta1: h.beta1,
        beta2: h.beta2,
        eps: h.eps,
        weight_decay: h.weight_decay,
        bias_correction1: h.bias_correction1,
        bias_correction2_sqrt: h.bias_correction2_sqrt,
    };
    ctx.dispatch(&ADAMW, &[p, g, m, v, ctx.or_placeholder(scale), &po, &mo, &vo], &params, groups_1d(n, WG_1D));
    Ok((po, mo, vo))
}

/// shadow + (1 - decay) (p - shadow) over `n` elements.
pub fn ema(shadow: &GpuStorage, p: &GpuStorage, n: usize, decay: f32) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    ctx.dispatch(&EMA, &[shadow, p, &out], &EmaParams { n: n as u32, decay }, groups_1d(n, WG_1D));
    Ok(out)
}
