//! K-nearest-neighbour grouping of points around centres (the point-patch tokeniser's input).

use super::{expect_f32, expect_rank, same_device};
use crate::backend::cpu::knn as cpu;
use crate::backend::gpu::knn as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// The result of [`knn_group`].
#[derive(Clone, Debug)]
pub struct KnnGroup {
    /// U32 [B, M, K]: neighbour indices into the N points, nearest first.
    pub indices: Tensor,
    /// F32 [B, M, K]: their squared distances to the centre, ascending.
    pub dist2: Tensor,
    /// F32 [B, M, K, C]: the neighbourhoods, xyz relative to the centre, other channels as given.
    pub groups: Tensor,
}

/// The K nearest of `points` [B, N, C] f32 (C >= 3, xyz first) to each of `centers` [B, M, 3]
/// f32, within the same cloud, on the inputs' device.
///
/// Semantics (identical on CPU and GPU, bit for bit):
/// * distance = squared Euclidean over xyz, `dx*dx + dy*dy + dz*dz` in f32, in that order,
///   `dx = p.x - c.x`, no fma;
/// * neighbours ascend by distance, ties by lower index (a strict total order, so the answer is
///   unique); a centre that is itself a point finds itself first (distance 0), and so do its
///   duplicates, in index order;
/// * `groups[b, m, j] = p - c` on channels 0..3 and `p` on channels 3..C (e.g. rgb, not centred);
/// * errors: K == 0, K > N, C < 3, rank or batch mismatch, and on the GPU K > 64 (the shader's
///   private sorted list; no silent CPU fallback, since that would need a read-back).
///
/// GPU: one thread per centre with its sorted K-list in private memory, point tiles of 256 through
/// workgroup memory; a second pass writes the groups.
pub fn knn_group(points: &Tensor, centers: &Tensor, k: usize) -> Result<KnnGroup> {
    const OP: &str = "knn_group";
    expect_f32(OP, &[points, centers])?;
    let device = same_device(OP, &[points, centers])?;
    expect_rank(OP, "points", points, 3)?;
    expect_rank(OP, "centers", centers, 3)?;
    let (b, n, c) = (points.shape()[0], points.shape()[1], points.shape()[2]);
    let (bc, m, d) = (centers.shape()[0], centers.shape()[1], centers.shape()[2]);
    let shapes = format!("points {:?}, centers {:?}", points.shape(), centers.shape());
    if c < 3 {
        return Err(Error::shape(OP, format!("points: expected [B, N, C] with C >= 3 (xyz first); {shapes}")));
    }
    if d != 3 {
        return Err(Error::shape(OP, format!("centers: expected [B, M, 3]; {shapes}")));
    }
    if bc != b {
        return Err(Error::shape(OP, format!("batch mismatch: points have B = {b}, centers B = {bc}; {shapes}")));
    }
    if k == 0 {
        return Err(Error::invalid(OP, format!("K must be at least 1, found K = 0; {shapes}")));
    }
    if k > n {
        return Err(Error::invalid(OP, format!("K = {k} neighbours requested from N = {n} points; {shapes}")));
    }
    if device == Device::Gpu && k > gpu::KMAX {
        return Err(Error::invalid(OP, format!("the gpu kernel supports K <= {}, found K = {k}; {shapes}", gpu::KMAX)));
    }
    let (idx_shape, grp_shape) = ([b, m, k], [b, m, k, c]);
    if b * m == 0 {
        return Ok(KnnGroup {
            indices: Tensor::from_u32(Vec::new(), &idx_shape, Device::Cpu)?.to_device(device)?,
            dist2: Tensor::from_vec(Vec::new(), &idx_shape, Device::Cpu)?.to_device(device)?,
            groups: Tensor::from_vec(Vec::new(), &grp_shape, Device::Cpu)?.to_device(device)?,
        });
    }
    let (si, sd, sg) = match device {
        Device::Cpu => {
            let r = cpu::knn_group(points.cpu_f32()?, centers.cpu_f32()?, b, n, c, m, k);
            (Storage::Cpu(CpuStorage::U32(r.indices)), Storage::Cpu(CpuStorage::F32(r.dist2)), Storage::Cpu(CpuStorage::F32(r.groups)))
        }
        Device::Gpu => {
            let (i, d, g) = gpu::knn_group(points.gpu_storage()?, centers.gpu_storage()?, b, n, c, m, k)?;
            (Storage::Gpu(i), Storage::Gpu(d), Storage::Gpu(g))
        }
    };
    Ok(KnnGroup {
        indices: Tensor::from_storage(si, &idx_shape, DType::U32),
        dist2: Tensor::from_storage(sd, &idx_shape, DType::F32),
        groups: Tensor::from_storage(sg, &grp_shape, DType::F32),
    })
}
