//! Farthest point sampling (FPS).

use super::{expect_f32, expect_rank};
use crate::backend::cpu::fps as cpu;
use crate::backend::gpu::fps as gpu;
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Batched farthest point sampling: `points` [B, N, C] f32 (C >= 3; distances use the first three
/// channels, xyz) -> U32 indices [B, M], on the device of `points`.
///
/// Semantics (identical on CPU and GPU, bit for bit):
/// * the first index is `start` (default 0, as pytorch3d and the pointnet2 kernel do);
/// * each next index is the argmax over the points not yet chosen of the min squared distance
///   to the chosen ones, the distance being `dx*dx + dy*dy + dz*dz` in f32, in that order, with
///   no fma; the running minimum starts at `f32::MAX`;
/// * ties go to the LOWER index;
/// * duplicate points are allowed: a chosen point is never chosen again, so once only duplicates
///   of chosen points are left they come in index order, and M == N gives a permutation
///   (pytorch3d would repeat an index there; on clouds without duplicates the two agree);
/// * M == 0 returns [B, 0]; M > N and `start` >= N are errors; NaN coordinates give an
///   unspecified (but valid-index) order.
///
/// GPU: one workgroup of 256 threads per cloud; the running min-distances live in workgroup
/// memory when N <= 7168 (and the adapter allows ~30 KiB), else in a global scratch buffer.
pub fn fps(points: &Tensor, m: usize, start: Option<usize>) -> Result<Tensor> {
    const OP: &str = "fps";
    expect_f32(OP, &[points])?;
    expect_rank(OP, "points", points, 3)?;
    let (b, n, c) = (points.shape()[0], points.shape()[1], points.shape()[2]);
    if c < 3 {
        return Err(Error::shape(OP, format!("points: expected [B, N, C] with C >= 3 (xyz first), found shape {:?}", points.shape())));
    }
    if m > n {
        return Err(Error::invalid(OP, format!("cannot sample M = {m} points from a cloud of N = {n} (points shape {:?})", points.shape())));
    }
    if let Some(s) = start {
        if s >= n {
            return Err(Error::invalid(OP, format!("start index {s} out of range for N = {n} points (points shape {:?})", points.shape())));
        }
    }
    let start = start.unwrap_or(0);
    let device = points.device();
    if b * m == 0 {
        return Tensor::from_u32(Vec::new(), &[b, m], Device::Cpu)?.to_device(device);
    }
    let storage = match device {
        Device::Cpu => Storage::Cpu(CpuStorage::U32(cpu::fps(points.cpu_f32()?, b, n, c, m, start))),
        Device::Gpu => Storage::Gpu(gpu::fps(points.gpu_storage()?, b, n, c, m, start)?),
    };
    Ok(Tensor::from_storage(storage, &[b, m], DType::U32))
}
