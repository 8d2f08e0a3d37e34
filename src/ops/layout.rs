//! Shape and data-movement ops: `reshape` (no copy), `permute` / `transpose`, `slice`, `concat`,
//! `gather` (index_select), `gather_rows` (batched gather by FPS indices) and `broadcast_to`.
//!
//! Every op works on f32 and u32 tensors alike (the GPU kernels move 32-bit words) and returns a
//! contiguous tensor; all tensors are contiguous, so there is no `to_contiguous`.

use super::same_device;
use crate::backend::{cpu, gpu};
use crate::tensor::{strides, CpuStorage, Storage};
use crate::{DType, Error, Result, Tensor};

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

/// The same data under `shape` (same element count), without a copy.
pub fn reshape(x: &Tensor, shape: &[usize]) -> Result<Tensor> {
    x.reshape_view(shape)
}

/// Reorders the axes: output axis `i` is input axis `dims[i]` (rank <= 6), materialised contiguous.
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
    strided(x, &out_shape, &out_st, 0)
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

/// Elements `start..end` of `axis`, as a contiguous copy.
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
    strided_as(x, &[outer, end - start, inner], &[n * inner, inner, 1], start * inner, &out_shape)
}

/// Joins tensors along `axis`; every other dim, the dtype and the device must agree.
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
    Ok(Tensor::from_storage(storage, &out_shape, first.dtype()))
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
    Ok(Tensor::from_storage(storage, &out_shape, x.dtype()))
}

/// Batched gather: `x` `[B, N, C]`, U32 `idx` `[B, M]` -> `[B, M, C]` with
/// `out[b, m] = x[b, idx[b, m]]` (the FPS / KNN path). Out-of-range indices as in [`gather`].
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
    Ok(Tensor::from_storage(storage, &[b, m, c], x.dtype()))
}

/// Materialises `x` broadcast to `shape` (NumPy rules: dims aligned from the right, each input
/// dim equal to the target's or 1; new leading dims allowed).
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
    strided(x, shape, &st, 0)
}
