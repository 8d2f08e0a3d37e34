//! Multi-head scaled dot-product attention with an optional boolean mask.

use super::{expect_f32, expect_rank, same_device};
use crate::autograd::record;
use crate::backend::desc::AttnShape;
use crate::backend::gpu::GpuStorage;
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Largest head dimension the fused GPU kernel handles (its per-thread accumulators are sized for it).
pub const GPU_MAX_HEAD_DIM: usize = crate::backend::gpu::attention::MAX_HEAD_DIM;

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
    let out = attention_forward(&sh, device, q, k, v, mask)?;
    let (qc, kc, vc, mc, oc) = (q.clone(), k.clone(), v.clone(), mask.cloned(), out.detach());
    Ok(record(out, OP, &all, move |d_o| {
        let (dq, dk, dv) = attention_backward(&sh, &qc, &kc, &vc, mc.as_ref(), &oc, d_o)?;
        let mut grads = vec![Some(dq), Some(dk), Some(dv)];
        if mc.is_some() {
            grads.push(None);
        }
        Ok(grads)
    }))
}

/// The forward pass on `device` (inputs already checked).
fn attention_forward(sh: &AttnShape, device: Device, q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    const OP: &str = "attention";
    let d = sh.d;
    let qs = q.shape();
    match device {
        Device::Cpu => {
            let mut out = vec![0f32; q.numel()];
            let mask = match mask {
                Some(m) => Some(m.cpu_u32()?),
                None => None,
            };
            cpu::attention::attention(sh, q.cpu_f32()?, k.cpu_f32()?, v.cpu_f32()?, mask, &mut out);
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
                sh,
                q.gpu_storage()?,
                k.gpu_storage()?,
                v.gpu_storage()?,
                mask.map(|m| m.gpu_storage()).transpose()?,
            )?;
            Ok(Tensor::from_storage(Storage::Gpu(out), qs, DType::F32))
        }
    }
}

/// (dq, dk, dv) from the output gradient `d_o`, on the inputs' device, by the dedicated backward
/// kernels (`attention_backward` on the CPU, `shaders/attention_backward.wgsl` on the GPU).
fn attention_backward(sh: &AttnShape, q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, o: &Tensor, d_o: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let device = q.device();
    let d_o = d_o.to_device(device)?;
    if sh.bh * sh.l * sh.s * sh.d == 0 {
        return Ok((Tensor::zeros(q.shape(), device)?, Tensor::zeros(k.shape(), device)?, Tensor::zeros(v.shape(), device)?));
    }
    match device {
        Device::Cpu => {
            let (mut dq, mut dk, mut dv) = (vec![0f32; q.numel()], vec![0f32; k.numel()], vec![0f32; v.numel()]);
            let mask = match mask {
                Some(m) => Some(m.cpu_u32()?),
                None => None,
            };
            cpu::attention::attention_backward(sh, q.cpu_f32()?, k.cpu_f32()?, v.cpu_f32()?, mask, o.cpu_f32()?, d_o.cpu_f32()?, &mut dq, &mut dk, &mut dv);
            let t = |x: Vec<f32>, shape: &[usize]| Tensor::from_storage(Storage::Cpu(CpuStorage::F32(x)), shape, DType::F32);
            Ok((t(dq, q.shape()), t(dk, k.shape()), t(dv, v.shape())))
        }
        Device::Gpu => {
            let (dq, dk, dv) = gpu::attention::attention_backward(
                sh,
                q.gpu_storage()?,
                k.gpu_storage()?,
                v.gpu_storage()?,
                mask.map(|m| m.gpu_storage()).transpose()?,
                o.gpu_storage()?,
                d_o.gpu_storage()?,
            )?;
            let t = |x: GpuStorage, shape: &[usize]| Tensor::from_storage(Storage::Gpu(x), shape, DType::F32);
            Ok((t(dq, q.shape()), t(dk, k.shape()), t(dv, v.shape())))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, -1.0, 1.0)
    }

    fn mask(l: usize, s: usize, dead_row: usize) -> Tensor {
        let mut m: Vec<u32> = (0..l * s).map(|i| ((i * 5 + i / s) % 3 != 0) as u32).collect();
        m[dead_row * s..(dead_row + 1) * s].fill(0);
        Tensor::from_u32(m, &[l, s], Device::Cpu).unwrap()
    }

    /// Central differences for q, k, v. eps 1e-2, atol 2e-3, rtol 1e-2 (f32; the outputs are O(1)
    /// and smooth in the inputs, truncation error ~eps^2). D = 8 and 16 run the fused AVX2 forward
    /// (on x86-64 with AVX2), D = 5 and 6 the portable GEMM forward; the backward is one path
    /// (recomputed P with the same softmax rows, GEMMs by matrixmultiply). L != S throughout.
    #[test]
    fn gradcheck_unmasked() {
        for &(b, h, l, s, d) in &[(1, 1, 3, 4, 8), (2, 2, 5, 7, 5), (1, 2, 6, 3, 16), (2, 1, 4, 9, 6)] {
            let ins = [rnd(&[b, h, l, d], 1), rnd(&[b, h, s, d], 2), rnd(&[b, h, s, d], 3)];
            gradcheck(|t| attention(&t[0], &t[1], &t[2], None), &ins, 1e-2, 2e-3, 1e-2).unwrap();
        }
    }

    /// As above with a keep-mask that has a fully masked row (zero output, zero gradient there).
    #[test]
    fn gradcheck_masked_with_fully_masked_row() {
        for &(b, h, l, s, d) in &[(1, 2, 5, 7, 8), (2, 1, 6, 5, 5)] {
            let ins = [rnd(&[b, h, l, d], 4), rnd(&[b, h, s, d], 5), rnd(&[b, h, s, d], 6), mask(l, s, 2)];
            gradcheck(|t| attention(&t[0], &t[1], &t[2], Some(&t[3])), &ins, 1e-2, 2e-3, 1e-2).unwrap();
        }
    }

    #[test]
    fn records_only_with_grad_and_mask_gets_none() {
        let (q, k, v) = (rnd(&[1, 1, 3, 4], 1), rnd(&[1, 1, 5, 4], 2), rnd(&[1, 1, 5, 4], 3));
        let m = mask(3, 5, 1);
        assert!(!attention(&q, &k, &v, Some(&m)).unwrap().requires_grad());
        k.set_requires_grad(true);
        let o = attention(&q, &k, &v, Some(&m)).unwrap();
        let g = crate::autograd::backward_with(&o, &Tensor::full(&[1, 1, 3, 4], 1.0, Device::Cpu).unwrap()).unwrap();
        assert_eq!(g.get(&k).unwrap().shape(), &[1, 1, 5, 4]);
        assert!(g.get(&q).is_none());
    }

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
