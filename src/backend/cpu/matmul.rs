//! Batched GEMM on the CPU over [`super::sgemm::sgemm`] (strided, so transposes cost nothing).
//! GPU twin: `shaders/matmul.wgsl` (same layouts, same fused bias).

use crate::backend::desc::Gemm;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The GEMM only threads a product when `m*k + k*n` reaches 2^15 (and it has 2M multiply-adds);
/// below that it runs on one thread and a batch is better spread over rayon's threads.
const MM_THREAD_FACTOR: usize = 1 << 15;

/// C = alpha * A B + beta * C for one strided product, C row-major with row stride `rsc`.
/// Bounds are checked here so the unsafe call below cannot read or write out of the slices.
#[allow(clippy::too_many_arguments)]
pub fn sgemm_strided(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    rsa: usize,
    csa: usize,
    b: &[f32],
    rsb: usize,
    csb: usize,
    beta: f32,
    c: &mut [f32],
    rsc: usize,
) {
    // SAFETY: c is borrowed mutably, so nothing aliases it, and it is initialised.
    unsafe { sgemm_strided_ptr(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c.as_mut_ptr(), c.len(), rsc, None) }
}

/// [`sgemm_strided`] into the `c_len` floats at `c`, which may be uninitialised when `beta` is 0
/// (as in BLAS, C is then overwritten, never read).
///
/// # Safety
/// `c` must be valid for reads and writes of `c_len` floats (reads only when `beta != 0`) and
/// not alias `a` or `b`.
#[allow(clippy::too_many_arguments)]
unsafe fn sgemm_strided_ptr(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    rsa: usize,
    csa: usize,
    b: &[f32],
    rsb: usize,
    csb: usize,
    beta: f32,
    c: *mut f32,
    c_len: usize,
    rsc: usize,
    bias: Option<&[f32]>,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(c_len > (m - 1) * rsc + (n - 1), "sgemm_strided: C too small");
    if let Some(bias) = bias {
        assert!(bias.len() >= n, "sgemm_strided: bias too short");
    }
    if k == 0 {
        for i in 0..m {
            for j in 0..n {
                // SAFETY: in bounds (asserted above); beta == 0 means C may be uninitialised,
                // so it is overwritten, not scaled.
                unsafe {
                    let p = c.add(i * rsc + j);
                    let v = if beta == 0.0 { 0.0 } else { *p * beta };
                    *p = v + bias.map_or(0.0, |b| b[j]);
                }
            }
        }
        return;
    }
    assert!(a.len() > (m - 1) * rsa + (k - 1) * csa, "sgemm_strided: A too small");
    assert!(b.len() > (k - 1) * rsb + (n - 1) * csb, "sgemm_strided: B too small");
    // SAFETY: every index the GEMM touches is within the slices (asserted above); the caller
    // guarantees C's validity and that nothing aliases it.
    unsafe {
        crate::backend::cpu::sgemm::sgemm_bias(
            m,
            k,
            n,
            alpha,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta,
            c,
            rsc as isize,
            1,
            bias.map_or(std::ptr::null(), |b| b.as_ptr()),
        );
    }
}

/// One batch item: `c [M, N] = A B (+ bias rows)`, the bias added in the GEMM's store (the same
/// bits as accumulating onto bias rows, without writing and re-reading them). Every element of
/// `c` is written.
fn gemm_one(g: &Gemm, a: &[f32], b: &[f32], bias: Option<&[f32]>, c: &mut [MaybeUninit<f32>]) {
    let (rsa, csa) = g.a_strides();
    let (rsb, csb) = g.b_strides();
    // SAFETY: c is borrowed mutably (no aliasing) and holds m x n floats, which the GEMM (beta 0)
    // only writes.
    unsafe { sgemm_strided_ptr(g.m, g.k, g.n, 1.0, a, rsa, csa, b, rsb, csb, 0.0, c.as_mut_ptr() as *mut f32, c.len(), g.n, bias) }
}

/// Batched C = op(A) op(B) (+ bias). `a` holds `batch` matrices of M*K, `b` holds `batch` (or one,
/// when `!b_batched`) of K*N, `out` receives `batch` row-major [M, N] matrices: every element is
/// written, so `out` may be uninitialised (`alloc::uninit_output`).
pub fn gemm(g: &Gemm, a: &[f32], b: &[f32], bias: Option<&[f32]>, out: &mut [MaybeUninit<f32>]) {
    let g = g.folded();
    let (mk, kn, mn) = (g.m * g.k, g.k * g.n, g.m * g.n);
    assert_eq!(a.len(), g.batch * mk, "gemm: A length");
    assert_eq!(b.len(), if g.b_batched { g.batch * kn } else { kn }, "gemm: B length");
    assert_eq!(out.len(), g.batch * mn, "gemm: C length");
    if let Some(bias) = bias {
        assert_eq!(bias.len(), g.n, "gemm: bias length");
    }
    if mn == 0 {
        return;
    }
    if g.batch == 1 && g.k >= DEEP_MIN_K && g.k >= 4 * (g.m + g.n) {
        return gemm_deep(&g, a, b, bias, out);
    }
    let bs = g.b_batch_stride();
    let item = |i: usize, c: &mut [MaybeUninit<f32>]| gemm_one(&g, &a[i * mk..(i + 1) * mk], &b[i * bs..i * bs + kn], bias, c);
    // Small products in a batch: rayon over items (the GEMM would run each single-threaded
    // anyway). Large ones: in order, the GEMM threads each.
    if g.batch > 1 && mk + kn < MM_THREAD_FACTOR {
        out.par_chunks_mut(mn).enumerate().for_each(|(i, c)| item(i, c));
    } else {
        out.chunks_mut(mn).enumerate().for_each(|(i, c)| item(i, c));
    }
}

/// Depth from which a product much deeper than wide (a Linear's weight gradient, summed over
/// every row of the batch) takes [`gemm_deep`].
const DEEP_MIN_K: usize = 2048;

/// Depth chunks of [`gemm_deep`]: a fixed count, so the summation order, and the result, is the
/// same on every machine.
const DEEP_CHUNKS: usize = 8;

/// One product with `k` far larger than `m` and `n`: a GEMM threads such a product over its rows
/// or columns, which ran slower than one thread here (matrixmultiply, before `sgemm`: 73 vs 97
/// GFLOP/s for 128 x 32768 x 64). Instead [`DEEP_CHUNKS`] depth ranges go to rayon, each one
/// GEMM (which may split itself further: its sums do not depend on how), and the partial
/// products are added in order (onto the bias rows, if any). Writes every element of `out`.
fn gemm_deep(g: &Gemm, a: &[f32], b: &[f32], bias: Option<&[f32]>, out: &mut [MaybeUninit<f32>]) {
    let (m, k, n) = (g.m, g.k, g.n);
    let (rsa, csa) = g.a_strides();
    let (rsb, csb) = g.b_strides();
    let chunk = k.div_ceil(DEEP_CHUNKS);
    let partials: Vec<Vec<f32>> = (0..DEEP_CHUNKS)
        .into_par_iter()
        .map(|ch| {
            let mut c = vec![0f32; m * n];
            let (k0, end) = ((ch * chunk).min(k), ((ch + 1) * chunk).min(k));
            if end > k0 {
                sgemm_strided(m, end - k0, n, 1.0, &a[k0 * csa..], rsa, csa, &b[k0 * rsb..], rsb, csb, 0.0, &mut c, n);
            }
            c
        })
        .collect();
    for (j, o) in out.iter_mut().enumerate() {
        let init = bias.map_or(0.0, |bias| bias[j % n]);
        o.write(partials.iter().fold(init, |acc, p| acc + p[j]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vals(n: usize, seed: u32) -> Vec<f32> {
        crate::testutil::rand_vec(n, seed as u64, -1.0, 1.0)
    }

    /// `gemm` into a fresh output buffer whose old contents are NaN (so a read of C would show).
    fn run(g: &Gemm, a: &[f32], b: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        let mut out: Vec<MaybeUninit<f32>> = vec![MaybeUninit::new(f32::NAN); g.batch * g.m * g.n];
        gemm(g, a, b, bias, &mut out);
        out.into_iter().map(|v| unsafe { v.assume_init() }).collect()
    }

    /// The independent reference: a triple loop over the stored layouts, in f64.
    fn naive(g: &Gemm, a: &[f32], b: &[f32], bias: Option<&[f32]>) -> Vec<f32> {
        let mut out = vec![0f32; g.batch * g.m * g.n];
        for z in 0..g.batch {
            let a = &a[z * g.m * g.k..];
            let b = if g.b_batched { &b[z * g.k * g.n..] } else { b };
            for i in 0..g.m {
                for j in 0..g.n {
                    let mut s = bias.map_or(0.0, |b| b[j] as f64);
                    for p in 0..g.k {
                        let av = if g.trans_a { a[p * g.m + i] } else { a[i * g.k + p] };
                        let bv = if g.trans_b { b[j * g.k + p] } else { b[p * g.n + j] };
                        s += av as f64 * bv as f64;
                    }
                    out[z * g.m * g.n + i * g.n + j] = s as f32;
                }
            }
        }
        out
    }

    fn check(g: Gemm, with_bias: bool) {
        let a = vals(g.batch * g.m * g.k, 1);
        let b = vals(if g.b_batched { g.batch } else { 1 } * g.k * g.n, 2);
        let bias = with_bias.then(|| vals(g.n, 3));
        let out = run(&g, &a, &b, bias.as_deref());
        let want = naive(&g, &a, &b, bias.as_deref());
        for (i, (x, y)) in out.iter().zip(&want).enumerate() {
            assert!((x - y).abs() <= 1e-4 * (1.0 + g.k as f32).sqrt() + 1e-5 * y.abs(), "{g:?} bias {with_bias}: [{i}] {x} vs {y}");
        }
    }

    #[test]
    fn matches_triple_loop_all_layouts() {
        for &(batch, m, k, n) in &[(1, 1, 1, 1), (1, 3, 17, 5), (3, 33, 65, 17), (2, 7, 1, 9), (5, 4, 8, 2)] {
            for ta in [false, true] {
                for tb in [false, true] {
                    for bb in [true, false] {
                        for bias in [false, true] {
                            check(Gemm { batch, m, k, n, trans_a: ta, trans_b: tb, b_batched: bb }, bias);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn large_batch_and_large_matrix_paths() {
        // Exercises rayon over many small items and the GEMM's own split on a big one.
        check(Gemm { batch: 64, m: 9, k: 12, n: 10, trans_a: false, trans_b: true, b_batched: true }, true);
        check(Gemm { batch: 1, m: 200, k: 190, n: 210, trans_a: true, trans_b: false, b_batched: true }, false);
        // Deep products (depth chunks on rayon), with a depth that does not divide evenly.
        for (ta, tb) in [(true, false), (false, true), (false, false)] {
            check(Gemm { batch: 1, m: 13, k: 5001, n: 7, trans_a: ta, trans_b: tb, b_batched: true }, true);
        }
    }

    #[test]
    fn hand_computed_2x2() {
        let g = Gemm { batch: 1, m: 2, k: 2, n: 2, trans_a: false, trans_b: false, b_batched: true };
        assert_eq!(run(&g, &[1., 2., 3., 4.], &[5., 6., 7., 8.], Some(&[10., 20.])), vec![29., 42., 53., 70.]);
    }

    #[test]
    fn zero_k_gives_bias_or_zeros() {
        let g = Gemm { batch: 2, m: 2, k: 0, n: 3, trans_a: false, trans_b: false, b_batched: true };
        assert_eq!(run(&g, &[], &[], None), vec![0.0; 12]);
        assert_eq!(run(&g, &[], &[], Some(&[1., 2., 3.])), [1., 2., 3.].repeat(4));
    }
}
