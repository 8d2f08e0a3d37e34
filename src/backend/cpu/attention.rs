//! Scaled dot-product attention on the CPU: per (batch, head) two GEMMs with a numerically stable
//! softmax between them, heads in parallel with rayon.
//! GPU twin: `shaders/attention.wgsl` (fused, online softmax; same masking rules).

use super::matmul::sgemm_strided;
use rayon::prelude::*;

/// Sizes of one attention call: `bh` = batch * heads independent problems.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnShape {
    /// Batch times heads.
    pub bh: usize,
    /// Query length.
    pub l: usize,
    /// Key / value length.
    pub s: usize,
    /// Head dimension.
    pub d: usize,
}

/// out[bh, l, :] = sum_s softmax_s(q.k_s / sqrt(d), masked entries at -inf) v_s; a row whose keys
/// are all masked (or S = 0) is all zeros. `mask` is [L, S], 1 = keep, shared by every (b, h).
pub fn attention(sh: &AttnShape, q: &[f32], k: &[f32], v: &[f32], mask: Option<&[u32]>, out: &mut [f32]) {
    let AttnShape { bh, l, s, d } = *sh;
    assert_eq!(q.len(), bh * l * d, "attention: q length");
    assert_eq!(k.len(), bh * s * d, "attention: k length");
    assert_eq!(v.len(), bh * s * d, "attention: v length");
    assert_eq!(out.len(), bh * l * d, "attention: out length");
    if let Some(m) = mask {
        assert_eq!(m.len(), l * s, "attention: mask length");
    }
    if l == 0 || d == 0 {
        return;
    }
    if s == 0 {
        out.fill(0.0);
        return;
    }
    let scale = 1.0 / (d as f32).sqrt();
    #[cfg(target_arch = "x86_64")]
    {
        if d % 8 == 0 && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            fused::attention(sh, scale, q, k, v, mask, out);
            return;
        }
    }
    attention_gemm(sh, scale, q, k, v, mask, out);
}

/// The portable path: per (b, h) scores = Q K^T by sgemm into an [L, S] buffer, softmax, P V.
fn attention_gemm(sh: &AttnShape, scale: f32, q: &[f32], k: &[f32], v: &[f32], mask: Option<&[u32]>, out: &mut [f32]) {
    let AttnShape { bh, l, s, d } = *sh;
    let head = |i: usize, o: &mut [f32], scores: &mut Vec<f32>, sums: &mut Vec<f32>| {
        scores.resize(l * s, 0.0);
        sums.resize(l, 0.0);
        let (q, k, v) = (&q[i * l * d..(i + 1) * l * d], &k[i * s * d..(i + 1) * s * d], &v[i * s * d..(i + 1) * s * d]);
        // scores = scale * Q K^T: K is [S, D] row-major, read as its transpose through strides.
        sgemm_strided(l, d, s, scale, q, d, 1, k, 1, d, 0.0, scores, s);
        softmax_rows(scores, s, mask, sums);
        // out = P V with P unnormalised; rows are divided by their sums afterwards (D work per
        // row instead of S).
        sgemm_strided(l, s, d, 1.0, scores, s, 1, v, d, 1, 0.0, o, d);
        for (row, &sum) in o.chunks_exact_mut(d).zip(sums.iter()) {
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            row.iter_mut().for_each(|x| *x *= inv);
        }
    };
    if bh == 1 {
        let (mut sc, mut su) = (Vec::new(), Vec::new());
        head(0, out, &mut sc, &mut su);
    } else {
        out.par_chunks_mut(l * d)
            .enumerate()
            .for_each_init(|| (Vec::new(), Vec::new()), |(sc, su), (i, o)| head(i, o, sc, su));
    }
}

/// The x86-64 fast path for D % 8 == 0: per block of up to 6 query rows, scores against all keys
/// (an L1-resident [6, S] strip, never the whole L x S matrix), softmax, then P V, each product an
/// unpacked register-blocked AVX2 kernel. matrixmultiply packs both operands on every call, which
/// for K = D = 32 and N = D = 32 costs as much as the arithmetic.
#[cfg(target_arch = "x86_64")]
mod fused {
    use super::{softmax_row, AttnShape};
    use rayon::prelude::*;
    use std::arch::x86_64::*;

    /// Query rows per register block (6 rows x 16 columns = 12 accumulators of the 16 ymm).
    const R: usize = 6;
    /// Query rows per rayon task when there are too few heads to keep every thread busy.
    const ROW_CHUNK: usize = 48;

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
        if bh >= 4 * rayon::current_num_threads() {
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
        super::softmax_row::<true>(row, None)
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
}

/// In place over each row of `scores` ([rows, s]): p = exp(x - max) for kept entries, 0 for masked
/// ones; `sums[row]` receives the row's sum (0 when every entry is masked).
fn softmax_rows(scores: &mut [f32], s: usize, mask: Option<&[u32]>, sums: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function is compiled for (checked above).
            unsafe { softmax_rows_avx2(scores, s, mask, sums) };
            return;
        }
    }
    softmax_rows_generic::<false>(scores, s, mask, sums);
}

/// The same loop compiled with AVX2 + FMA so the exp polynomial and reductions vectorise 8-wide
/// and the polynomial's multiply-adds fuse.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_rows_avx2(scores: &mut [f32], s: usize, mask: Option<&[u32]>, sums: &mut [f32]) {
    softmax_rows_generic::<true>(scores, s, mask, sums)
}

#[inline(always)]
fn softmax_rows_generic<const FMA: bool>(scores: &mut [f32], s: usize, mask: Option<&[u32]>, sums: &mut [f32]) {
    for (r, (row, sum)) in scores.chunks_exact_mut(s).zip(sums.iter_mut()).enumerate() {
        *sum = match mask {
            None => softmax_row::<FMA>(row, None),
            Some(m) => softmax_row::<FMA>(row, Some(&m[r * s..(r + 1) * s])),
        };
    }
}

/// Lanes of the manual reductions: independent accumulators let LLVM vectorise max and sum (it
/// will not reorder a single serial float accumulator), two 8-wide vectors per step for overlap.
const LANES: usize = 8;

#[inline(always)]
fn softmax_row<const FMA: bool>(row: &mut [f32], keep: Option<&[u32]>) -> f32 {
    let masked = |i: usize| keep.is_some_and(|k| k[i] == 0);
    // Row max over kept entries.
    let mut mx = [f32::NEG_INFINITY; LANES];
    let n8 = row.len() / LANES * LANES;
    match keep {
        None => {
            for c in row[..n8].chunks_exact(LANES) {
                for j in 0..LANES {
                    mx[j] = if c[j] > mx[j] { c[j] } else { mx[j] };
                }
            }
        }
        Some(kp) => {
            for (c, kc) in row[..n8].chunks_exact(LANES).zip(kp[..n8].chunks_exact(LANES)) {
                for j in 0..LANES {
                    let x = if kc[j] != 0 { c[j] } else { f32::NEG_INFINITY };
                    mx[j] = if x > mx[j] { x } else { mx[j] };
                }
            }
        }
    }
    let mut m = mx.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
    for (i, &x) in row.iter().enumerate().skip(n8) {
        if !masked(i) && x > m {
            m = x;
        }
    }
    if m == f32::NEG_INFINITY {
        // Every key masked: the row contributes nothing (zeros out), by definition here.
        row.fill(0.0);
        return 0.0;
    }
    let mut acc = [0f32; LANES];
    match keep {
        None => {
            for c in row[..n8].chunks_exact_mut(LANES) {
                for j in 0..LANES {
                    c[j] = exp_le0::<FMA>(c[j] - m);
                    acc[j] += c[j];
                }
            }
        }
        Some(kp) => {
            for (c, kc) in row[..n8].chunks_exact_mut(LANES).zip(kp[..n8].chunks_exact(LANES)) {
                for j in 0..LANES {
                    let e = exp_le0::<FMA>(c[j] - m);
                    c[j] = if kc[j] != 0 { e } else { 0.0 };
                    acc[j] += c[j];
                }
            }
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for i in n8..row.len() {
        row[i] = if masked(i) { 0.0 } else { exp_le0::<FMA>(row[i] - m) };
        sum += row[i];
    }
    sum
}

/// a * b + c, fused when the caller is compiled with FMA (a libm call otherwise, so not then).
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// e^x for x <= 0 (softmax arguments; results under e^-87 ~ 1.6e-38 flush to 0), branch-free so
/// it vectorises: x = n ln2 + r with |r| <= ln2/2, e^r = 1 + r + r^2 P(r) with Cephes' degree-5
/// minimax P (relative error ~1e-7), 2^n by building the exponent bits.
#[inline(always)]
fn exp_le0<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to the nearest integer and leaves n in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    let t = madd::<FMA>(x, LOG2E, MAGIC);
    let n = t - MAGIC;
    let ni = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let r = madd::<FMA>(n, -LN2_LO, madd::<FMA>(n, -LN2_HI, x));
    let p = madd::<FMA>(1.987_569_1e-4, r, 1.398_199_9e-3);
    let p = madd::<FMA>(p, r, 8.333_452e-3);
    let p = madd::<FMA>(p, r, 4.166_579_6e-2);
    let p = madd::<FMA>(p, r, 1.666_666_5e-1);
    let p = madd::<FMA>(p, r, 5.000_000_1e-1);
    let e = madd::<FMA>(p, r * r, r) + 1.0;
    let e = e * f32::from_bits(((ni + 127) as u32) << 23);
    // x == -87 (clamped) stands for "far below": softmax weights that small are 0 in f32 anyway.
    if x <= -87.0 { 0.0 } else { e }
}

/// Query rows per backward block: the recomputed [rows, S] score and dP strips (2 x 64 x 267
/// floats at the paper's size, ~140 KB) stay in L2 between the five GEMMs that use them.
const BW_ROWS: usize = 64;

/// Backward of [`attention`] (FlashAttention-2 style, nothing saved but the inputs and `o`):
/// per (b, h) and block of query rows, P is recomputed from q and k (same masking: masked
/// entries and fully masked rows have P = 0), then dV += P^T dO, dP = dO V^T,
/// dS = P * (dP - rowsum(dO * O)), dQ = dS K / sqrt(D), dK += dS^T Q / sqrt(D).
/// `o` is the forward output, `d_o` its gradient; `dq` is [bh, L, D], `dk` and `dv` [bh, S, D]
/// (all overwritten). Heads run in parallel; with fewer heads than threads the rows of a head
/// are split into chunks whose dK / dV partials are summed in chunk order (deterministic).
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    sh: &AttnShape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    o: &[f32],
    d_o: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
) {
    let AttnShape { bh, l, s, d } = *sh;
    assert_eq!(q.len(), bh * l * d, "attention_backward: q length");
    assert_eq!(k.len(), bh * s * d, "attention_backward: k length");
    assert_eq!(v.len(), bh * s * d, "attention_backward: v length");
    assert!(o.len() == bh * l * d && d_o.len() == bh * l * d && dq.len() == bh * l * d, "attention_backward: o / dO / dQ length");
    assert!(dk.len() == bh * s * d && dv.len() == bh * s * d, "attention_backward: dK / dV length");
    if let Some(m) = mask {
        assert_eq!(m.len(), l * s, "attention_backward: mask length");
    }
    let threads = rayon::current_num_threads();
    // Chunks of query rows per head: one when the heads alone fill the threads.
    let want = if bh >= 2 * threads { 1 } else { (2 * threads).div_ceil(bh) };
    backward_chunked(sh, q, k, v, mask, o, d_o, dq, dk, dv, want, true);
}

/// [`attention_backward`] with up to `want` row chunks per head (at least 8 rows each); `fast`
/// allows the AVX2 path (taken when D % 8 == 0 and the CPU has AVX2 + FMA).
#[allow(clippy::too_many_arguments)]
fn backward_chunked(
    sh: &AttnShape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    o: &[f32],
    d_o: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    want: usize,
    fast: bool,
) {
    let AttnShape { bh, l, s, d } = *sh;
    dq.fill(0.0);
    dk.fill(0.0);
    dv.fill(0.0);
    if bh * l * s * d == 0 {
        return;
    }
    let scale = 1.0 / (d as f32).sqrt();
    #[cfg(target_arch = "x86_64")]
    let fast = fast && d.is_multiple_of(8) && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    let rpc = l.div_ceil(want.min(l.div_ceil(8)).max(1));
    let nc = l.div_ceil(rpc);
    let task = |z: usize, r0: usize, dq: &mut [f32], dk: &mut [f32], dv: &mut [f32], bufs: &mut [Vec<f32>; 5]| {
        let rows = dq.len() / d;
        let (qh, kh, vh) = (&q[z * l * d..(z + 1) * l * d], &k[z * s * d..(z + 1) * s * d], &v[z * s * d..(z + 1) * s * d]);
        let base = z * l * d + r0 * d;
        let mrows = mask.map(|m| &m[r0 * s..(r0 + rows) * s]);
        let (qr, or, dor) = (&qh[r0 * d..(r0 + rows) * d], &o[base..base + rows * d], &d_o[base..base + rows * d]);
        #[cfg(target_arch = "x86_64")]
        if fast {
            fused::rows_backward(s, d, scale, qr, kh, vh, mrows, or, dor, dq, dk, dv, bufs);
            return;
        }
        let _ = fast;
        head_rows_backward(s, d, scale, qr, kh, vh, mrows, or, dor, dq, dk, dv, bufs);
    };
    let init = || std::array::from_fn::<Vec<f32>, 5, _>(|_| Vec::new());
    if nc == 1 {
        dq.par_chunks_mut(l * d)
            .zip(dk.par_chunks_mut(s * d).zip(dv.par_chunks_mut(s * d)))
            .enumerate()
            .for_each_init(init, |bufs, (z, (dqh, (dkh, dvh)))| task(z, 0, dqh, dkh, dvh, bufs));
        return;
    }
    let mut dkp = vec![0f32; bh * nc * s * d];
    let mut dvp = vec![0f32; bh * nc * s * d];
    // Row chunks within each head (nc = ceil(L / rpc) of them), each with its own dK / dV partial.
    dq.par_chunks_mut(l * d).zip(dkp.par_chunks_mut(nc * s * d).zip(dvp.par_chunks_mut(nc * s * d))).enumerate().for_each(
        |(z, (dqh, (dkh, dvh)))| {
            dqh.par_chunks_mut(rpc * d)
                .zip(dkh.par_chunks_mut(s * d).zip(dvh.par_chunks_mut(s * d)))
                .enumerate()
                .for_each_init(init, |bufs, (c, (dqc, (dkc, dvc)))| task(z, c * rpc, dqc, dkc, dvc, bufs));
        },
    );
    let sum = |dst: &mut [f32], parts: &[f32]| {
        for (c, part) in parts.chunks_exact(s * d).enumerate() {
            if c == 0 {
                dst.copy_from_slice(part);
            } else {
                dst.iter_mut().zip(part).for_each(|(a, &b)| *a += b);
            }
        }
    };
    dk.par_chunks_mut(s * d).zip(dkp.par_chunks(nc * s * d)).for_each(|(dst, parts)| sum(dst, parts));
    dv.par_chunks_mut(s * d).zip(dvp.par_chunks(nc * s * d)).for_each(|(dst, parts)| sum(dst, parts));
}

/// Rows `q` ([rows, D]) of one head against all its keys: writes their dQ, adds their share of
/// dK and dV ([S, D]). `bufs` is per-thread scratch (scores / P, dP / dS, row sums).
#[allow(clippy::too_many_arguments)]
fn head_rows_backward(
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
    let rows_all = q.len() / d;
    let [p, ds, sums, ..] = bufs;
    p.resize(BW_ROWS * s, 0.0);
    ds.resize(BW_ROWS * s, 0.0);
    sums.resize(BW_ROWS, 0.0);
    let mut i0 = 0;
    while i0 < rows_all {
        let r = (rows_all - i0).min(BW_ROWS);
        let (qb, ob, dob) = (&q[i0 * d..(i0 + r) * d], &o[i0 * d..(i0 + r) * d], &d_o[i0 * d..(i0 + r) * d]);
        let (p, ds) = (&mut p[..r * s], &mut ds[..r * s]);
        // P: the forward's softmax, recomputed (unnormalised, then scaled by 1 / row sum).
        sgemm_strided(r, d, s, scale, qb, d, 1, k, 1, d, 0.0, p, s);
        softmax_rows(p, s, mask.map(|m| &m[i0 * s..(i0 + r) * s]), &mut sums[..r]);
        for (row, &sum) in p.chunks_exact_mut(s).zip(sums.iter()) {
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            row.iter_mut().for_each(|x| *x *= inv);
        }
        // dV += P^T dO (P^T read through strides).
        sgemm_strided(s, r, d, 1.0, p, 1, s, dob, d, 1, 1.0, dv, d);
        // dP = dO V^T, then dS = P (dP - delta) in place, delta_i = dO_i . O_i.
        sgemm_strided(r, d, s, 1.0, dob, d, 1, v, 1, d, 0.0, ds, s);
        for ((dsr, pr), (dor, or)) in ds.chunks_exact_mut(s).zip(p.chunks_exact(s)).zip(dob.chunks_exact(d).zip(ob.chunks_exact(d))) {
            let delta: f32 = dor.iter().zip(or).map(|(a, b)| a * b).sum();
            dsr.iter_mut().zip(pr).for_each(|(x, &pp)| *x = pp * (*x - delta));
        }
        // dQ = scale dS K; dK += scale dS^T Q.
        sgemm_strided(r, s, d, scale, ds, s, 1, k, d, 1, 0.0, &mut dq[i0 * d..(i0 + r) * d], d);
        sgemm_strided(s, r, d, scale, ds, 1, s, qb, d, 1, 1.0, dk, d);
        i0 += r;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vals(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// Independent reference: one query row at a time, f64, libm exp, explicit masking.
    fn naive(sh: &AttnShape, q: &[f32], k: &[f32], v: &[f32], mask: Option<&[u32]>) -> Vec<f32> {
        let AttnShape { bh, l, s, d } = *sh;
        let mut out = vec![0f32; bh * l * d];
        for z in 0..bh {
            for i in 0..l {
                let qi = &q[(z * l + i) * d..][..d];
                let scores: Vec<Option<f64>> = (0..s)
                    .map(|j| {
                        if mask.is_some_and(|m| m[i * s + j] == 0) {
                            return None;
                        }
                        let kj = &k[(z * s + j) * d..][..d];
                        Some(qi.iter().zip(kj).map(|(a, b)| *a as f64 * *b as f64).sum::<f64>() / (d as f64).sqrt())
                    })
                    .collect();
                let m = scores.iter().flatten().cloned().fold(f64::NEG_INFINITY, f64::max);
                if m == f64::NEG_INFINITY {
                    continue;
                }
                let w: Vec<f64> = scores.iter().map(|x| x.map_or(0.0, |x| (x - m).exp())).collect();
                let total: f64 = w.iter().sum();
                for c in 0..d {
                    let acc: f64 = (0..s).map(|j| w[j] * v[(z * s + j) * d + c] as f64).sum();
                    out[(z * l + i) * d + c] = (acc / total) as f32;
                }
            }
        }
        out
    }

    fn check(sh: AttnShape, mask: Option<Vec<u32>>, amp: f32) {
        let q: Vec<f32> = vals(sh.bh * sh.l * sh.d, 1).iter().map(|x| x * amp).collect();
        let k = vals(sh.bh * sh.s * sh.d, 2);
        let v = vals(sh.bh * sh.s * sh.d, 3);
        let want = naive(&sh, &q, &k, &v, mask.as_deref());
        // The public entry (fused AVX2 path when D % 8 == 0 on x86-64) and the portable GEMM path.
        for portable in [false, true] {
            let mut out = vec![f32::NAN; sh.bh * sh.l * sh.d];
            if portable {
                if sh.l * sh.d == 0 || sh.s == 0 {
                    continue;
                }
                attention_gemm(&sh, 1.0 / (sh.d as f32).sqrt(), &q, &k, &v, mask.as_deref(), &mut out);
            } else {
                attention(&sh, &q, &k, &v, mask.as_deref(), &mut out);
            }
            for (i, (x, y)) in out.iter().zip(&want).enumerate() {
                assert!((x - y).abs() <= 2e-5 + 1e-4 * y.abs(), "{sh:?} portable {portable}: [{i}] {x} vs {y}");
            }
        }
    }

    #[test]
    fn exp_fast_is_accurate() {
        for fused in [false, true] {
            let e = |x: f32| if fused { exp_le0::<true>(x) } else { exp_le0::<false>(x) };
            let mut x = -100.0f32;
            while x <= 0.0 {
                let (g, w) = (e(x), (x as f64).exp());
                assert!((g as f64 - w).abs() <= 3e-7 * w + 2e-38, "exp({x}) = {g}, want {w} (fma {fused})");
                x += 0.0137;
            }
            assert_eq!(e(0.0), 1.0);
            assert_eq!(e(f32::NEG_INFINITY), 0.0);
        }
    }

    #[test]
    fn matches_naive_unmasked() {
        for &(bh, l, s, d) in &[(1, 1, 1, 1), (1, 5, 7, 8), (3, 17, 9, 32), (2, 9, 33, 64), (4, 267, 267, 32), (2, 7, 20, 12), (1, 70, 5, 16), (13, 3, 4, 8)] {
            check(AttnShape { bh, l, s, d }, None, 1.0);
        }
        // Large logits: the max subtraction must keep exp from overflowing.
        check(AttnShape { bh: 2, l: 6, s: 11, d: 8 }, None, 200.0);
    }

    #[test]
    fn matches_naive_masked_with_fully_masked_rows() {
        let (l, s) = (13, 21);
        let mut mask: Vec<u32> = (0..l * s).map(|i| ((i * 7 + i / s) % 3 != 0) as u32).collect();
        mask[2 * s..3 * s].fill(0); // row 2 sees nothing -> zeros
        mask[5 * s..6 * s].fill(0);
        mask[7 * s + 20] = 1; // row 7 sees only the last key
        mask[7 * s..7 * s + 20].fill(0);
        for d in [8, 32, 5] {
            check(AttnShape { bh: 3, l, s, d }, Some(mask.clone()), 1.0);
        }
        let sh = AttnShape { bh: 1, l, s, d: 8 };
        let q = vals(l * 8, 4);
        let k = vals(s * 8, 5);
        let v = vals(s * 8, 6);
        let mut out = vec![f32::NAN; l * 8];
        attention(&sh, &q, &k, &v, Some(&mask), &mut out);
        assert!(out[2 * 8..3 * 8].iter().all(|&x| x == 0.0), "fully masked row is zeros");
        assert_eq!(&out[7 * 8..8 * 8], &v[20 * 8..21 * 8], "a single kept key copies its value");
    }

    #[test]
    fn causal_mask_first_row_copies_first_value() {
        let (l, d) = (4, 3);
        let mask: Vec<u32> = (0..l * l).map(|i| (i % l <= i / l) as u32).collect();
        let sh = AttnShape { bh: 1, l, s: l, d };
        let (q, k, v) = (vals(l * d, 7), vals(l * d, 8), vals(l * d, 9));
        let mut out = vec![0f32; l * d];
        attention(&sh, &q, &k, &v, Some(&mask), &mut out);
        assert_eq!(&out[..d], &v[..d]);
        check(sh, Some(mask), 1.0);
    }

    /// f64 reference backward straight from the definition (full P per head).
    #[allow(clippy::type_complexity)]
    fn naive_backward(sh: &AttnShape, q: &[f32], k: &[f32], v: &[f32], mask: Option<&[u32]>, d_o: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let AttnShape { bh, l, s, d } = *sh;
        let sc = 1.0 / (d as f64).sqrt();
        let (mut dq, mut dk, mut dv) = (vec![0f64; bh * l * d], vec![0f64; bh * s * d], vec![0f64; bh * s * d]);
        for z in 0..bh {
            let at = |x: &[f32], r: usize, c: usize, n: usize| x[(z * n + r) * d + c] as f64;
            for i in 0..l {
                let sco: Vec<Option<f64>> = (0..s)
                    .map(|j| mask.is_none_or(|m| m[i * s + j] != 0).then(|| (0..d).map(|c| at(q, i, c, l) * at(k, j, c, s)).sum::<f64>() * sc))
                    .collect();
                let m = sco.iter().flatten().cloned().fold(f64::NEG_INFINITY, f64::max);
                if m == f64::NEG_INFINITY {
                    continue;
                }
                let w: Vec<f64> = sco.iter().map(|x| x.map_or(0.0, |x| (x - m).exp())).collect();
                let tot: f64 = w.iter().sum();
                let p: Vec<f64> = w.iter().map(|x| x / tot).collect();
                let dp: Vec<f64> = (0..s).map(|j| (0..d).map(|c| at(d_o, i, c, l) * at(v, j, c, s)).sum()).collect();
                let delta: f64 = (0..s).map(|j| p[j] * dp[j]).sum();
                for j in 0..s {
                    let ds = p[j] * (dp[j] - delta);
                    for c in 0..d {
                        dv[(z * s + j) * d + c] += p[j] * at(d_o, i, c, l);
                        dq[(z * l + i) * d + c] += ds * at(k, j, c, s) * sc;
                        dk[(z * s + j) * d + c] += ds * at(q, i, c, l) * sc;
                    }
                }
            }
        }
        let f = |x: Vec<f64>| x.into_iter().map(|v| v as f32).collect();
        (f(dq), f(dk), f(dv))
    }

    /// Backward against the f64 reference, with one row chunk per head and with several (the
    /// partial dK / dV sums). Tolerance 2e-5 + 1e-4 |want| (f32 rounding of sums over <= 70 rows).
    #[test]
    fn backward_matches_naive_single_and_chunked() {
        let (l, s) = (37, 21);
        let mut mask: Vec<u32> = (0..l * s).map(|i| ((i * 7 + i / s) % 3 != 0) as u32).collect();
        mask[4 * s..5 * s].fill(0);
        for &(bh, l, s, d, masked) in &[(3, 37, 21, 8, true), (2, 37, 21, 5, true), (1, 70, 9, 16, false), (5, 9, 33, 32, false), (2, 37, 21, 12, false)] {
            let sh = AttnShape { bh, l, s, d };
            let m = masked.then(|| mask.clone());
            let (q, k, v, d_o) = (vals(bh * l * d, 11), vals(bh * s * d, 12), vals(bh * s * d, 13), vals(bh * l * d, 14));
            let mut o = vec![0f32; bh * l * d];
            attention(&sh, &q, &k, &v, m.as_deref(), &mut o);
            let (wq, wk, wv) = naive_backward(&sh, &q, &k, &v, m.as_deref(), &d_o);
            for (want_chunks, fast) in [(1, true), (3, true), (64, true), (1, false), (3, false)] {
                let (mut dq, mut dk, mut dv) = (vec![f32::NAN; q.len()], vec![f32::NAN; k.len()], vec![f32::NAN; v.len()]);
                backward_chunked(&sh, &q, &k, &v, m.as_deref(), &o, &d_o, &mut dq, &mut dk, &mut dv, want_chunks, fast);
                for (name, got, want) in [("dq", &dq, &wq), ("dk", &dk, &wk), ("dv", &dv, &wv)] {
                    for (i, (x, y)) in got.iter().zip(want.iter()).enumerate() {
                        assert!((x - y).abs() <= 2e-5 + 1e-4 * y.abs(), "{sh:?} chunks {want_chunks} fast {fast} {name}[{i}]: {x} vs {y}");
                    }
                }
            }
            if masked {
                let (mut dq, mut dk, mut dv) = (vec![0f32; q.len()], vec![0f32; k.len()], vec![0f32; v.len()]);
                attention_backward(&sh, &q, &k, &v, m.as_deref(), &o, &d_o, &mut dq, &mut dk, &mut dv);
                assert!(dq[4 * d..5 * d].iter().all(|&x| x == 0.0), "fully masked row 4 gets no dq");
            }
        }
    }

    #[test]
    fn empty_keys_give_zeros() {
        let sh = AttnShape { bh: 2, l: 3, s: 0, d: 4 };
        let mut out = vec![f32::NAN; 24];
        attention(&sh, &vals(24, 1), &[], &[], None, &mut out);
        assert_eq!(out, vec![0.0; 24]);
    }
}
