//! Shape and data-movement ops: `reshape` (no copy), `permute` / `transpose`, `slice`, `concat`,
//! `gather` (index_select), `gather_rows` (batched gather by FPS indices) and `broadcast_to`.
//!
//! Every op works on f32 and u32 tensors alike (the GPU kernels move 32-bit words) and returns a
//! contiguous tensor; all tensors are contiguous, so there is no `to_contiguous`.

use super::same_device;
use crate::autograd::record;
use crate::backend::{cpu, gpu};
use crate::tensor::{strides, CpuStorage, Storage};
use crate::{DType, Device, Error, Result, Tensor};

/// Drops size-1 dims and merges neighbours that are adjacent in memory, so the kernels see the
/// fewest dims and the longest contiguous runs (`[256,267,4,32] -> [256,4,267,32]` stays 4-D,
/// a slice of the last axis of a 3-D tensor becomes 2-D).
fn coalesce(shape: &[usize], st: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let (mut sh, mut ss): (Vec<usize>, Vec<usize>) = (Vec::new(), Vec::new());
    for (&n, &s) in shape.iter().zip(st) {
        if n == 1 {
            continue;
        }
        if let (Some(ln), Some(ls)) = (sh.last_mut(), ss.last_mut()) {
            if *ls == s * n {
                *ln *= n;
                *ls = s;
                continue;
            }
        }
        sh.push(n);
        ss.push(s);
    }
    (sh, ss)
}

/// Runs the strided-copy kernel of either backend: output `out_shape`, element `i` read from
/// `base + sum_d i_d * st_d` of `x`'s data.
fn strided(x: &Tensor, out_shape: &[usize], st: &[usize], base: usize) -> Result<Tensor> {
    strided_as(x, out_shape, st, base, out_shape)
}

/// [`strided`] over the iteration shape `it_shape`, with the result given `out_shape` (same count).
fn strided_as(x: &Tensor, it_shape: &[usize], st: &[usize], base: usize, out_shape: &[usize]) -> Result<Tensor> {
    let (sh, ss) = coalesce(it_shape, st);
    let storage = match x.storage() {
        Storage::Cpu(CpuStorage::F32(v)) => Storage::Cpu(CpuStorage::F32(cpu::layout::strided_copy(v, &sh, &ss, base))),
        Storage::Cpu(CpuStorage::U32(v)) => Storage::Cpu(CpuStorage::U32(cpu::layout::strided_copy(v, &sh, &ss, base))),
        Storage::Gpu(g) => Storage::Gpu(gpu::layout::strided_copy(g, &sh, &ss, base)?),
    };
    Ok(Tensor::from_storage(storage, out_shape, x.dtype()))
}

/// The same data under `shape` (same element count), without a copy. Backward: the gradient
/// viewed back in `x`'s shape.
pub fn reshape(x: &Tensor, shape: &[usize]) -> Result<Tensor> {
    let y = x.reshape_view(shape)?;
    let src = x.shape().to_vec();
    Ok(record(y, "reshape", &[x], move |dy| Ok(vec![Some(dy.reshape_view(&src)?)])))
}

/// Reorders the axes: output axis `i` is input axis `dims[i]` (rank <= 6), materialised contiguous.
/// Backward: the inverse permutation of the gradient.
pub fn permute(x: &Tensor, dims: &[usize]) -> Result<Tensor> {
    let r = x.rank();
    let mut seen = [false; 6];
    let valid = dims.len() == r && r <= 6 && dims.iter().all(|&d| d < r && !std::mem::replace(&mut seen[d], true));
    if !valid {
        return Err(Error::invalid(
            "permute",
            format!("dims {dims:?} is not a permutation of 0..{r} for shape {:?} (rank <= 6)", x.shape()),
        ));
    }
    let st = strides(x.shape());
    let out_shape: Vec<usize> = dims.iter().map(|&d| x.shape()[d]).collect();
    let out_st: Vec<usize> = dims.iter().map(|&d| st[d]).collect();
    let y = strided(x, &out_shape, &out_st, 0)?;
    let mut inv = vec![0usize; r];
    for (i, &d) in dims.iter().enumerate() {
        inv[d] = i;
    }
    Ok(record(y, "permute", &[x], move |dy| Ok(vec![Some(permute(dy, &inv)?)])))
}

/// Swaps axes `a` and `b` (a [`permute`]).
pub fn transpose(x: &Tensor, a: usize, b: usize) -> Result<Tensor> {
    let r = x.rank();
    if a >= r || b >= r {
        return Err(Error::invalid("transpose", format!("axes ({a}, {b}) out of range for shape {:?}", x.shape())));
    }
    let mut dims: Vec<usize> = (0..r).collect();
    dims.swap(a, b);
    permute(x, &dims)
}

/// Elements `start..end` of `axis`, as a contiguous copy. Backward: the gradient placed at
/// `start..end` of zeros of `x`'s shape (one `slice_backward` kernel).
pub fn slice(x: &Tensor, axis: usize, start: usize, end: usize) -> Result<Tensor> {
    let (outer, n, inner) = super::reduce::split_axis("slice", x.shape(), axis)?;
    if start > end || end > n {
        return Err(Error::invalid(
            "slice",
            format!("range {start}..{end} out of bounds for axis {axis} of size {n} (shape {:?})", x.shape()),
        ));
    }
    let mut out_shape = x.shape().to_vec();
    out_shape[axis] = end - start;
    let y = strided_as(x, &[outer, end - start, inner], &[n * inner, inner, 1], start * inner, &out_shape)?;
    let src = x.shape().to_vec();
    Ok(record(y, "slice", &[x], move |dy| Ok(vec![Some(slice_backward(dy, &src, outer, n, inner, start, end - start)?)])))
}

/// `dy` `[outer, len, inner]` placed at rows `start..start + len` of zeros `[outer, n, inner]`,
/// shaped `shape`, on `dy`'s device.
fn slice_backward(dy: &Tensor, shape: &[usize], outer: usize, n: usize, inner: usize, start: usize, len: usize) -> Result<Tensor> {
    let storage = match dy.device() {
        Device::Cpu => Storage::Cpu(CpuStorage::F32(cpu::layout::slice_backward(dy.cpu_f32()?, outer, n, inner, start, len))),
        Device::Gpu => Storage::Gpu(gpu::layout::slice_backward(dy.gpu_storage()?, outer, n, inner, start, len)?),
    };
    Ok(Tensor::from_storage(storage, shape, DType::F32))
}

/// Scatter-add backward of [`gather`] / [`gather_rows`] (see `cpu::layout::gather_backward`),
/// shaped `shape`, on `dy`'s device.
#[allow(clippy::too_many_arguments)]
fn gather_backward(dy: &Tensor, idx: &Tensor, shape: &[usize], outer: usize, n: usize, inner: usize, m: usize, batched: bool) -> Result<Tensor> {
    let storage = match dy.device() {
        Device::Cpu => {
            Storage::Cpu(CpuStorage::F32(cpu::layout::gather_backward(dy.cpu_f32()?, outer, n, inner, idx.cpu_u32()?, m, batched)))
        }
        Device::Gpu => Storage::Gpu(gpu::layout::gather_backward(dy.gpu_storage()?, outer, n, inner, idx.gpu_storage()?, m, batched)?),
    };
    Ok(Tensor::from_storage(storage, shape, DType::F32))
}

/// Joins tensors along `axis`; every other dim, the dtype and the device must agree. Backward:
/// each input gets its slice of the gradient.
pub fn concat(xs: &[&Tensor], axis: usize) -> Result<Tensor> {
    let first = *xs.first().ok_or_else(|| Error::invalid("concat", "no tensors given"))?;
    let (outer, _, inner) = super::reduce::split_axis("concat", first.shape(), axis)?;
    same_device("concat", xs)?;
    for (i, t) in xs.iter().enumerate() {
        let fits = t.rank() == first.rank()
            && t.shape().iter().zip(first.shape()).enumerate().all(|(d, (a, b))| d == axis || a == b);
        if !fits {
            return Err(Error::shape(
                "concat",
                format!("input {i} has shape {:?}, input 0 has {:?}: all dims but axis {axis} must match", t.shape(), first.shape()),
            ));
        }
        if t.dtype() != first.dtype() {
            return Err(Error::DType { op: "concat", expected: first.dtype(), found: t.dtype() });
        }
    }
    let mut out_shape = first.shape().to_vec();
    out_shape[axis] = xs.iter().map(|t| t.shape()[axis]).sum();
    let storage = match first.storage() {
        Storage::Cpu(CpuStorage::F32(_)) => {
            let parts = xs.iter().map(|t| Ok((t.cpu_f32()?, t.shape()[axis]))).collect::<Result<Vec<_>>>()?;
            Storage::Cpu(CpuStorage::F32(cpu::layout::concat(&parts, outer, inner)))
        }
        Storage::Cpu(CpuStorage::U32(_)) => {
            let parts = xs.iter().map(|t| Ok((t.cpu_u32()?, t.shape()[axis]))).collect::<Result<Vec<_>>>()?;
            Storage::Cpu(CpuStorage::U32(cpu::layout::concat(&parts, outer, inner)))
        }
        Storage::Gpu(_) => {
            let parts = xs.iter().map(|t| Ok((t.gpu_storage()?, t.shape()[axis]))).collect::<Result<Vec<_>>>()?;
            Storage::Gpu(gpu::layout::concat(&parts, outer, inner)?)
        }
    };
    let out = Tensor::from_storage(storage, &out_shape, first.dtype());
    let parts: Vec<(bool, usize)> = xs.iter().map(|t| (t.requires_grad(), t.shape()[axis])).collect();
    Ok(record(out, "concat", xs, move |dy| {
        let mut at = 0;
        let mut grads = Vec::with_capacity(parts.len());
        for &(needs, len) in &parts {
            grads.push(if needs { Some(slice(dy, axis, at, at + len)?) } else { None });
            at += len;
        }
        Ok(grads)
    }))
}

/// Checks CPU indices against `n`; GPU indices cannot be read without a read-back, so they are
/// clamped by the kernel instead.
fn check_indices(op: &'static str, x: &Tensor, axis: usize, idx: &Tensor, n: usize) -> Result<()> {
    if let Ok(v) = idx.cpu_u32() {
        if let Some((pos, bad)) = cpu::layout::first_out_of_range(v, n) {
            return Err(Error::invalid(
                op,
                format!("index {bad} at position {pos} is out of range for axis {axis} of size {n} (shape {:?})", x.shape()),
            ));
        }
    } else if n == 0 && idx.numel() > 0 {
        return Err(Error::invalid(op, format!("indices into an empty axis {axis} of shape {:?}", x.shape())));
    }
    Ok(())
}

/// `index_select`: `out[.., j, ..] = x[.., indices[j], ..]` along `axis`, for U32 `indices` of
/// any length (repeats allowed). An index `>= x.shape()[axis]` is an error naming it on the CPU;
/// on the GPU it is clamped to the last row (as XLA's gather does), because a kernel cannot
/// report an error and ops never read back. Validate GPU indices beforehand if they may be bad.
///
/// Backward (x only; indices get none): scatter-add, computed as a deterministic gather over the
/// indices (each source row sums, in index order, the gradient rows that read it; no atomics).
pub fn gather(x: &Tensor, axis: usize, indices: &Tensor) -> Result<Tensor> {
    indices.expect_dtype("gather", DType::U32)?;
    if indices.rank() != 1 {
        return Err(Error::shape("gather", format!("indices: expected 1-D, found shape {:?} (input {:?})", indices.shape(), x.shape())));
    }
    same_device("gather", &[x, indices])?;
    let (outer, n, inner) = super::reduce::split_axis("gather", x.shape(), axis)?;
    check_indices("gather", x, axis, indices, n)?;
    let m = indices.numel();
    let mut out_shape = x.shape().to_vec();
    out_shape[axis] = m;
    let storage = match x.storage() {
        Storage::Cpu(CpuStorage::F32(v)) => Storage::Cpu(CpuStorage::F32(cpu::layout::gather(v, outer, n, inner, indices.cpu_u32()?))),
        Storage::Cpu(CpuStorage::U32(v)) => Storage::Cpu(CpuStorage::U32(cpu::layout::gather(v, outer, n, inner, indices.cpu_u32()?))),
        Storage::Gpu(g) => Storage::Gpu(gpu::layout::gather(g, outer, n, inner, indices.gpu_storage()?, m, false)?),
    };
    let out = Tensor::from_storage(storage, &out_shape, x.dtype());
    let (idx, src) = (indices.clone(), x.shape().to_vec());
    Ok(record(out, "gather", &[x, indices], move |dy| {
        Ok(vec![Some(gather_backward(dy, &idx, &src, outer, n, inner, m, false)?), None])
    }))
}

/// Batched gather: `x` `[B, N, C]`, U32 `idx` `[B, M]` -> `[B, M, C]` with
/// `out[b, m] = x[b, idx[b, m]]` (the FPS / KNN path). Out-of-range indices as in [`gather`].
/// Backward as [`gather`]'s, per batch item.
pub fn gather_rows(x: &Tensor, idx: &Tensor) -> Result<Tensor> {
    idx.expect_dtype("gather_rows", DType::U32)?;
    if x.rank() != 3 || idx.rank() != 2 || idx.shape()[0] != x.shape()[0] {
        return Err(Error::shape(
            "gather_rows",
            format!("expected x [B, N, C] and idx [B, M], found x {:?} and idx {:?}", x.shape(), idx.shape()),
        ));
    }
    same_device("gather_rows", &[x, idx])?;
    let (b, n, c) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let m = idx.shape()[1];
    check_indices("gather_rows", x, 1, idx, n)?;
    let storage = match x.storage() {
        Storage::Cpu(CpuStorage::F32(v)) => Storage::Cpu(CpuStorage::F32(cpu::layout::gather_rows(v, n, c, idx.cpu_u32()?, m))),
        Storage::Cpu(CpuStorage::U32(v)) => Storage::Cpu(CpuStorage::U32(cpu::layout::gather_rows(v, n, c, idx.cpu_u32()?, m))),
        Storage::Gpu(g) => Storage::Gpu(gpu::layout::gather(g, b, n, c, idx.gpu_storage()?, m, true)?),
    };
    let out = Tensor::from_storage(storage, &[b, m, c], x.dtype());
    let (ic, src) = (idx.clone(), x.shape().to_vec());
    Ok(record(out, "gather_rows", &[x, idx], move |dy| {
        Ok(vec![Some(gather_backward(dy, &ic, &src, b, n, c, m, true)?), None])
    }))
}

/// Materialises `x` broadcast to `shape` (NumPy rules: dims aligned from the right, each input
/// dim equal to the target's or 1; new leading dims allowed). Backward: the gradient summed over
/// the broadcast axes (`sum_to_shape`).
pub fn broadcast_to(x: &Tensor, shape: &[usize]) -> Result<Tensor> {
    let xs = x.shape();
    let bad = || Error::shape("broadcast_to", format!("cannot broadcast shape {xs:?} to {shape:?}"));
    if xs.len() > shape.len() {
        return Err(bad());
    }
    let lead = shape.len() - xs.len();
    let src_st = strides(xs);
    let mut st = vec![0usize; shape.len()];
    for (d, &n) in xs.iter().enumerate() {
        let t = shape[lead + d];
        if n == t {
            st[lead + d] = src_st[d];
        } else if n != 1 {
            return Err(bad());
        }
    }
    let y = strided(x, shape, &st, 0)?;
    let src = xs.to_vec();
    Ok(record(y, "broadcast_to", &[x], move |dy| Ok(vec![Some(super::elementwise::sum_to_shape(dy, &src)?)])))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::gradcheck;

    fn rnd(shape: &[usize], seed: u64) -> Tensor {
        crate::testutil::rand_tensor(shape, seed, -1.0, 1.0)
    }

    // Every layout op is linear in x, so central differences are exact up to f32 rounding of the
    // loss: eps 1e-2, atol 1e-3, rtol 1e-2.
    const EPS: f32 = 1e-2;
    const ATOL: f32 = 1e-3;
    const RTOL: f32 = 1e-2;

    #[test]
    fn gradcheck_reshape_permute_transpose() {
        let x = rnd(&[2, 3, 4], 1);
        gradcheck(|t| reshape(&t[0], &[4, 6]), &[x.clone()], EPS, ATOL, RTOL).unwrap();
        for dims in [[0, 1, 2], [2, 0, 1], [1, 2, 0], [2, 1, 0]] {
            gradcheck(|t| permute(&t[0], &dims), &[x.clone()], EPS, ATOL, RTOL).unwrap();
        }
        gradcheck(|t| transpose(&t[0], 0, 2), &[x.clone()], EPS, ATOL, RTOL).unwrap();
        // A permuted tensor reshaped: the two records chain.
        gradcheck(|t| reshape(&permute(&t[0], &[1, 0, 2])?, &[3, 8]), &[x], EPS, ATOL, RTOL).unwrap();
    }

    #[test]
    fn gradcheck_slice_and_concat_on_each_axis() {
        let x = rnd(&[3, 4, 5], 2);
        for axis in 0..3 {
            let n = x.shape()[axis];
            gradcheck(|t| slice(&t[0], axis, 1, n - 1), &[x.clone()], EPS, ATOL, RTOL).unwrap();
            let mut s2 = x.shape().to_vec();
            s2[axis] = 2;
            let y = rnd(&s2, 3 + axis as u64);
            let z = rnd(&s2, 9 + axis as u64);
            gradcheck(|t| concat(&[&t[0], &t[1], &t[2]], axis), &[x.clone(), y, z], EPS, ATOL, RTOL).unwrap();
        }
        // The same tensor twice: its gradient is the sum of both slices.
        gradcheck(|t| concat(&[&t[0], &t[0]], 1), &[x], EPS, ATOL, RTOL).unwrap();
    }

    #[test]
    fn gradcheck_gather_with_repeats_and_gather_rows() {
        let x = rnd(&[3, 5, 2], 4);
        let idx = Tensor::from_u32(vec![4, 0, 4, 2, 4], &[5], Device::Cpu).unwrap();
        for axis in 0..3 {
            let n = x.shape()[axis] as u32;
            let i = Tensor::from_u32(idx.to_vec_u32().unwrap().iter().map(|v| v % n).collect(), &[5], Device::Cpu).unwrap();
            gradcheck(|t| gather(&t[0], axis, &t[1]), &[x.clone(), i], EPS, ATOL, RTOL).unwrap();
        }
        let rows = Tensor::from_u32(vec![1, 1, 4, 0, 3, 3, 3, 2, 0], &[3, 3], Device::Cpu).unwrap();
        gradcheck(|t| gather_rows(&t[0], &t[1]), &[x, rows], EPS, ATOL, RTOL).unwrap();
    }

    #[test]
    fn gradcheck_broadcast_to() {
        let x = rnd(&[3, 1, 4], 5);
        gradcheck(|t| broadcast_to(&t[0], &[2, 3, 5, 4]), &[x], EPS, ATOL, RTOL).unwrap();
        let v = rnd(&[4], 6);
        gradcheck(|t| broadcast_to(&t[0], &[3, 4]), &[v], EPS, ATOL, RTOL).unwrap();
    }
}
