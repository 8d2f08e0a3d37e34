//! Batched matrix multiplication with optional transposes and a fused bias.

use super::{expect_f32, same_device};
use crate::backend::cpu::matmul::Gemm;
use crate::backend::{cpu, gpu};
use crate::tensor::{CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// `a [.., M, K] @ b [.., K, N] -> [.., M, N]`; `b` either has exactly `a`'s batch dims or is 2-D
/// (one matrix for every batch item). Same as `matmul_ex(a, b, false, false, None)`.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    matmul_ex(a, b, false, false, None)
}

/// `op(a) @ op(b) (+ bias)` where `op(a)` is a's last two dims, transposed when `trans_a`
/// (so `a` is stored `[.., K, M]`), likewise `b` (stored `[.., N, K]` when `trans_b`).
///
/// Semantics (both backends): out[z, i, j] = bias[j] + sum_p opA[z, i, p] * opB[z, p, j] with f32
/// accumulation; K = 0 gives the bias (or zeros). `b` is 2-D (broadcast over a's batch) or has
/// the same batch dims as `a`; `bias` is `[N]`. `Linear` is `matmul_ex(x, w, false, true, Some(b))`
/// with `w` `[out, in]`. Accumulation order differs between backends (and from a naive loop), so
/// results agree to rounding, not bit for bit.
pub fn matmul_ex(a: &Tensor, b: &Tensor, trans_a: bool, trans_b: bool, bias: Option<&Tensor>) -> Result<Tensor> {
    const OP: &str = "matmul";
    let mut inputs = vec![a, b];
    inputs.extend(bias);
    expect_f32(OP, &inputs)?;
    let device = same_device(OP, &inputs)?;
    let (g, out_shape) = plan(a.shape(), b.shape(), trans_a, trans_b, bias.map(|t| t.shape()))?;
    match device {
        Device::Cpu => {
            let mut out = vec![0f32; g.batch * g.m * g.n];
            let bias = match bias {
                Some(t) => Some(t.cpu_f32()?),
                None => None,
            };
            cpu::matmul::gemm(&g, a.cpu_f32()?, b.cpu_f32()?, bias, &mut out);
            Ok(Tensor::from_storage(Storage::Cpu(CpuStorage::F32(out)), &out_shape, DType::F32))
        }
        Device::Gpu => {
            let out = gpu::matmul::gemm(&g, a.gpu_storage()?, b.gpu_storage()?, bias.map(|t| t.gpu_storage()).transpose()?)?;
            Ok(Tensor::from_storage(Storage::Gpu(out), &out_shape, DType::F32))
        }
    }
}

/// Checks the shapes and returns the GEMM layout and the output shape.
fn plan(
    a: &[usize],
    b: &[usize],
    trans_a: bool,
    trans_b: bool,
    bias: Option<&[usize]>,
) -> Result<(Gemm, Vec<usize>)> {
    const OP: &str = "matmul";
    let desc = || {
        format!(
            "a {a:?}{} @ b {b:?}{}{}",
            if trans_a { " (transposed)" } else { "" },
            if trans_b { " (transposed)" } else { "" },
            bias.map_or(String::new(), |s| format!(" + bias {s:?}"))
        )
    };
    if a.len() < 2 || b.len() < 2 {
        return Err(Error::shape(OP, format!("both sides need at least 2 dims: {}", desc())));
    }
    let (ra, rb) = (a.len(), b.len());
    let (m, ka) = if trans_a { (a[ra - 1], a[ra - 2]) } else { (a[ra - 2], a[ra - 1]) };
    let (kb, n) = if trans_b { (b[rb - 1], b[rb - 2]) } else { (b[rb - 2], b[rb - 1]) };
    if ka != kb {
        return Err(Error::shape(OP, format!("inner dimensions differ ({ka} vs {kb}): {}", desc())));
    }
    let a_batch = &a[..ra - 2];
    let b_batch = &b[..rb - 2];
    let b_batched = rb > 2;
    if b_batched && a_batch != b_batch {
        return Err(Error::shape(
            OP,
            format!("batch dims must be equal or b must be 2-D: {a_batch:?} vs {b_batch:?} in {}", desc()),
        ));
    }
    if let Some(s) = bias {
        if s != [n] {
            return Err(Error::shape(OP, format!("bias must be [{n}]: {}", desc())));
        }
    }
    let batch = a_batch.iter().product();
    let mut out = a_batch.to_vec();
    out.extend([m, n]);
    Ok((Gemm { batch, m, k: ka, n, trans_a, trans_b, b_batched }, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shape_errors_name_the_op_and_shapes() {
        let t = |s: &[usize]| Tensor::zeros(s, Device::Cpu).unwrap();
        let e = matmul(&t(&[2, 3]), &t(&[4, 5])).unwrap_err().to_string();
        assert!(e.contains("matmul") && e.contains("[2, 3]") && e.contains("[4, 5]"), "{e}");
        assert!(matmul(&t(&[3]), &t(&[3, 1])).is_err());
        assert!(matmul(&t(&[2, 2, 3]), &t(&[3, 3, 4])).is_err());
        assert!(matmul_ex(&t(&[2, 3]), &t(&[4, 3]), false, true, Some(&t(&[3]))).is_err());
        let u = Tensor::from_u32(vec![0; 6], &[2, 3], Device::Cpu).unwrap();
        assert!(matmul(&u, &t(&[3, 2])).is_err());
        let ok = matmul_ex(&t(&[5, 2, 3]), &t(&[4, 3]), false, true, Some(&t(&[4]))).unwrap();
        assert_eq!(ok.shape(), &[5, 2, 4]);
        let ok = matmul_ex(&t(&[2, 5, 3, 2]), &t(&[2, 5, 3, 4]), true, false, None).unwrap();
        assert_eq!(ok.shape(), &[2, 5, 2, 4]);
    }
}
