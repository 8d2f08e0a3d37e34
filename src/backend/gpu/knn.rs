//! K-nearest-neighbour grouping on the GPU (`shaders/knn.wgsl`): a selection pass (indices and
//! squared distances) and a gather pass (the centred neighbourhoods).

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::Result;

const SRC: &str = include_str!("../../../shaders/knn.wgsl");
const KNN: Kernel = Kernel { family: "knn", source: SRC, entry: "knn" };
const GATHER: Kernel = Kernel { family: "knn", source: SRC, entry: "knn_gather" };
/// Centres per workgroup of the selection pass (`WG` in knn.wgsl).
const WG: usize = 64;
/// Largest K the shader's private sorted list holds (`KMAX` in knn.wgsl).
pub const KMAX: usize = 64;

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
    let params = [b as u32, n as u32, m as u32, c as u32, k as u32, tiles as u32, f32::INFINITY.to_bits()];
    ctx.dispatch(&KNN, &[points, centers, &idx, &dist], &params, groups_1d(b * tiles, 1));
    ctx.dispatch(&GATHER, &[points, centers, &idx, &groups], &params, groups_1d(rows * c, 256));
    Ok((idx, dist, groups))
}
