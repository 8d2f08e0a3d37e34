//! Farthest point sampling on the GPU (`shaders/fps.wgsl`): one workgroup per cloud.

use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::Result;

/// Largest N whose min-distances fit the shader's workgroup array (`FPS_SHARED_CAP`).
pub const SHARED_CAP: usize = 7168;
/// Workgroup memory `fps_shared` declares (min-distances + the argmax scratch of WG_1D and 16
/// entries), in bytes.
const SHARED_BYTES: u32 = (SHARED_CAP as u32 + 2 * WG_1D + 2 * 16) * 4;

crate::uniform! {
    /// `Params` of `fps.wgsl`.
    pub(crate) struct FpsParams = "Params" { b: u32, n: u32, m: u32, c: u32, start: u32, inf: f32 }
}

/// `shaders/fps.wgsl`.
pub static SHADER: Shader = Shader {
    name: "fps",
    source: include_str!("../../../shaders/fps.wgsl"),
    common: &[],
    uniforms: &[FpsParams::LAYOUT],
};
const SHARED: Kernel = Kernel { shader: &SHADER, entry: "fps_shared" };
const GLOBAL: Kernel = Kernel { shader: &SHADER, entry: "fps_global" };

/// `m` indices per cloud for `b` clouds of `n` points with `c` channels, as a [b*m] u32 buffer.
/// Caller checks `m <= n`, `start < n` and `m > 0`.
pub fn fps(points: &GpuStorage, b: usize, n: usize, c: usize, m: usize, start: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((b * m * 4) as u64);
    let params = FpsParams { b: b as u32, n: n as u32, m: m as u32, c: c as u32, start: start as u32, inf: f32::INFINITY };
    // Clouds map to workgroups; groups_1d with a "workgroup size" of 1 splits them over x and y.
    let groups = groups_1d(b, 1);
    if n <= SHARED_CAP && ctx.limits().max_compute_workgroup_storage_size >= SHARED_BYTES {
        ctx.dispatch(&SHARED, &[points, &out], &params, groups);
    } else {
        let scratch = ctx.alloc((b * n * 4) as u64);
        ctx.dispatch(&GLOBAL, &[points, &out, &scratch], &params, groups);
    }
    Ok(out)
}
