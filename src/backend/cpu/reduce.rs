//! CPU reductions over the middle axis of a tensor viewed as `[outer, n, inner]` (the `reduce`
//! family; semantics on the ops in `ops::reduce`).

use rayon::prelude::*;

/// Elements of contiguous input per rayon task: below this, threads cost more than they save.
const TASK_ELEMS: usize = 1 << 14;
/// Width of the column block a task reduces when `inner > 1` (fits in L1 as accumulators).
const COL_BLOCK: usize = 1024;

/// Sum of a contiguous run: 8 independent f32 lanes (vectorisable) per block of 4096, blocks
/// added in f64 so that long runs do not lose precision to one running f32 total.
pub fn run_sum(r: &[f32]) -> f64 {
    let mut total = 0f64;
    for block in r.chunks(4096) {
        let mut acc = [0f32; 8];
        let chunks = block.chunks_exact(8);
        let rem = chunks.remainder();
        for c in chunks {
            for l in 0..8 {
                acc[l] += c[l];
            }
        }
        let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
        for v in rem {
            s += v;
        }
        total += s as f64;
    }
    total
}

/// Whether `v` beats the running maximum `best`: NaN beats any number, so the first NaN wins;
/// strict `>` keeps the lowest index among equal maxima.
#[inline]
pub fn beats(v: f32, best: f32) -> bool {
    v > best || (v.is_nan() && !best.is_nan())
}

/// Maximum of a non-empty contiguous row and its first index, NaN first (see [`max`]). Two
/// vectorisable passes (lane maxima with a NaN flag, then the first position of the maximum)
/// instead of one branchy scan; rows with NaN take the scalar scan.
#[inline]
fn row_argmax(xs: &[f32]) -> (f32, usize) {
    let mut acc = [f32::NEG_INFINITY; 8];
    let mut nan = false;
    let chunks = xs.chunks_exact(8);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            nan |= c[l].is_nan();
            acc[l] = if c[l] > acc[l] { c[l] } else { acc[l] };
        }
    }
    let mut m = acc.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
    for &v in rem {
        nan |= v.is_nan();
        if v > m {
            m = v;
        }
    }
    if nan {
        let (mut best, mut bi) = (xs[0], 0usize);
        for (k, &v) in xs.iter().enumerate().skip(1) {
            if beats(v, best) {
                best = v;
                bi = k;
            }
        }
        return (best, bi);
    }
    // every element is a number, so m occurs (-inf rows included); return the element itself so
    // that +0 / -0 comes from the index that was picked
    let i = xs.iter().position(|&v| v == m).unwrap_or(0);
    (xs[i], i)
}

/// `sum_k x[o, k, i] / div` for every `(o, i)`: output `[outer, inner]` (`div` is 1 for a sum,
/// `n` for a mean).
pub fn sum(x: &[f32], outer: usize, n: usize, inner: usize, div: f32) -> Vec<f32> {
    let mut out = vec![0f32; outer * inner];
    if out.is_empty() {
        return out;
    }
    if inner == 1 {
        let rows_per_task = (TASK_ELEMS / n.max(1)).max(1);
        out.par_chunks_mut(rows_per_task).enumerate().for_each(|(t, o)| {
            for (r, v) in o.iter_mut().enumerate() {
                let row = t * rows_per_task + r;
                *v = (run_sum(&x[row * n..(row + 1) * n]) / div as f64) as f32;
            }
        });
        return out;
    }
    out.par_chunks_mut(inner).enumerate().for_each(|(o, orow)| {
        let slab = &x[o * n * inner..(o + 1) * n * inner];
        orow.par_chunks_mut(COL_BLOCK).enumerate().for_each(|(c, acc)| {
            let i0 = c * COL_BLOCK;
            for k in 0..n {
                let src = &slab[k * inner + i0..k * inner + i0 + acc.len()];
                for (a, s) in acc.iter_mut().zip(src) {
                    *a += s;
                }
            }
            for a in acc.iter_mut() {
                *a /= div;
            }
        });
    });
    out
}

/// The sum of every element, accumulated per block in parallel and combined in f64.
pub fn sum_all(x: &[f32]) -> f32 {
    x.par_chunks(1 << 16).map(run_sum).sum::<f64>() as f32
}

/// Maximum and its index over the middle axis (`n >= 1`): values and u32 indices `[outer, inner]`.
/// NaN propagates (the first NaN's index is returned); ties go to the lowest index.
pub fn max(x: &[f32], outer: usize, n: usize, inner: usize) -> (Vec<f32>, Vec<u32>) {
    let m = outer * inner;
    let mut vals = vec![0f32; m];
    let mut idx = vec![0u32; m];
    if m == 0 || n == 0 {
        return (vals, idx);
    }
    if inner == 1 {
        let rows_per_task = (TASK_ELEMS / n).max(1);
        vals.par_chunks_mut(rows_per_task).zip(idx.par_chunks_mut(rows_per_task)).enumerate().for_each(
            |(t, (vs, is))| {
                for r in 0..vs.len() {
                    let row = t * rows_per_task + r;
                    let (best, bi) = row_argmax(&x[row * n..(row + 1) * n]);
                    vs[r] = best;
                    is[r] = bi as u32;
                }
            },
        );
        return (vals, idx);
    }
    // Selects instead of a branch, so the comparison over `inner` lanes vectorises, and slabs
    // batched into tasks of about TASK_ELEMS inputs instead of one rayon task each (the point
    // encoders' max over 16 points of 128 channels: 5.3 -> 3.6 ms, BENCHMARKS.md session 18).
    let slabs_per_task = (TASK_ELEMS / (n * inner)).max(1);
    vals.par_chunks_mut(inner).zip(idx.par_chunks_mut(inner)).with_min_len(slabs_per_task).enumerate().for_each(|(o, (vrow, irow))| {
        let slab = &x[o * n * inner..(o + 1) * n * inner];
        vrow.copy_from_slice(&slab[..inner]);
        irow.fill(0);
        for k in 1..n {
            let src = &slab[k * inner..(k + 1) * inner];
            let k = k as u32;
            for ((v, j), &s) in vrow.iter_mut().zip(irow.iter_mut()).zip(src) {
                let b = beats(s, *v);
                *v = if b { s } else { *v };
                *j = if b { k } else { *j };
            }
        }
    });
    (vals, idx)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force f64 reference of a sum over the middle axis.
    fn sum_ref(x: &[f32], outer: usize, n: usize, inner: usize) -> Vec<f64> {
        let mut out = vec![0f64; outer * inner];
        for o in 0..outer {
            for k in 0..n {
                for i in 0..inner {
                    out[o * inner + i] += x[o * n * inner + k * inner + i] as f64;
                }
            }
        }
        out
    }

    fn pseudo(n: usize, seed: u32) -> Vec<f32> {
        crate::testutil::rand_vec(n, seed as u64, -1.0, 1.0)
    }

    #[test]
    fn sum_hand_computed() {
        // [2, 3] = [[1, 2, 3], [4, 5, 6]]
        let x = [1., 2., 3., 4., 5., 6.];
        assert_eq!(sum(&x, 1, 2, 3, 1.0), vec![5., 7., 9.]); // axis 0
        assert_eq!(sum(&x, 2, 3, 1, 1.0), vec![6., 15.]); // axis 1
        assert_eq!(sum(&x, 2, 3, 1, 3.0), vec![2., 5.]); // mean over axis 1
        assert_eq!(sum_all(&x), 21.0);
    }

    #[test]
    fn sum_matches_f64_reference_on_every_view() {
        for &(outer, n, inner) in &[(1, 1, 1), (3, 7, 1), (2, 5000, 1), (4, 3, 5), (1, 9, 2500), (7, 1, 3), (0, 4, 2)] {
            let x = pseudo(outer * n * inner, (outer * 31 + n * 7 + inner) as u32);
            let got = sum(&x, outer, n, inner, 1.0);
            let want = sum_ref(&x, outer, n, inner);
            for (g, w) in got.iter().zip(&want) {
                assert!((*g as f64 - w).abs() <= 1e-5 * (1.0 + n as f64), "{outer}x{n}x{inner}: {g} vs {w}");
            }
        }
        let x = pseudo(300_001, 9);
        let want: f64 = x.iter().map(|&v| v as f64).sum();
        assert!((sum_all(&x) as f64 - want).abs() < 1e-3, "{} vs {want}", sum_all(&x));
    }

    #[test]
    fn max_ties_go_to_lowest_index_and_nan_propagates() {
        // rows: [1, 3, 3, 2], [-inf, -inf, -inf, -inf], [0, nan, 5, nan]
        let x = [1., 3., 3., 2., f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY, 0., f32::NAN, 5., f32::NAN];
        let (v, i) = max(&x, 3, 4, 1);
        assert_eq!(&v[..2], &[3., f32::NEG_INFINITY]);
        assert!(v[2].is_nan());
        assert_eq!(i, vec![1, 0, 1]);
        // the same data as columns: view [1, 4, 3] of the transpose
        let mut t = vec![0f32; 12];
        for r in 0..3 {
            for c in 0..4 {
                t[c * 3 + r] = x[r * 4 + c];
            }
        }
        let (v2, i2) = max(&t, 1, 4, 3);
        assert_eq!(i2, i);
        assert_eq!(&v2[..2], &v[..2]);
        assert!(v2[2].is_nan());
    }

    #[test]
    fn max_backward_scatters_to_the_argmax_only() {
        for &(outer, n, inner) in &[(3, 1, 1), (2, 5, 1), (3, 4, 7), (1, 16, 3000)] {
            let dy = pseudo(outer * inner, 5);
            let argmax: Vec<u32> = (0..outer * inner).map(|j| ((j * 7 + 3) % n) as u32).collect();
            let dx = max_backward(&dy, &argmax, outer, n, inner);
            let mut want = vec![0f32; outer * n * inner];
            for o in 0..outer {
                for i in 0..inner {
                    want[(o * n + argmax[o * inner + i] as usize) * inner + i] = dy[o * inner + i];
                }
            }
            assert_eq!(dx, want, "outer {outer} n {n} inner {inner}");
        }
    }

    #[test]
    fn max_matches_brute_force() {
        for &(outer, n, inner) in &[(5, 1, 1), (4, 33, 1), (3, 17, 6), (1, 200, 1030), (700, 5, 9)] {
            // coarse values so that ties are common
            let x: Vec<f32> = pseudo(outer * n * inner, 3).iter().map(|v| (v * 4.0).round()).collect();
            let (v, i) = max(&x, outer, n, inner);
            for o in 0..outer {
                for c in 0..inner {
                    let col: Vec<f32> = (0..n).map(|k| x[o * n * inner + k * inner + c]).collect();
                    let best = col.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    let first = col.iter().position(|&e| e == best).unwrap();
                    assert_eq!(v[o * inner + c], best);
                    assert_eq!(i[o * inner + c], first as u32);
                }
            }
        }
    }
}

/// Backward of [`max`]: `dx [outer, n, inner]` is zero except `dx[o, argmax[o, i], i] = dy[o, i]`
/// (twin of `max_backward` in `shaders/reduce_backward.wgsl`).
pub fn max_backward(dy: &[f32], argmax: &[u32], outer: usize, n: usize, inner: usize) -> Vec<f32> {
    assert!(dy.len() == outer * inner && argmax.len() == outer * inner, "max_backward: dy and argmax need outer * inner elements");
    // Each output element is written once, in order (no zeroing pass, no scattered stores over
    // the whole buffer): row k of slice o takes dy where the argmax is k, else 0.
    let mut dx = super::alloc::uninit_output(outer * n * inner);
    if inner > 0 && n > 0 {
        let rows_per_task = (TASK_ELEMS / inner).max(1);
        dx.par_chunks_mut(inner).with_min_len(rows_per_task).enumerate().for_each(|(row, out)| {
            let (o, k) = (row / n, (row % n) as u32);
            let (d, a) = (&dy[o * inner..(o + 1) * inner], &argmax[o * inner..(o + 1) * inner]);
            for ((y, &g), &j) in out.iter_mut().zip(d).zip(a) {
                y.write(if j == k { g } else { 0.0 });
            }
        });
    }
    // SAFETY: the rows of length `inner` cover all outer * n * inner elements, each written once.
    unsafe { super::alloc::assume_init(dx) }
}
