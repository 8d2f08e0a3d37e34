//! CPU data movement (the `layout` family): strided copies (permute, slice, broadcast), concat,
//! and gathers. Generic over the element so f32 data and u32 indices share one path.

use super::alloc::zeroed;
use rayon::prelude::*;

/// Elements per rayon task.
const TASK_ELEMS: usize = 1 << 15;

/// A contiguous array of `shape` where element `q` (multi-index `i`) is
/// `src[base + sum_d i_d * strides_d]`. The caller coalesces dims first, so the innermost dim is
/// usually long; when its stride is 1 whole runs are copied with `copy_from_slice`.
pub fn strided_copy<T: Copy + Send + Sync + Default>(src: &[T], shape: &[usize], strides: &[usize], base: usize) -> Vec<T> {
    let numel: usize = shape.iter().product();
    let mut out = zeroed::<T>(numel);
    if numel == 0 {
        return out;
    }
    if shape.is_empty() {
        out[0] = src[base];
        return out;
    }
    let r = shape.len();
    let run = shape[r - 1];
    let run_stride = strides[r - 1];
    let rows_per_task = (TASK_ELEMS / run).max(1);
    out.par_chunks_mut(rows_per_task * run).enumerate().for_each(|(t, chunk)| {
        let first_row = t * rows_per_task;
        for (k, dst) in chunk.chunks_exact_mut(run).enumerate() {
            // offset of this row: decode its index over the outer dims
            let mut rem = first_row + k;
            let mut off = base;
            for d in (0..r - 1).rev() {
                off += (rem % shape[d]) * strides[d];
                rem /= shape[d];
            }
            if run_stride == 1 {
                dst.copy_from_slice(&src[off..off + run]);
            } else {
                for (j, v) in dst.iter_mut().enumerate() {
                    *v = src[off + j * run_stride];
                }
            }
        }
    });
    out
}

/// Concatenation of `[outer, n_i, inner]` blocks along the middle axis: `parts[i]` is `(data, n_i)`.
pub fn concat<T: Copy + Send + Sync + Default>(parts: &[(&[T], usize)], outer: usize, inner: usize) -> Vec<T> {
    let total_n: usize = parts.iter().map(|p| p.1).sum();
    let row = total_n * inner;
    let mut out = zeroed::<T>(outer * row);
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(row).enumerate().for_each(|(o, dst)| {
        let mut at = 0;
        for &(src, n) in parts {
            let len = n * inner;
            dst[at..at + len].copy_from_slice(&src[o * len..(o + 1) * len]);
            at += len;
        }
    });
    out
}

/// The first index not below `n`, as (position, value), if any.
pub fn first_out_of_range(idx: &[u32], n: usize) -> Option<(usize, u32)> {
    idx.iter().enumerate().find(|(_, &v)| v as usize >= n).map(|(p, &v)| (p, v))
}

/// `out[o, j, :] = src[o, idx[j], :]` for `src` `[outer, n, inner]` (indices already checked < n).
pub fn gather<T: Copy + Send + Sync + Default>(src: &[T], outer: usize, n: usize, inner: usize, idx: &[u32]) -> Vec<T> {
    let m = idx.len();
    let mut out = zeroed::<T>(outer * m * inner);
    if out.is_empty() {
        return out;
    }
    let rows_per_task = (TASK_ELEMS / inner).max(1);
    out.par_chunks_mut(rows_per_task * inner).enumerate().for_each(|(t, chunk)| {
        for (k, dst) in chunk.chunks_exact_mut(inner).enumerate() {
            let row = t * rows_per_task + k;
            let (o, j) = (row / m, row % m);
            let s = (o * n + idx[j] as usize) * inner;
            dst.copy_from_slice(&src[s..s + inner]);
        }
    });
    out
}

/// `out[b, j, :] = src[b, idx[b, j], :]` for `src` `[batch, n, c]`, `idx` `[batch, m]` (checked < n).
pub fn gather_rows<T: Copy + Send + Sync + Default>(src: &[T], n: usize, c: usize, idx: &[u32], m: usize) -> Vec<T> {
    let mut out = zeroed::<T>(idx.len() * c);
    if out.is_empty() {
        return out;
    }
    let rows_per_task = (TASK_ELEMS / c).max(1);
    out.par_chunks_mut(rows_per_task * c).enumerate().for_each(|(t, chunk)| {
        for (k, dst) in chunk.chunks_exact_mut(c).enumerate() {
            let row = t * rows_per_task + k;
            let s = ((row / m) * n + idx[row] as usize) * c;
            dst.copy_from_slice(&src[s..s + c]);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_copy_transposes_and_broadcasts() {
        // [[0, 1, 2], [3, 4, 5]] transposed: shape [3, 2], strides [1, 3]
        let x: Vec<u32> = (0..6).collect();
        assert_eq!(strided_copy(&x, &[3, 2], &[1, 3], 0), vec![0, 3, 1, 4, 2, 5]);
        // row [7, 8] broadcast to [3, 2]: stride 0 on the new axis
        assert_eq!(strided_copy(&[7.0f32, 8.0], &[3, 2], &[0, 1], 0), vec![7., 8., 7., 8., 7., 8.]);
        // slice columns 1..3 of the 2x3: shape [2, 2], strides [3, 1], base 1
        assert_eq!(strided_copy(&x, &[2, 2], &[3, 1], 1), vec![1, 2, 4, 5]);
        // scalar shape
        assert_eq!(strided_copy(&x, &[], &[], 4), vec![4]);
    }

    #[test]
    fn strided_copy_matches_naive_permute_rank4() {
        let shape = [3usize, 4, 5, 6];
        let x: Vec<u32> = (0..360).collect();
        // permutation [2, 0, 3, 1]
        let perm = [2usize, 0, 3, 1];
        let st = [120usize, 30, 6, 1];
        let oshape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
        let ost: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
        let got = strided_copy(&x, &oshape, &ost, 0);
        let mut q = 0;
        for a in 0..oshape[0] {
            for b in 0..oshape[1] {
                for c in 0..oshape[2] {
                    for d in 0..oshape[3] {
                        let mut i = [0usize; 4];
                        i[perm[0]] = a;
                        i[perm[1]] = b;
                        i[perm[2]] = c;
                        i[perm[3]] = d;
                        assert_eq!(got[q], (i[0] * 120 + i[1] * 30 + i[2] * 6 + i[3]) as u32);
                        q += 1;
                    }
                }
            }
        }
    }

    #[test]
    fn concat_and_gathers_hand_computed() {
        // [2, 1, 2] ++ [2, 2, 2] along axis 1
        let a = [1, 2, 3, 4];
        let b = [10, 11, 12, 13, 14, 15, 16, 17];
        assert_eq!(concat(&[(&a[..], 1), (&b[..], 2)], 2, 2), vec![1, 2, 10, 11, 12, 13, 3, 4, 14, 15, 16, 17]);
        // gather rows [2, 0, 2] of a [1, 3, 2]
        let x = [0.0f32, 1., 2., 3., 4., 5.];
        assert_eq!(gather(&x, 1, 3, 2, &[2, 0, 2]), vec![4., 5., 0., 1., 4., 5.]);
        // batched: batch 0 takes row 1, batch 1 takes rows 0 and 0
        let y: Vec<u32> = (0..8).collect(); // [2, 2, 2]
        assert_eq!(gather_rows(&y, 2, 2, &[1, 1, 0, 0], 2), vec![2, 3, 2, 3, 4, 5, 4, 5]);
        assert_eq!(first_out_of_range(&[0, 3, 9, 1], 3), Some((1, 3)));
        assert_eq!(first_out_of_range(&[0, 2], 3), None);
    }
}

/// Backward of a slice of rows `start..start + len` of the middle axis: `dy`
/// `[outer, len, inner]` placed into zeros `[outer, n, inner]` (twin of `slice_backward` in
/// `shaders/layout_backward.wgsl`).
pub fn slice_backward(dy: &[f32], outer: usize, n: usize, inner: usize, start: usize, len: usize) -> Vec<f32> {
    let mut dx = vec![0f32; outer * n * inner];
    if dx.is_empty() || len == 0 {
        return dx;
    }
    for (o, dst) in dx.chunks_exact_mut(n * inner).enumerate() {
        dst[start * inner..(start + len) * inner].copy_from_slice(&dy[o * len * inner..(o + 1) * len * inner]);
    }
    dx
}

/// Backward of [`gather`] / [`gather_rows`] (scatter-add): `dx [outer, n, inner]`,
/// `dx[o, r, :] = sum_j dy[o, j, :]` over the `j` in `0..m`, ascending, whose index
/// (`idx[j]`, or `idx[o * m + j]` when `batched`; clamped to `n - 1` as the GPU gather does)
/// is `r`. The ascending order matches the GPU twin (`gather_backward`), so both add in the same
/// order. Parallel over `o` when batched or over column blocks otherwise, so each task owns its
/// outputs and the result does not depend on the thread count.
pub fn gather_backward(dy: &[f32], outer: usize, n: usize, inner: usize, idx: &[u32], m: usize, batched: bool) -> Vec<f32> {
    let mut dx = vec![0f32; outer * n * inner];
    if dx.is_empty() || m == 0 {
        return dx;
    }
    dx.par_chunks_mut(n * inner).enumerate().for_each(|(o, dst)| {
        let ks = if batched { &idx[o * m..(o + 1) * m] } else { &idx[..m] };
        for (j, &s) in ks.iter().enumerate() {
            let r = (s as usize).min(n - 1);
            let src = &dy[(o * m + j) * inner..(o * m + j + 1) * inner];
            for (d, &g) in dst[r * inner..(r + 1) * inner].iter_mut().zip(src) {
                *d += g;
            }
        }
    });
    dx
}

#[cfg(test)]
mod backward_tests {
    use super::*;

    #[test]
    fn gather_backward_sums_repeats_and_slice_backward_pads() {
        // x [1, 3, 2]; idx [2, 0, 2]: row 2 collects dy rows 0 and 2, row 1 gets nothing.
        let dy = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert_eq!(gather_backward(&dy, 1, 3, 2, &[2, 0, 2], 3, false), vec![3.0, 4.0, 0.0, 0.0, 6.0, 8.0]);
        // batched: [2, 2, 1], idx [[1, 1], [0, 1]].
        assert_eq!(gather_backward(&[1.0, 2.0, 3.0, 4.0], 2, 2, 1, &[1, 1, 0, 1], 2, true), vec![0.0, 3.0, 3.0, 4.0]);
        assert_eq!(slice_backward(&[1.0, 2.0], 2, 3, 1, 1, 1), vec![0.0, 1.0, 0.0, 0.0, 2.0, 0.0]);
    }
}
