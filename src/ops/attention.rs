//! Multi-head scaled dot-product attention with an optional boolean mask.

use super::{expect_f32, expect_rank, same_device};
use crate::backend::cpu::attention::AttnShape;
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Largest head dimension the fused GPU kernel handles (its per-thread accumulators are sized for it).
pub const GPU_MAX_HEAD_DIM: usize = 128;

/// `softmax(q k^T / sqrt(D), masked entries at -inf) v` per batch item and head.
///
/// Shapes: `q [B, H, L, D]`, `k` and `v [B, H, S, D]`, optional `mask` U32 `[L, S]` (1 = keep,
/// 0 = masked; shared by every batch item and head) -> `[B, H, L, D]`.
/// A query row whose keys are all masked (or S = 0) outputs zeros on both backends (not NaN, as
/// a literal softmax over all -inf would give). The GPU kernel is one fused, S-tiled online-softmax
/// pass and takes D <= 128 (an error above that); the CPU path takes any D.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    const OP: &str = "attention";
    expect_f32(OP, &[q, k, v])?;
    let mut all = vec![q, k, v];
    all.extend(mask);
    let device = same_device(OP, &all)?;
    expect_rank(OP, "q", q, 4)?;
    expect_rank(OP, "k", k, 4)?;
    expect_rank(OP, "v", v, 4)?;
    let (qs, ks, vs) = (q.shape(), k.shape(), v.shape());
    let (b, h, l, d) = (qs[0], qs[1], qs[2], qs[3]);
    let s = ks[2];
    if ks != vs || ks[0] != b || ks[1] != h || ks[3] != d {
        return Err(Error::shape(
            OP,
            format!("expected q [B,H,L,D], k and v [B,H,S,D]; found q {qs:?}, k {ks:?}, v {vs:?}"),
        ));
    }
    if let Some(m) = mask {
        m.expect_dtype(OP, DType::U32)?;
        if m.shape() != [l, s] {
            return Err(Error::shape(OP, format!("mask must be [L, S] = [{l}, {s}]; found {:?} (q {qs:?}, k {ks:?})", m.shape())));
        }
    }
    let sh = AttnShape { bh: b * h, l, s, d };
    match device {
        Device::Cpu => {
            let mut out = vec![0f32; b * h * l * d];
            let mask = match mask {
                Some(m) => Some(m.cpu_u32()?),
                None => None,
            };
            cpu::attention::attention(&sh, q.cpu_f32()?, k.cpu_f32()?, v.cpu_f32()?, mask, &mut out);
            Ok(Tensor::from_storage(Storage::Cpu(CpuStorage::F32(out)), qs, DType::F32))
        }
        Device::Gpu => {
            if d > GPU_MAX_HEAD_DIM {
                return Err(Error::invalid(
                    OP,
                    format!("the GPU kernel takes head dim D <= {GPU_MAX_HEAD_DIM}; found D = {d} (q {qs:?})"),
                ));
            }
            let out = gpu::attention::attention(
                &sh,
                q.gpu_storage()?,
                k.gpu_storage()?,
                v.gpu_storage()?,
                mask.map(|m| m.gpu_storage()).transpose()?,
            )?;
            Ok(Tensor::from_storage(Storage::Gpu(out), qs, DType::F32))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shape_errors_name_the_op_and_shapes() {
        let t = |s: &[usize]| Tensor::zeros(s, Device::Cpu).unwrap();
        let e = attention(&t(&[1, 2, 3, 4]), &t(&[1, 2, 5, 8]), &t(&[1, 2, 5, 8]), None).unwrap_err().to_string();
        assert!(e.contains("attention") && e.contains("[1, 2, 3, 4]") && e.contains("[1, 2, 5, 8]"), "{e}");
        assert!(attention(&t(&[2, 3, 4]), &t(&[2, 3, 4]), &t(&[2, 3, 4]), None).is_err());
        let bad_mask = Tensor::from_u32(vec![1; 12], &[4, 3], Device::Cpu).unwrap();
        assert!(attention(&t(&[1, 1, 3, 2]), &t(&[1, 1, 4, 2]), &t(&[1, 1, 4, 2]), Some(&bad_mask)).is_err());
        let f_mask = t(&[3, 4]);
        assert!(attention(&t(&[1, 1, 3, 2]), &t(&[1, 1, 4, 2]), &t(&[1, 1, 4, 2]), Some(&f_mask)).is_err());
        let ok = Tensor::from_u32(vec![1; 12], &[3, 4], Device::Cpu).unwrap();
        let o = attention(&t(&[1, 1, 3, 2]), &t(&[1, 1, 4, 2]), &t(&[1, 1, 4, 2]), Some(&ok)).unwrap();
        assert_eq!(o.shape(), &[1, 1, 3, 2]);
    }
}
