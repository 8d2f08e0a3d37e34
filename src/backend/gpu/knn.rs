//! K-nearest-neighbour grouping on the GPU (`shaders/knn.wgsl`): a selection pass (indices and
//! squared distances) and a gather pass (the centred neighbourhoods).

use super::{context, groups_1d, GpuStorage, Kernel, Shader, Uniform, WG_1D};
use crate::Result;

/// Centres per workgroup of the selection pass (`KNN_WG`, the shader's WG).
pub const WG: usize = 64;
/// Largest K the shader's private sorted list holds (`KNN_KMAX`).
pub const KMAX: usize = 64;

crate::uniform! {
    /// `Params` of `knn.wgsl`.
    pub(crate) struct KnnParams = "Params" { b: u32, n: u32, m: u32, c: u32, k: u32, tiles: u32, inf: f32 }
}

/// `shaders/knn.wgsl`.
pub static SHADER: Shader = Shader {
    name: "knn",
    source: include_str!("../../../shaders/knn.wgsl"),
    common: &[],
    uniforms: &[KnnParams::LAYOUT],
};
const KNN: Kernel = Kernel { shader: &SHADER, entry: "knn" };
const GATHER: Kernel = Kernel { shader: &SHADER, entry: "knn_gather" };

/// Indices [B*M*K] (u32), squared distances [B*M*K] and groups [B*M*K*C]. Caller checks
/// `1 <= k <= min(n, KMAX)`, `c >= 3`, `b * m > 0`.
#[allow(clippy::too_many_arguments)]
pub fn knn_group(
    points: &GpuStorage,
    centers: &GpuStorage,
    b: usize,
    n: usize,
    c: usize,
    m: usize,
    k: usize,
) -> Result<(GpuStorage, GpuStorage, GpuStorage)> {
    let ctx = context()?;
    let rows = b * m * k;
    let idx = ctx.alloc((rows * 4) as u64);
    let dist = ctx.alloc((rows * 4) as u64);
    let groups = ctx.alloc((rows * c * 4) as u64);
    let tiles = m.div_ceil(WG);
    let u = |v: usize| v as u32;
    let params = KnnParams { b: u(b), n: u(n), m: u(m), c: u(c), k: u(k), tiles: u(tiles), inf: f32::INFINITY };
    ctx.dispatch(&KNN, &[points, centers, &idx, &dist], &params, groups_1d(b * tiles, 1));
    ctx.dispatch(&GATHER, &[points, centers, &idx, &groups], &params, groups_1d(rows * c, WG_1D));
    Ok((idx, dist, groups))
}
