//! CPU layer norm and RMS norm over rows of length `d`, rows in parallel, one pass for the
//! statistics and one for the output.
//!
//! Statistics are sums of `x - c` and `(x - c)^2` with `c` the row's first element, in 8 f32 lanes:
//! the shift removes the cancellation that plain sum / sum-of-squares suffers when the mean is
//! large against the spread (the unit tests compare with a two-pass f64 reference on such rows).

use super::alloc::{assume_init, uninit_output, zeroed_output, NT_MIN_ELEMS};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Elements per rayon task.
const TASK_ELEMS: usize = 1 << 14;

/// `(c, m, var)` of a row: the shift `c` (its first element), the mean of `x - c`, and the biased
/// variance, in one pass (see the module doc). The mean is `c + m`, but that sum is not formed:
/// near a large `c` it would round away the digits that `(x - c) - m` keeps.
#[inline(always)]
pub fn row_stats(r: &[f32]) -> (f32, f32, f32) {
    let d = r.len();
    if d == 0 {
        return (0.0, 0.0, 0.0);
    }
    let c = r[0];
    let mut s1 = [0f32; 8];
    let mut s2 = [0f32; 8];
    let chunks = r.chunks_exact(8);
    let rem = chunks.remainder();
    for ch in chunks {
        for l in 0..8 {
            let v = ch[l] - c;
            s1[l] += v;
            s2[l] += v * v;
        }
    }
    let (mut t1, mut t2) = (0f32, 0f32);
    for &v in rem {
        let v = v - c;
        t1 += v;
        t2 += v * v;
    }
    let sum1 = ((s1[0] + s1[4]) + (s1[1] + s1[5])) + ((s1[2] + s1[6]) + (s1[3] + s1[7])) + t1;
    let sum2 = ((s2[0] + s2[4]) + (s2[1] + s2[5])) + ((s2[2] + s2[6]) + (s2[3] + s2[7])) + t2;
    let inv_d = 1.0 / d as f32;
    let m1 = sum1 * inv_d;
    let var = (sum2 * inv_d - m1 * m1).max(0.0);
    (c, m1, var)
}

/// Mean of squares of a row, in 8 f32 lanes.
#[inline(always)]
fn row_mean_sq(r: &[f32]) -> f32 {
    let mut s = [0f32; 8];
    let chunks = r.chunks_exact(8);
    let rem = chunks.remainder();
    for ch in chunks {
        for l in 0..8 {
            s[l] += ch[l] * ch[l];
        }
    }
    let tail: f32 = rem.iter().map(|v| v * v).sum();
    (s.iter().sum::<f32>() + tail) / r.len().max(1) as f32
}

/// Output pass of one row: `((x - c) - m) * rstd * w + b`, with w and b optional at compile time.
#[inline(always)]
fn write_row<const W: bool, const B: bool>(x: &[f32], y: &mut [f32], c: f32, m: f32, rstd: f32, w: &[f32], b: &[f32]) {
    // zipped iterators: no bounds checks, so each variant vectorises
    // (`for` loops, not `for_each` closures, which would not inherit the caller's AVX2)
    let pairs = y.iter_mut().zip(x);
    match (W, B) {
        (true, true) => {
            for (((o, &v), &wv), &bv) in pairs.zip(w).zip(b) {
                *o = ((v - c) - m) * rstd * wv + bv;
            }
        }
        (true, false) => {
            for ((o, &v), &wv) in pairs.zip(w) {
                *o = ((v - c) - m) * rstd * wv;
            }
        }
        (false, true) => {
            for ((o, &v), &bv) in pairs.zip(b) {
                *o = ((v - c) - m) * rstd + bv;
            }
        }
        (false, false) => {
            for (o, &v) in pairs {
                *o = ((v - c) - m) * rstd;
            }
        }
    }
}

/// What to compute for each row (shared by every chunk of one call).
#[derive(Clone, Copy)]
struct Job<'a> {
    d: usize,
    w: Option<&'a [f32]>,
    b: Option<&'a [f32]>,
    eps: f32,
    rms: bool,
    /// Stream the output past the caches (outputs far larger than the caches; see [`nt_copy`]).
    nt: bool,
}

/// Copies `src` to `dst` with non-temporal stores where the target has them. Normal stores into
/// an output much larger than the caches first read every line they write (read-for-ownership);
/// streaming stores skip that, which made writing a 35 MB output about 3x faster here. Only whole
/// 64-byte lines are streamed: a line left half-written in the write-combining buffer is flushed
/// as a slow partial write, so the unaligned head and tail go through the cache. The caller
/// issues [`store_fence`] before handing the memory to another thread.
#[inline(always)]
pub fn nt_copy(src: &[f32], dst: &mut [f32]) {
    let n = dst.len().min(src.len());
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_loadu_ps, _mm_stream_ps};
        let p = dst.as_mut_ptr();
        let lead = ((64 - p as usize % 64) % 64 / 4).min(n);
        let lines = (n - lead) / 16;
        for i in 0..lead {
            dst[i] = src[i];
        }
        for k in 0..lines {
            let i = lead + 16 * k;
            // SAFETY: i + 16 <= n keeps every access in bounds; p + i is 64-byte aligned after the
            // lead-in (f32 pointers are 4-byte aligned, so the lead-in reaches 64).
            unsafe {
                let s = src.as_ptr().add(i);
                _mm_stream_ps(p.add(i), _mm_loadu_ps(s));
                _mm_stream_ps(p.add(i + 4), _mm_loadu_ps(s.add(4)));
                _mm_stream_ps(p.add(i + 8), _mm_loadu_ps(s.add(8)));
                _mm_stream_ps(p.add(i + 12), _mm_loadu_ps(s.add(12)));
            }
        }
        for i in lead + 16 * lines..n {
            dst[i] = src[i];
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    dst[..n].copy_from_slice(&src[..n]);
}

/// Orders earlier [`nt_copy`] stores before later stores (and so before rayon's join).
#[inline(always)]
pub fn store_fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: sfence has no preconditions.
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

/// Runs `f` on the output chunk `y` directly, or when `nt` on a thread-local scratch buffer of the
/// same length (it stays in L2) that is then streamed into `y` with [`nt_copy`] in one go: one
/// aligned run per chunk rather than one per row, whose unaligned ends cost more than they saved.
#[inline(always)]
pub fn staged(y: &mut [f32], nt: bool, f: impl FnOnce(&mut [f32])) {
    if !nt {
        f(y);
        return;
    }
    thread_local! {
        static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    SCRATCH.with(|cell| {
        let mut buf = cell.borrow_mut();
        if buf.len() < y.len() {
            buf.resize(y.len(), 0.0);
        }
        let buf = &mut buf[..y.len()];
        f(buf);
        nt_copy(buf, y);
        store_fence();
    });
}

/// The per-chunk body, generic over which affine parts exist so each variant vectorises.
#[inline(always)]
fn chunk_generic<const W: bool, const B: bool>(x: &[f32], y: &mut [f32], job: Job, w: &[f32], b: &[f32]) {
    if job.rms {
        rows_loop::<W, B, true>(x, y, job.d, job.eps, w, b)
    } else {
        rows_loop::<W, B, false>(x, y, job.d, job.eps, w, b)
    }
}

#[inline(always)]
fn rows_loop<const W: bool, const B: bool, const RMS: bool>(x: &[f32], y: &mut [f32], d: usize, eps: f32, w: &[f32], b: &[f32]) {
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let (c, m, var) = if RMS { (0.0, 0.0, row_mean_sq(xr)) } else { row_stats(xr) };
        let rstd = 1.0 / (var + eps).sqrt();
        write_row::<W, B>(xr, yr, c, m, rstd, w, b);
    }
}

#[inline(always)]
fn chunk_dispatch(x: &[f32], y: &mut [f32], job: Job) {
    match (job.w, job.b) {
        (Some(w), Some(b)) => chunk_generic::<true, true>(x, y, job, w, b),
        (Some(w), None) => chunk_generic::<true, false>(x, y, job, w, &[]),
        (None, Some(b)) => chunk_generic::<false, true>(x, y, job, &[], b),
        (None, None) => chunk_generic::<false, false>(x, y, job, &[], &[]),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chunk_avx2(x: &[f32], y: &mut [f32], job: Job) {
    chunk_dispatch(x, y, job)
}

fn chunk(x: &[f32], y: &mut [f32], job: Job) {
    // staging stays outside the AVX2 function: closures and thread-locals are not inlined into
    // a `target_feature` function, and would run the row loops without AVX2
    staged(y, job.nt, |y| {
        #[cfg(target_arch = "x86_64")]
        if crate::backend::cpu::has_avx2_fma() {
            // SAFETY: the features the function is compiled for were detected at run time.
            return unsafe { chunk_avx2(x, y, job) };
        }
        chunk_dispatch(x, y, job)
    })
}

/// Normalises each row of length `d`: layer norm `(x - mean) / sqrt(var + eps)` with the biased
/// variance, or when `rms` RMS norm `x / sqrt(mean(x^2) + eps)`; then `* w + b` for the parts
/// given (`w`, `b` of length `d`; RMS norm ignores `b`).
pub fn normalize(x: &[f32], d: usize, w: Option<&[f32]>, b: Option<&[f32]>, eps: f32, rms: bool) -> Vec<f32> {
    let mut y = zeroed_output(x.len());
    normalize_into(x, &mut y, d, w, b, eps, rms);
    y
}

/// [`normalize`] into a caller-provided output of the same length as `x`.
pub fn normalize_into(x: &[f32], y: &mut [f32], d: usize, w: Option<&[f32]>, b: Option<&[f32]>, eps: f32, rms: bool) {
    if d == 0 || x.is_empty() {
        return;
    }
    let job = Job { d, w, b: if rms { None } else { b }, eps, rms, nt: x.len() >= NT_MIN_ELEMS };
    let task = (TASK_ELEMS / d).max(1) * d;
    y.par_chunks_mut(task).zip(x.par_chunks(task)).for_each(|(yc, xc)| chunk(xc, yc, job));
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two-pass f64 reference.
    fn reference(x: &[f32], d: usize, w: Option<&[f32]>, b: Option<&[f32]>, eps: f64, rms: bool) -> Vec<f64> {
        let mut out = Vec::new();
        for r in x.chunks(d) {
            let mean = if rms { 0.0 } else { r.iter().map(|&v| v as f64).sum::<f64>() / d as f64 };
            let var = r.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            let rstd = 1.0 / (var + eps).sqrt();
            for (j, &v) in r.iter().enumerate() {
                let mut o = (v as f64 - mean) * rstd;
                if let Some(w) = w {
                    o *= w[j] as f64;
                }
                if let (Some(b), false) = (b, rms) {
                    o += b[j] as f64;
                }
                out.push(o);
            }
        }
        out
    }

    fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        crate::testutil::rand_vec(n, seed, -1.0, 1.0)
    }

    #[test]
    fn hand_computed() {
        // [1, 2, 3, 4]: mean 2.5, biased var 1.25
        let y = normalize(&[1., 2., 3., 4.], 4, None, None, 0.0, false);
        let s = 1.25f32.sqrt();
        for (g, w) in y.iter().zip([-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s]) {
            assert!((g - w).abs() < 1e-6, "{g} vs {w}");
        }
        // affine: weight 2, bias 1 on [0, 2] -> [-1, 3] (eps 0)
        assert_eq!(normalize(&[0., 2.], 2, Some(&[2., 2.]), Some(&[1., 1.]), 0.0, false), vec![-1., 3.]);
        // rms of [3, 4]: sqrt(12.5)
        let r = normalize(&[3., 4.], 2, None, None, 0.0, true);
        assert!((r[0] - 3.0 / 12.5f32.sqrt()).abs() < 1e-6 && (r[1] - 4.0 / 12.5f32.sqrt()).abs() < 1e-6);
        // a constant row normalises to 0, not NaN, thanks to eps
        assert_eq!(normalize(&[5., 5., 5.], 3, None, None, 1e-5, false), vec![0., 0., 0.]);
    }

    #[test]
    fn matches_two_pass_f64_reference() {
        for &d in &[1usize, 7, 128, 300] {
            let rows = 9;
            let mut x = pseudo(rows * d, d as u64);
            // rows with a large mean against a small spread: the case naive sum/sumsq gets wrong
            for (r, row) in x.chunks_mut(d).enumerate() {
                let (off, scale) = [(0.0, 1.0), (1000.0, 0.01), (-300.0, 3.0)][r % 3];
                for v in row.iter_mut() {
                    *v = off + *v * scale;
                }
            }
            let w = pseudo(d, 7);
            let b = pseudo(d, 8);
            for rms in [false, true] {
                for (wo, bo) in [(None, None), (Some(&w[..]), Some(&b[..])), (Some(&w[..]), None), (None, Some(&b[..]))] {
                    let got = normalize(&x, d, wo, bo, 1e-5, rms);
                    let want = reference(&x, d, wo, bo, 1e-5, rms);
                    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                        // f32 inputs near 1000 carry ~6e-5 absolute rounding; the outputs are O(1)
                        assert!((*g as f64 - w).abs() < 2e-4, "d {d} rms {rms} elem {i}: {g} vs {w}");
                    }
                }
            }
        }
    }
}

/// Backward of the normalisation (no affine): given `x` and `g = dL/dxhat` (rows of length
/// `d`), `dx = rstd (g - mean(g) - xhat mean(g xhat))`; for RMS norm the `mean(g)` term is absent
/// and xhat = x rstd. Statistics as in [`normalize`]. GPU twin: `layer_norm_backward.wgsl`.
pub fn normalize_backward(x: &[f32], g: &[f32], d: usize, eps: f32, rms: bool) -> Vec<f32> {
    let mut dx = vec![0f32; x.len()];
    if d == 0 {
        return dx;
    }
    let rows_per_task = (TASK_ELEMS / d).max(1);
    dx.par_chunks_mut(rows_per_task * d)
        .zip(x.par_chunks(rows_per_task * d).zip(g.par_chunks(rows_per_task * d)))
        .for_each(|(dxc, (xc, gc))| {
            for ((o, r), gr) in dxc.chunks_exact_mut(d).zip(xc.chunks_exact(d)).zip(gc.chunks_exact(d)) {
                let (c, m, var) = if rms { (0.0, 0.0, row_mean_sq(r)) } else { row_stats(r) };
                let rstd = 1.0 / (var + eps).sqrt();
                let (mut sg, mut sgx) = (0f32, 0f32);
                for (&xv, &gv) in r.iter().zip(gr) {
                    let xh = ((xv - c) - m) * rstd;
                    sg += gv;
                    sgx += gv * xh;
                }
                let mg = if rms { 0.0 } else { sg / d as f32 };
                let mgx = sgx / d as f32;
                for ((o, &xv), &gv) in o.iter_mut().zip(r).zip(gr) {
                    let xh = ((xv - c) - m) * rstd;
                    *o = rstd * (gv - mg - xh * mgx);
                }
            }
        });
    dx
}

/// Backward of one block of rows that share the affine scale `w` (`None`: 1): writes
/// `dx = rstd (g - mean(g) - xhat mean(g xhat))` with `g = gy w` (RMS norm: no `mean(g)` term,
/// xhat = x rstd) and adds `gy xhat` into `dw` and `gy` into `db` (both length `d`, summed over
/// the rows). Statistics recomputed from `x` as in [`normalize`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn rows_backward(x: &[f32], gy: &[f32], dx: &mut [MaybeUninit<f32>], d: usize, w: Option<&[f32]>, eps: f32, rms: bool, dw: &mut [f32], db: &mut [f32]) {
    let inv_d = 1.0 / d as f32;
    for ((o, r), gr) in dx.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(gy.chunks_exact(d)) {
        let (c, m, var) = if rms { (0.0, 0.0, row_mean_sq(r)) } else { row_stats(r) };
        let rstd = 1.0 / (var + eps).sqrt();
        let (sg, sgx) = match w {
            Some(w) => row_grad_sums(r, gr, |j| w[j], c, m, rstd, dw, db),
            None => row_grad_sums(r, gr, |_| 1.0, c, m, rstd, dw, db),
        };
        let mg = if rms { 0.0 } else { sg * inv_d };
        let mgx = sgx * inv_d;
        match w {
            Some(w) => {
                for (((o, &xv), &gv), &wv) in o.iter_mut().zip(r).zip(gr).zip(w) {
                    let xh = ((xv - c) - m) * rstd;
                    o.write(rstd * (gv * wv - mg - xh * mgx));
                }
            }
            None => {
                for ((o, &xv), &gv) in o.iter_mut().zip(r).zip(gr) {
                    let xh = ((xv - c) - m) * rstd;
                    o.write(rstd * (gv - mg - xh * mgx));
                }
            }
        }
    }
}

/// First pass of one row's backward: `(sum g, sum g xhat)` with `g = gy w(j)` and `xhat =
/// ((x - c) - m) rstd`, adding `gy xhat` into `dw` and `gy` into `db`. The sums run in 8 lanes
/// (a single running sum would be a serial chain of adds, one per element).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn row_grad_sums(r: &[f32], gr: &[f32], w: impl Fn(usize) -> f32, c: f32, m: f32, rstd: f32, dw: &mut [f32], db: &mut [f32]) -> (f32, f32) {
    let d = r.len();
    let (gr, dw, db) = (&gr[..d], &mut dw[..d], &mut db[..d]);
    let (mut sg, mut sgx) = ([0f32; 8], [0f32; 8]);
    let n8 = d - d % 8;
    for k in (0..n8).step_by(8) {
        for l in 0..8 {
            let j = k + l;
            let xh = ((r[j] - c) - m) * rstd;
            let gv = gr[j];
            let g = gv * w(j);
            sg[l] += g;
            sgx[l] += g * xh;
            dw[j] += gv * xh;
            db[j] += gv;
        }
    }
    let (mut tg, mut tgx) = (0f32, 0f32);
    for j in n8..d {
        let xh = ((r[j] - c) - m) * rstd;
        let gv = gr[j];
        let g = gv * w(j);
        tg += g;
        tgx += g * xh;
        dw[j] += gv * xh;
        db[j] += gv;
    }
    let lanes = |s: [f32; 8]| ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]));
    (lanes(sg) + tg, lanes(sgx) + tgx)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn rows_backward_avx2(x: &[f32], gy: &[f32], dx: &mut [MaybeUninit<f32>], d: usize, w: Option<&[f32]>, eps: f32, rms: bool, dw: &mut [f32], db: &mut [f32]) {
    rows_backward(x, gy, dx, d, w, eps, rms, dw, db)
}

/// [`rows_backward`] with AVX2 + FMA when the CPU has them. Writes every element of the whole
/// rows of `dx` (`x`, `gy` and `dx` hold the same whole rows).
#[allow(clippy::too_many_arguments)]
pub fn rows_backward_fast(x: &[f32], gy: &[f32], dx: &mut [MaybeUninit<f32>], d: usize, w: Option<&[f32]>, eps: f32, rms: bool, dw: &mut [f32], db: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::backend::cpu::has_avx2_fma() {
        // SAFETY: the features the function is compiled for were detected at run time.
        return unsafe { rows_backward_avx2(x, gy, dx, d, w, eps, rms, dw, db) };
    }
    rows_backward(x, gy, dx, d, w, eps, rms, dw, db)
}

/// The whole backward of layer norm / RMS norm with optional affine scale `w`, from `x` and the
/// output gradient `gy` (rows of length `d`): `(dx, dw, db)` with `dx` as
/// [`normalize_backward`] of `g = gy w`, `dw = sum_rows gy xhat` and `db = sum_rows gy`. One pass
/// for the statistics and two over each row (in cache), instead of separate elementwise ops and
/// a second normalisation. Rows go in fixed blocks whose partial sums are added in block order,
/// so the result does not depend on the thread count.
pub fn backward(x: &[f32], gy: &[f32], d: usize, w: Option<&[f32]>, eps: f32, rms: bool) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    assert!(gy.len() == x.len() && (d == 0 || x.len() % d == 0), "layer_norm backward: x and gy must be whole rows of {d}");
    if d == 0 || x.is_empty() {
        return (vec![0f32; x.len()], vec![0f32; d], vec![0f32; d]);
    }
    let mut dx = uninit_output(x.len());
    let task = (TASK_ELEMS / d).max(1) * d;
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
        .par_chunks_mut(task)
        .zip(x.par_chunks(task).zip(gy.par_chunks(task)))
        .map(|(o, (xc, gc))| {
            let (mut pw, mut pb) = (vec![0f32; d], vec![0f32; d]);
            rows_backward_fast(xc, gc, o, d, w, eps, rms, &mut pw, &mut pb);
            (pw, pb)
        })
        .collect();
    let (mut dw, mut db) = (vec![0f64; d], vec![0f64; d]);
    for (pw, pb) in &partials {
        dw.iter_mut().zip(pw).for_each(|(a, &v)| *a += v as f64);
        db.iter_mut().zip(pb).for_each(|(a, &v)| *a += v as f64);
    }
    // SAFETY: the chunks of dx, x and gy pair up one to one (equal lengths, whole rows), and
    // rows_backward writes every element of each.
    let dx = unsafe { assume_init(dx) };
    (dx, dw.into_iter().map(|v| v as f32).collect(), db.into_iter().map(|v| v as f32).collect())
}

#[cfg(test)]
mod backward_tests {
    use super::*;

    #[test]
    fn fused_backward_matches_composition() {
        // dx against normalize_backward of g = gy w; dw, db against f64 sums of gy xhat, gy.
        for &(rows, d) in &[(5usize, 7usize), (300, 128), (3, 1)] {
            let x: Vec<f32> = (0..rows * d).map(|i| ((i * 7919 % 1013) as f32 / 101.3) - 5.0 + (i / d) as f32).collect();
            let gy: Vec<f32> = (0..rows * d).map(|i| ((i * 31 % 97) as f32 / 48.5) - 1.0).collect();
            let w: Vec<f32> = (0..d).map(|j| 0.5 + (j % 5) as f32 * 0.3).collect();
            for rms in [false, true] {
                for wo in [Some(&w[..]), None] {
                    let (dx, dw, db) = backward(&x, &gy, d, wo, 1e-5, rms);
                    let g: Vec<f32> = gy.iter().enumerate().map(|(i, &v)| v * wo.map_or(1.0, |w| w[i % d])).collect();
                    let want = normalize_backward(&x, &g, d, 1e-5, rms);
                    for (i, (a, b)) in dx.iter().zip(&want).enumerate() {
                        assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "rows {rows} d {d} rms {rms}: dx[{i}] {a} vs {b}");
                    }
                    let xhat = normalize(&x, d, None, None, 1e-5, rms);
                    for j in 0..d {
                        let sw: f64 = (0..rows).map(|r| gy[r * d + j] as f64 * xhat[r * d + j] as f64).sum();
                        let sb: f64 = (0..rows).map(|r| gy[r * d + j] as f64).sum();
                        assert!((dw[j] as f64 - sw).abs() <= 1e-3 * (1.0 + sw.abs()), "dw[{j}] {} vs {sw}", dw[j]);
                        assert!((db[j] as f64 - sb).abs() <= 1e-4 * (1.0 + sb.abs()), "db[{j}] {} vs {sb}", db[j]);
                    }
                }
            }
        }
    }
}
