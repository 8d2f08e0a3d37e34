//! Farthest point sampling on the GPU (`shaders/fps.wgsl`): one workgroup per cloud.

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::Result;

const SRC: &str = include_str!("../../../shaders/fps.wgsl");
const SHARED: Kernel = Kernel { family: "fps", source: SRC, entry: "fps_shared" };
const GLOBAL: Kernel = Kernel { family: "fps", source: SRC, entry: "fps_global" };
/// Largest N whose min-distances fit the shader's workgroup array (`SHARED_CAP` in fps.wgsl).
pub const SHARED_CAP: usize = 7168;
/// Workgroup memory `fps_shared` declares (min-distances + the argmax scratch), in bytes.
const SHARED_BYTES: u32 = (SHARED_CAP as u32 + 2 * 256 + 2 * 16) * 4;

/// `m` indices per cloud for `b` clouds of `n` points with `c` channels, as a [b*m] u32 buffer.
/// Caller checks `m <= n`, `start < n` and `m > 0`.
pub fn fps(points: &GpuStorage, b: usize, n: usize, c: usize, m: usize, start: usize) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((b * m * 4) as u64);
    let params = [b as u32, n as u32, m as u32, c as u32, start as u32, f32::INFINITY.to_bits()];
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
