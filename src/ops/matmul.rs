//! Batched matrix multiplication with optional transposes and a fused bias.

use super::{expect_f32, same_device};
use crate::autograd::record;
use crate::backend::desc::Gemm;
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
    let out = matmul_forward(&g, &out_shape, device, a, b, bias)?;
    let (ac, bc, n) = (a.clone(), b.clone(), g.n);
    let bias_c = bias.cloned();
    Ok(record(out, OP, &inputs, move |dc| {
        let ga = if ac.requires_grad() { Some(grad_a(&ac, &bc, dc, trans_a, trans_b)?) } else { None };
        let gb = if bc.requires_grad() { Some(grad_b(&ac, &bc, dc, trans_a, trans_b)?) } else { None };
        let mut grads = vec![ga, gb];
        if let Some(t) = &bias_c {
            // The bias is added to every row of every batch item.
            grads.push(if t.requires_grad() { Some(super::elementwise::sum_to_shape(dc, &[n])?) } else { None });
        }
        Ok(grads)
    }))
}

/// The GEMM itself, on `device`.
fn matmul_forward(g: &Gemm, out_shape: &[usize], device: Device, a: &Tensor, b: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    match device {
        Device::Cpu => {
            let mut out = cpu::alloc::uninit_output(g.batch * g.m * g.n);
            let bias = match bias {
                Some(t) => Some(t.cpu_f32()?),
                None => None,
            };
            cpu::matmul::gemm(g, a.cpu_f32()?, b.cpu_f32()?, bias, &mut out);
            // SAFETY: gemm writes every element of its output.
            let out = unsafe { cpu::alloc::assume_init(out) };
            Ok(Tensor::from_storage(Storage::Cpu(CpuStorage::F32(out)), out_shape, DType::F32))
        }
        Device::Gpu => {
            let out = gpu::matmul::gemm(g, a.gpu_storage()?, b.gpu_storage()?, bias.map(|t| t.gpu_storage()).transpose()?)?;
            Ok(Tensor::from_storage(Storage::Gpu(out), out_shape, DType::F32))
        }
    }
}

/// d a of `op(a) @ op(b)`: `dC @ op(b)^T`, transposed back when `a` is stored transposed.
fn grad_a(a: &Tensor, b: &Tensor, dc: &Tensor, ta: bool, tb: bool) -> Result<Tensor> {
    if !ta {
        return matmul_ex(dc, b, false, !tb, None);
    }
    if b.rank() == 2 && a.rank() > 2 {
        // A 2-D b cannot be the batched left operand: form dC @ op(b)^T and swap its last two dims.
        let r = a.rank();
        return super::layout::transpose(&matmul_ex(dc, b, false, !tb, None)?, r - 2, r - 1);
    }
    // a is stored [K, M]: its gradient is op(b) @ dC^T.
    matmul_ex(b, dc, tb, true, None)
}

/// d b of `op(a) @ op(b)`: `op(a)^T @ dC` (transposed when `b` is stored transposed), summed over
/// the batch when a 2-D `b` was shared by every batch item.
fn grad_b(a: &Tensor, b: &Tensor, dc: &Tensor, ta: bool, tb: bool) -> Result<Tensor> {
    if b.rank() > 2 || a.rank() == 2 {
        return if tb { matmul_ex(dc, a, true, ta, None) } else { matmul_ex(a, dc, !ta, false, None) };
    }
    // Shared b: fold the batch into the rows, so one GEMM sums over every batch item.
    let r = a.rank();
    let a_rows = if ta { super::layout::transpose(a, r - 2, r - 1)? } else { a.clone() };
    let k = a_rows.shape()[r - 1];
    let n = dc.shape()[r - 1];
    let rows: usize = dc.shape()[..r - 1].iter().product();
    let a2 = a_rows.reshape_view(&[rows, k])?;
    let dc2 = dc.reshape_view(&[rows, n])?;
    if tb {
        matmul_ex(&dc2, &a2, true, false, None)
    } else {
        matmul_ex(&a2, &dc2, true, false, None)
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
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, -1.0, 1.0)
    }

    // matmul is bilinear, so central differences are exact up to rounding: eps 1e-2,
    // atol 2e-3, rtol 1e-2 (f32 loss rounding / eps is about 1e-5 here).
    #[test]
    fn gradcheck_all_transposes_batched_and_shared_b_with_bias() {
        for ta in [false, true] {
            for tb in [false, true] {
                for (batch, b_2d) in [(vec![], true), (vec![2], false), (vec![2], true), (vec![2, 3], true), (vec![1], false)] {
                    let (m, k, n) = (3, 4, 5);
                    let mut sa = batch.clone();
                    sa.extend(if ta { [k, m] } else { [m, k] });
                    let mut sb = if b_2d { vec![] } else { batch.clone() };
                    sb.extend(if tb { [n, k] } else { [k, n] });
                    let a = rnd(&sa, 1 + sa.len() as u64);
                    let b = rnd(&sb, 7 + sb.len() as u64);
                    let bias = rnd(&[n], 11);
                    let what = format!("ta {ta} tb {tb} a {sa:?} b {sb:?}");
                    gradcheck(|t| matmul_ex(&t[0], &t[1], ta, tb, Some(&t[2])), &[a.clone(), b.clone(), bias], 1e-2, 2e-3, 1e-2)
                        .unwrap_or_else(|e| panic!("{what}: {e}"));
                    gradcheck(|t| matmul_ex(&t[0], &t[1], ta, tb, None), &[a, b], 1e-2, 2e-3, 1e-2)
                        .unwrap_or_else(|e| panic!("{what} (no bias): {e}"));
                }
            }
        }
    }

    #[test]
    fn only_inputs_that_need_grad_get_one() {
        let a = rnd(&[2, 3, 4], 1);
        let w = rnd(&[5, 4], 2);
        w.set_requires_grad(true);
        let y = matmul_ex(&a, &w, false, true, None).unwrap();
        let g = crate::autograd::backward(&crate::ops::elementwise::sum_to_shape(&y, &[1]).unwrap()).unwrap();
        assert_eq!(g.get(&w).unwrap().shape(), &[5, 4]);
        assert!(g.get(&a).is_none());
        let plain = crate::autograd::no_grad(|| matmul(&a, &rnd(&[4, 2], 3)).unwrap());
        assert!(plain.node().is_none());
    }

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
