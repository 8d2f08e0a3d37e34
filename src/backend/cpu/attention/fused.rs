//! The x86-64 fast path for D % 8 == 0: per block of up to 6 query rows, scores against all keys
//! (an L1-resident [6, S] strip, never the whole L x S matrix), softmax, then P V, each product an
//! unpacked register-blocked AVX2 kernel. matrixmultiply packs both operands on every call, which
//! for K = D = 32 and N = D = 32 costs as much as the arithmetic.

use super::softmax::softmax_row;
use crate::backend::desc::AttnShape;
use rayon::prelude::*;
use std::arch::x86_64::*;

/// Query rows per register block (6 rows x 16 columns = 12 accumulators of the 16 ymm).
const R: usize = 6;
/// Query rows per rayon task when there are too few heads to keep every thread busy.
const ROW_CHUNK: usize = 48;

/// Largest `bh * l * s * d` (about half the multiply-adds) run on the calling thread.
const SERIAL_MAX: usize = 1 << 19;

pub(super) fn attention(sh: &AttnShape, scale: f32, q: &[f32], k: &[f32], v: &[f32], mask: Option<&[u32]>, out: &mut [f32]) {
    let AttnShape { bh, l, s, d } = *sh;
    // Columns of K^T and of the score strip, padded so every block is whole 8-lane vectors.
    let sp = s.next_multiple_of(8);
    let head = |h: usize| (&q[h * l * d..(h + 1) * l * d], &k[h * s * d..(h + 1) * s * d], &v[h * s * d..(h + 1) * s * d]);
    // Rows [r0, r0 + rows) of head h against its transposed keys `kt`.
    let run = |h: usize, r0: usize, kt: &[f32], strip: &mut Vec<f32>, o: &mut [f32]| {
        let (qh, _, vh) = head(h);
        strip.resize(R * sp, 0.0);
        let rows = o.len() / d;
        let mrows = mask.map(|m| &m[r0 * s..(r0 + rows) * s]);
        // SAFETY: avx2 and fma were detected by the caller; lengths are checked inside.
        unsafe { rows_avx2(rows, s, sp, d, scale, &qh[r0 * d..(r0 + rows) * d], kt, vh, mrows, strip, o) };
    };
    if bh * l * s * d <= SERIAL_MAX {
        // Too little work to pay for a fork and join (B = 1 in the tiny denoiser: 4 heads of 76
        // tokens, about 10 us of arithmetic): every head in turn on this thread.
        let (mut kt, mut strip) = (vec![0f32; d * sp], Vec::new());
        for (h, o) in out.chunks_mut(l * d).enumerate() {
            transpose_keys(head(h).1, d, sp, &mut kt);
            run(h, 0, &kt, &mut strip, o);
        }
    } else if bh >= 4 * rayon::current_num_threads() {
        // Enough heads to occupy every thread: one task per head, K^T in per-thread scratch.
        out.par_chunks_mut(l * d).enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(kt, strip), (h, o)| {
                kt.resize(d * sp, 0.0);
                transpose_keys(head(h).1, d, sp, kt);
                run(h, 0, kt, strip, o);
            },
        );
    } else {
        // Few heads (B = 1): each K^T once, then rows split into chunks across the threads.
        let mut kts = vec![0f32; bh * d * sp];
        kts.par_chunks_mut(d * sp).enumerate().for_each(|(h, kt)| transpose_keys(head(h).1, d, sp, kt));
        let rows_per_task = ROW_CHUNK.min(l);
        out.par_chunks_mut(l * d).enumerate().for_each(|(h, oh)| {
            let kt = &kts[h * d * sp..(h + 1) * d * sp];
            oh.par_chunks_mut(rows_per_task * d)
                .enumerate()
                .for_each_init(Vec::new, |strip, (c, o)| run(h, c * rows_per_task, kt, strip, o));
        });
    }
}

/// kt[c, j] = k[j, c] for a [S, D] key matrix into [D, sp]; padding columns stay as they are
/// (their scores are overwritten with -inf before the softmax).
fn transpose_keys(k: &[f32], d: usize, sp: usize, kt: &mut [f32]) {
    for (j, row) in k.chunks_exact(d).enumerate() {
        for (c, &x) in row.iter().enumerate() {
            kt[c * sp + j] = x;
        }
    }
}

#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn rows_avx2(
    rows: usize,
    s: usize,
    sp: usize,
    d: usize,
    scale: f32,
    q: &[f32],
    kt: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    strip: &mut [f32],
    out: &mut [f32],
) {
    assert!(q.len() == rows * d && out.len() == rows * d && kt.len() == d * sp && v.len() == s * d);
    assert!(strip.len() >= R * sp && sp >= s && sp % 8 == 0 && d % 8 == 0);
    let mut i = 0;
    while i < rows {
        let r = (rows - i).min(R);
        match r {
            6 => block::<6, false>(d, sp, scale, &q[i * d..], d, kt, sp, strip, sp),
            5 => block::<5, false>(d, sp, scale, &q[i * d..], d, kt, sp, strip, sp),
            4 => block::<4, false>(d, sp, scale, &q[i * d..], d, kt, sp, strip, sp),
            3 => block::<3, false>(d, sp, scale, &q[i * d..], d, kt, sp, strip, sp),
            2 => block::<2, false>(d, sp, scale, &q[i * d..], d, kt, sp, strip, sp),
            _ => block::<1, false>(d, sp, scale, &q[i * d..], d, kt, sp, strip, sp),
        }
        let mut sums = [0f32; R];
        for (rr, sum) in sums.iter_mut().enumerate().take(r) {
            // Masked and padding columns become -inf (exp gives 0), so the softmax runs over
            // whole 8-lane vectors with no per-element mask test and no scalar tail.
            let row = &mut strip[rr * sp..(rr + 1) * sp];
            if let Some(m) = mask {
                for (x, &keep) in row[..s].iter_mut().zip(&m[(i + rr) * s..(i + rr + 1) * s]) {
                    *x = if keep != 0 { *x } else { f32::NEG_INFINITY };
                }
            }
            row[s..].fill(f32::NEG_INFINITY);
            *sum = softmax_row::<true>(row, None);
        }
        let o = &mut out[i * d..];
        match r {
            6 => block::<6, false>(s, d, 1.0, strip, sp, v, d, o, d),
            5 => block::<5, false>(s, d, 1.0, strip, sp, v, d, o, d),
            4 => block::<4, false>(s, d, 1.0, strip, sp, v, d, o, d),
            3 => block::<3, false>(s, d, 1.0, strip, sp, v, d, o, d),
            2 => block::<2, false>(s, d, 1.0, strip, sp, v, d, o, d),
            _ => block::<1, false>(s, d, 1.0, strip, sp, v, d, o, d),
        }
        for (rr, &sum) in sums.iter().enumerate().take(r) {
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            o[rr * d..(rr + 1) * d].iter_mut().for_each(|x| *x *= inv);
        }
        i += r;
    }
}

/// C[m, n] (+)= alpha A[m, k] B[k, n], n % 8 == 0, as register blocks of up to R rows.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_rows<const ACC: bool>(m: usize, k: usize, n: usize, alpha: f32, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize) {
    let mut i = 0;
    while i < m {
        let r = (m - i).min(R);
        let (a, c) = (&a[i * lda..], &mut c[i * ldc..]);
        match r {
            6 => block::<6, ACC>(k, n, alpha, a, lda, b, ldb, c, ldc),
            5 => block::<5, ACC>(k, n, alpha, a, lda, b, ldb, c, ldc),
            4 => block::<4, ACC>(k, n, alpha, a, lda, b, ldb, c, ldc),
            3 => block::<3, ACC>(k, n, alpha, a, lda, b, ldb, c, ldc),
            2 => block::<2, ACC>(k, n, alpha, a, lda, b, ldb, c, ldc),
            _ => block::<1, ACC>(k, n, alpha, a, lda, b, ldb, c, ldc),
        }
        i += r;
    }
}

/// Query rows per backward block: the reduction length of the dK / dV products.
const BB: usize = 48;

/// The AVX2 twin of `head_rows_backward` for D % 8 == 0: per block of up to 48 rows the
/// [rows, S] P and dS strips (padded to whole vectors, padding P = dS = 0), then dQ = dS K and,
/// through transposed strips, dV += P^T dO, dK += dS^T Q, all with the unpacked register
/// kernel (matrixmultiply's packing dominates at D = 16 .. 32). `bufs`: P, dS, transposed
/// strip, K^T, V^T.
#[allow(clippy::too_many_arguments)]
pub(super) fn rows_backward(
    s: usize,
    d: usize,
    scale: f32,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    o: &[f32],
    d_o: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    bufs: &mut [Vec<f32>; 5],
) {
    let sp = s.next_multiple_of(8);
    let [p, ds, tr, kt, vt] = bufs;
    p.resize(BB * sp, 0.0);
    ds.resize(BB * sp, 0.0);
    tr.resize(sp * BB, 0.0);
    kt.resize(d * sp, 0.0);
    vt.resize(d * sp, 0.0);
    transpose_keys(k, d, sp, kt);
    transpose_keys(v, d, sp, vt);
    let rows_all = q.len() / d;
    assert!(o.len() == q.len() && d_o.len() == q.len() && dq.len() == q.len() && dk.len() == s * d && dv.len() == s * d && d.is_multiple_of(8));
    let mut i0 = 0;
    while i0 < rows_all {
        let r = (rows_all - i0).min(BB);
        let (qb, ob, dob) = (&q[i0 * d..(i0 + r) * d], &o[i0 * d..(i0 + r) * d], &d_o[i0 * d..(i0 + r) * d]);
        // SAFETY (all calls below): avx2 and fma were detected by the caller; block asserts
        // its slice bounds.
        unsafe {
            gemm_rows::<false>(r, d, sp, scale, qb, d, kt, sp, p, sp);
            gemm_rows::<false>(r, d, sp, 1.0, dob, d, vt, sp, ds, sp);
        }
        for rr in 0..r {
            let row = &mut p[rr * sp..(rr + 1) * sp];
            if let Some(m) = mask {
                for (x, &keep) in row[..s].iter_mut().zip(&m[(i0 + rr) * s..(i0 + rr + 1) * s]) {
                    *x = if keep != 0 { *x } else { f32::NEG_INFINITY };
                }
            }
            row[s..].fill(f32::NEG_INFINITY);
            // SAFETY: as above.
            let sum = unsafe { softmax_row_avx2(row) };
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            let (dor, or) = (&dob[rr * d..(rr + 1) * d], &ob[rr * d..(rr + 1) * d]);
            let delta: f32 = dor.iter().zip(or).map(|(a, b)| a * b).sum();
            for (x, y) in row.iter_mut().zip(&mut ds[rr * sp..(rr + 1) * sp]) {
                *x *= inv;
                *y = *x * (*y - delta);
            }
        }
        // SAFETY: as above.
        unsafe {
            gemm_rows::<false>(r, s, d, scale, ds, sp, k, d, &mut dq[i0 * d..(i0 + r) * d], d);
            transpose_strip(p, r, s, sp, tr);
            gemm_rows::<true>(s, r, d, 1.0, tr, r, dob, d, dv, d);
            transpose_strip(ds, r, s, sp, tr);
            gemm_rows::<true>(s, r, d, scale, tr, r, qb, d, dk, d);
        }
        i0 += r;
    }
}

/// tr[j, i] = strip[i, j] for the first `s` columns of `r` rows (row stride sp), tr [s, r].
fn transpose_strip(strip: &[f32], r: usize, s: usize, sp: usize, tr: &mut [f32]) {
    for i in 0..r {
        for (j, &x) in strip[i * sp..i * sp + s].iter().enumerate() {
            tr[j * r + i] = x;
        }
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_row_avx2(row: &mut [f32]) -> f32 {
    softmax_row::<true>(row, None)
}

/// C[RR, n] = alpha * A[RR, k] B[k, n] (ACC: C += ...) for n % 8 == 0; rows of A, B, C at
/// strides lda, ldb, ldc. A's elements are broadcast, B is read 16 (then 8) columns at a time,
/// unpacked.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn block<const RR: usize, const ACC: bool>(k: usize, n: usize, alpha: f32, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize) {
    assert!(n % 8 == 0);
    if k == 0 || n == 0 {
        return;
    }
    assert!(a.len() >= (RR - 1) * lda + k && b.len() >= (k - 1) * ldb + n && c.len() >= (RR - 1) * ldc + n);
    let (a, b, c) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let al = _mm256_set1_ps(alpha);
    let mut j = 0;
    // SAFETY (all pointer arithmetic below): indices stay within the lengths asserted above.
    while j + 16 <= n {
        let mut acc = [[_mm256_setzero_ps(); 2]; RR];
        for p in 0..k {
            let b0 = _mm256_loadu_ps(b.add(p * ldb + j));
            let b1 = _mm256_loadu_ps(b.add(p * ldb + j + 8));
            for (r, ac) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*a.add(r * lda + p));
                ac[0] = _mm256_fmadd_ps(av, b0, ac[0]);
                ac[1] = _mm256_fmadd_ps(av, b1, ac[1]);
            }
        }
        for (r, ac) in acc.iter().enumerate() {
            let (p0, p1) = (c.add(r * ldc + j), c.add(r * ldc + j + 8));
            if ACC {
                _mm256_storeu_ps(p0, _mm256_fmadd_ps(ac[0], al, _mm256_loadu_ps(p0)));
                _mm256_storeu_ps(p1, _mm256_fmadd_ps(ac[1], al, _mm256_loadu_ps(p1)));
            } else {
                _mm256_storeu_ps(p0, _mm256_mul_ps(ac[0], al));
                _mm256_storeu_ps(p1, _mm256_mul_ps(ac[1], al));
            }
        }
        j += 16;
    }
    if j < n {
        let mut acc = [_mm256_setzero_ps(); RR];
        for p in 0..k {
            let b0 = _mm256_loadu_ps(b.add(p * ldb + j));
            for (r, ac) in acc.iter_mut().enumerate() {
                *ac = _mm256_fmadd_ps(_mm256_broadcast_ss(&*a.add(r * lda + p)), b0, *ac);
            }
        }
        for (r, ac) in acc.iter().enumerate() {
            let p0 = c.add(r * ldc + j);
            if ACC {
                _mm256_storeu_ps(p0, _mm256_fmadd_ps(*ac, al, _mm256_loadu_ps(p0)));
            } else {
                _mm256_storeu_ps(p0, _mm256_mul_ps(*ac, al));
            }
        }
    }
}
