//! The CPU backend's single-precision GEMM, `C = alpha A B + beta C` over strided operands: the
//! one product under matmul, conv2d (im2col, Winograd, the weight gradients) and attention.
//!
//! On x86-64 with AVX2 and FMA it is this file's own BLIS-style GEMM: a 6 x 16 register-blocked
//! micro-kernel (12 of the 16 ymm registers hold C, two a row of B, one a broadcast of A) over
//! panels of B packed 16 columns wide and `KC` deep, and A either packed in 6-row panels or, when
//! few column panels would reuse it, read in place. Depth blocks of [`KC`] run in order and
//! each micro-tile sums its depth in order, so every element's summation order is a function of
//! `k` alone: the result is bit-identical whatever the thread count or the split. Large products
//! are split over rayon in row blocks (and column ranges when the rows are too few), so a GEMM
//! called inside a rayon task shares the pool instead of oversubscribing the cores.
//! Elsewhere (no AVX2/FMA, other architectures), or with `FPV_SGEMM=matrixmultiply` in the
//! environment, it is `matrixmultiply::sgemm`.
//!
//! Measured on the 2-vCPU AMD EPYC (Zen 2) VM on the policy's shapes (BENCHMARKS.md, "Own
//! GEMM"): 71-81 GFLOP/s on one core against matrixmultiply's 55-63, and 1.15-3.5x its speed on
//! two (the largest gains where it packed operands a few columns would reuse).
// Everything but `sgemm` serves the x86-64 kernel; elsewhere it is matrixmultiply.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

/// Rows of a micro-tile.
const MR: usize = 6;
/// Columns of a micro-tile (two 8-lane vectors).
const NR: usize = 16;
/// Depth of a packed block: a 16-column panel of B is 16 KiB, half of the L1 data cache.
const KC: usize = 256;
/// Largest row block (A's packed block: 120 x 256 floats = 120 KiB, within the 512 KiB L2).
const MC: usize = 120;
/// Largest column block (B's packed block: 256 x 2048 floats = 2 MiB of the shared L3).
const NC: usize = 2048;
/// `m*k + k*n` from which a product may be split over rayon (matrixmultiply's own rule for two
/// threads, which the callers' blockings in conv2d were tuned around: below it, a product stays
/// on the calling thread).
const PAR_MIN: usize = 1 << 15;
/// Multiply-adds from which a product is split over rayon: below about 2M the fork and join cost
/// more than the second core gives (76 x 256 x 64: 61 GFLOP/s on one thread, 52 on two).
const PAR_MIN_FMA: usize = 1 << 21;
/// Column panels a row block must feed for A to be packed; with fewer, A is read in place.
const PACK_A_MIN_PANELS: usize = 4;

/// `C = alpha * A B + beta * C` for `m x k` A at `a` (element (i, p) at `a + i*rsa + p*csa`),
/// `k x n` B likewise with `rsb, csb`, and `m x n` C with `rsc, csc`. With `beta == 0`, C is
/// only written (it may hold NaN or be uninitialised), as in BLAS and matrixmultiply.
///
/// # Safety
/// Every element the strides address must be in bounds of its allocation; C must be valid for
/// writes (and reads when `beta != 0`) and must not overlap A or B; strides are non-negative.
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    csc: isize,
) {
    // SAFETY: the caller's contract; no bias.
    unsafe { sgemm_bias(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc, std::ptr::null()) }
}

/// [`sgemm`] plus a bias row: `C = alpha A B + beta C + bias[j]` for every row, the bias added
/// in the micro-kernel's store (a Linear's forward no longer fills C with bias rows first and
/// reads them back). With `beta == 0` the result is `alpha A B + bias` rounded once, the same
/// bits as adding `A B` onto bias rows with `alpha = beta = 1`. A null `bias` is [`sgemm`].
///
/// # Safety
/// As [`sgemm`]; a non-null `bias` must address `n` floats.
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm_bias(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    csc: isize,
    bias: *const f32,
) {
    #[cfg(target_arch = "x86_64")]
    if own_kernel() && rsa >= 0 && csa >= 0 && rsb >= 0 && csb >= 0 && rsc >= 0 && csc >= 0 {
        let g = Operands { a: Ptr(a as *mut f32), rsa: rsa as usize, csa: csa as usize, b: Ptr(b as *mut f32), rsb: rsb as usize, csb: csb as usize, c: Ptr(c), rsc: rsc as usize, csc: csc as usize, bias: Ptr(bias as *mut f32) };
        // SAFETY: AVX2 and FMA are present; the caller's contract covers the operands.
        unsafe { avx2::gemm(m, k, n, alpha, beta, &g) };
        return;
    }
    let mut beta = beta;
    if !bias.is_null() {
        // matrixmultiply has no bias: C = beta C + bias first, then accumulate onto it.
        for i in 0..m {
            for j in 0..n {
                // SAFETY: the caller's contract covers C's m x n elements and bias's n.
                unsafe {
                    let p = c.offset(i as isize * rsc + j as isize * csc);
                    *p = if beta == 0.0 { *bias.add(j) } else { beta * *p + *bias.add(j) };
                }
            }
        }
        beta = 1.0;
    }
    // SAFETY: the same contract as matrixmultiply's.
    unsafe { matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc) }
}

/// Whether [`sgemm`] runs its own kernel: AVX2 and FMA present and `FPV_SGEMM` not set to
/// `matrixmultiply` (the previous GEMM, kept for A/B timings and as a fallback).
fn own_kernel() -> bool {
    static OWN: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OWN.get_or_init(|| super::has_avx2_fma() && std::env::var("FPV_SGEMM").map_or(true, |v| v != "matrixmultiply"))
}

/// A raw pointer that rayon tasks may share: the tasks write disjoint tiles of C and only read
/// A and B.
#[derive(Clone, Copy)]
struct Ptr(*mut f32);
// SAFETY: see the type's doc; every task's writes are to tiles no other task touches.
unsafe impl Send for Ptr {}
unsafe impl Sync for Ptr {}

#[derive(Clone, Copy)]
struct Operands {
    a: Ptr,
    rsa: usize,
    csa: usize,
    b: Ptr,
    rsb: usize,
    csb: usize,
    c: Ptr,
    rsc: usize,
    csc: usize,
    /// `n` floats added to every row of C, or null.
    bias: Ptr,
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use rayon::prelude::*;
    use std::arch::x86_64::*;

    /// Packs rows `i0..i0+mr` (mr <= MR), depth `p0..p0+kc` of A into `MR`-row panels
    /// (`dst[p*MR + i]`), zero rows below `mr`.
    unsafe fn pack_a(g: &Operands, i0: usize, mr: usize, p0: usize, kc: usize, dst: &mut [f32]) {
        let a = g.a.0 as *const f32;
        if mr < MR {
            dst[..kc * MR].fill(0.0);
        }
        if g.rsa == 1 && g.csa != 1 {
            // A transposed: the panel's rows are contiguous at each depth.
            for p in 0..kc {
                let src = a.add(i0 + (p0 + p) * g.csa);
                for i in 0..mr {
                    *dst.get_unchecked_mut(p * MR + i) = *src.add(i);
                }
            }
            return;
        }
        for i in 0..mr {
            let row = a.add((i0 + i) * g.rsa + p0 * g.csa);
            for p in 0..kc {
                *dst.get_unchecked_mut(p * MR + i) = *row.add(p * g.csa);
            }
        }
    }

    /// Packs depth `p0..p0+kc`, columns `j0..j0+nr` (nr <= NR) of B into one `NR`-wide panel
    /// (`dst[p*NR + j]`), zero columns right of `nr`.
    unsafe fn pack_b(g: &Operands, p0: usize, kc: usize, j0: usize, nr: usize, dst: &mut [f32]) {
        let b = g.b.0 as *const f32;
        if g.csb == 1 && nr == NR {
            for p in 0..kc {
                let src = b.add((p0 + p) * g.rsb + j0);
                std::ptr::copy_nonoverlapping(src, dst.as_mut_ptr().add(p * NR), NR);
            }
            return;
        }
        if nr < NR {
            dst[..kc * NR].fill(0.0);
        }
        for j in 0..nr {
            let col = b.add(p0 * g.rsb + (j0 + j) * g.csb);
            for p in 0..kc {
                *dst.get_unchecked_mut(p * NR + j) = *col.add(p * g.rsb);
            }
        }
    }

    /// The 6 x 16 micro-tile: `acc = sum over p < kc of A[i, p] * Bp[p, j]` with A's element
    /// (i, p) at `a + i*ars + p*acs` (six rows always readable) and the packed panel `bp`; then
    /// `C = alpha acc + beta C` (C only written when `beta == 0`), plus `bias[j]` when `bias` is
    /// not null (it points at the tile's first column), for the `mr x nr` valid part.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn kernel(kc: usize, a: *const f32, ars: usize, acs: usize, bp: *const f32, c: *mut f32, rsc: usize, csc: usize, mr: usize, nr: usize, alpha: f32, beta: f32, bias: *const f32) {
        let (a0, a1, a2, a3, a4, a5) = (a, a.add(ars), a.add(2 * ars), a.add(3 * ars), a.add(4 * ars), a.add(5 * ars));
        let z = _mm256_setzero_ps();
        let (mut c00, mut c01, mut c10, mut c11, mut c20, mut c21) = (z, z, z, z, z, z);
        let (mut c30, mut c31, mut c40, mut c41, mut c50, mut c51) = (z, z, z, z, z, z);
        let mut off = 0;
        for p in 0..kc {
            let b0 = _mm256_loadu_ps(bp.add(p * NR));
            let b1 = _mm256_loadu_ps(bp.add(p * NR + 8));
            let x = _mm256_broadcast_ss(&*a0.add(off));
            c00 = _mm256_fmadd_ps(x, b0, c00);
            c01 = _mm256_fmadd_ps(x, b1, c01);
            let x = _mm256_broadcast_ss(&*a1.add(off));
            c10 = _mm256_fmadd_ps(x, b0, c10);
            c11 = _mm256_fmadd_ps(x, b1, c11);
            let x = _mm256_broadcast_ss(&*a2.add(off));
            c20 = _mm256_fmadd_ps(x, b0, c20);
            c21 = _mm256_fmadd_ps(x, b1, c21);
            let x = _mm256_broadcast_ss(&*a3.add(off));
            c30 = _mm256_fmadd_ps(x, b0, c30);
            c31 = _mm256_fmadd_ps(x, b1, c31);
            let x = _mm256_broadcast_ss(&*a4.add(off));
            c40 = _mm256_fmadd_ps(x, b0, c40);
            c41 = _mm256_fmadd_ps(x, b1, c41);
            let x = _mm256_broadcast_ss(&*a5.add(off));
            c50 = _mm256_fmadd_ps(x, b0, c50);
            c51 = _mm256_fmadd_ps(x, b1, c51);
            off += acs;
        }
        let rows = [[c00, c01], [c10, c11], [c20, c21], [c30, c31], [c40, c41], [c50, c51]];
        let va = _mm256_set1_ps(alpha);
        if nr == NR && csc == 1 {
            let vb = _mm256_set1_ps(beta);
            let bv = if bias.is_null() { [z, z] } else { [_mm256_loadu_ps(bias), _mm256_loadu_ps(bias.add(8))] };
            for (i, r) in rows.iter().enumerate().take(mr) {
                let dst = c.add(i * rsc);
                for (h, &v) in r.iter().enumerate() {
                    let mut v = _mm256_mul_ps(va, v);
                    if beta != 0.0 {
                        v = _mm256_fmadd_ps(vb, _mm256_loadu_ps(dst.add(8 * h)), v);
                    }
                    if !bias.is_null() {
                        v = _mm256_add_ps(v, bv[h]);
                    }
                    _mm256_storeu_ps(dst.add(8 * h), v);
                }
            }
            return;
        }
        let mut tile = [0f32; MR * NR];
        for (i, r) in rows.iter().enumerate() {
            _mm256_storeu_ps(tile.as_mut_ptr().add(i * NR), _mm256_mul_ps(va, r[0]));
            _mm256_storeu_ps(tile.as_mut_ptr().add(i * NR + 8), _mm256_mul_ps(va, r[1]));
        }
        for i in 0..mr {
            for j in 0..nr {
                let dst = c.add(i * rsc + j * csc);
                let v = tile[i * NR + j];
                let v = if beta == 0.0 { v } else { beta.mul_add(*dst, v) };
                *dst = if bias.is_null() { v } else { v + *bias.add(j) };
            }
        }
    }

    /// One task: rows `i0..i1` and columns `j0..j1` of the product, over the whole depth in
    /// blocks of [`KC`] (in order, so each element's sum is the same whatever the split) and
    /// column blocks of at most [`NC`]; it packs the B panels it needs itself.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn task(g: &Operands, k: usize, i0: usize, i1: usize, j0: usize, j1: usize, alpha: f32, beta: f32) {
        let mut bpack = vec![0f32; KC.min(k) * NC.min(j1 - j0).div_ceil(NR) * NR];
        // One packed A panel at a time: each is used by every column panel right after it is
        // packed, so it stays in L1 (a slot per row panel wrote all of A's rows out again: 8 MB
        // for the point MLP's 32768-row products).
        let mut apack = vec![0f32; MR * KC.min(k)];
        let (a, c) = (g.a.0 as *const f32, g.c.0);
        let mut jc = j0;
        while jc < j1 {
            let nc = NC.min(j1 - jc);
            let panels = nc.div_ceil(NR);
            let pack_all = panels >= PACK_A_MIN_PANELS;
            let mut p0 = 0;
            while p0 < k {
                let kc = KC.min(k - p0);
                let blk_beta = if p0 == 0 { beta } else { 1.0 };
                for (q, dst) in bpack.chunks_mut(kc * NR).take(panels).enumerate() {
                    let j = jc + q * NR;
                    pack_b(g, p0, kc, j, NR.min(jc + nc - j), dst);
                }
                let mut i = i0;
                while i < i1 {
                    let mr = MR.min(i1 - i);
                    let slot = &mut apack[..MR * kc];
                    // A's rows: packed, or in place when all six rows exist (the edge panel is
                    // packed).
                    let (ap, ars, acs) = if pack_all || mr < MR {
                        pack_a(g, i, mr, p0, kc, slot);
                        (slot.as_ptr(), 1, MR)
                    } else {
                        (a.add(i * g.rsa + p0 * g.csa), g.rsa, g.csa)
                    };
                    for q in 0..panels {
                        let j = jc + q * NR;
                        // The bias joins the first depth block's store, once per element.
                        let bias = if p0 == 0 && !g.bias.0.is_null() { g.bias.0.add(j) as *const f32 } else { std::ptr::null() };
                        kernel(kc, ap, ars, acs, bpack.as_ptr().add(q * kc * NR), c.add(i * g.rsc + j * g.csc), g.rsc, g.csc, mr, NR.min(jc + nc - j), alpha, blk_beta, bias);
                    }
                    i += mr;
                }
                p0 += kc;
            }
            jc += nc;
        }
    }

    /// Rows `i0..i1` of a product with `n <= 4` columns and A's rows contiguous: each output is a
    /// dot product of an A row with a column of B, held transposed in `bt` (4 rows of `k`, the
    /// ones past `n` zero), two A rows at a time in 8-lane partial sums (added lane by lane at the
    /// end, then the depth's tail past a multiple of 8). The 16-column panels of the blocked path
    /// would spend 3/4 of their work on padding here (the batch-1 late-stage convs, 2 x 2 maps).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn narrow_rows(g: &Operands, i0: usize, i1: usize, k: usize, n: usize, bt: &[f32], alpha: f32, beta: f32) {
        let k8 = k / 8 * 8;
        let hsum = |v: __m256| -> f32 {
            let mut l = [0f32; 8];
            _mm256_storeu_ps(l.as_mut_ptr(), v);
            ((l[0] + l[1]) + (l[2] + l[3])) + ((l[4] + l[5]) + (l[6] + l[7]))
        };
        let b = bt.as_ptr();
        let mut i = i0;
        while i < i1 {
            let two = i + 1 < i1;
            let r0 = (g.a.0 as *const f32).add(i * g.rsa);
            // A second row to pair with: the next one, or the same again (its result dropped).
            let r1 = if two { r0.add(g.rsa) } else { r0 };
            let z = _mm256_setzero_ps();
            let mut acc = [[z; 4]; 2];
            let mut p = 0;
            while p < k8 {
                let (x0, x1) = (_mm256_loadu_ps(r0.add(p)), _mm256_loadu_ps(r1.add(p)));
                for j in 0..4 {
                    let y = _mm256_loadu_ps(b.add(j * k + p));
                    acc[0][j] = _mm256_fmadd_ps(x0, y, acc[0][j]);
                    acc[1][j] = _mm256_fmadd_ps(x1, y, acc[1][j]);
                }
                p += 8;
            }
            for (h, row) in [r0, r1].into_iter().enumerate().take(if two { 2 } else { 1 }) {
                for j in 0..n {
                    let mut s = hsum(acc[h][j]);
                    for q in k8..k {
                        s = (*row.add(q)).mul_add(*b.add(j * k + q), s);
                    }
                    let dst = g.c.0.add((i + h) * g.rsc + j * g.csc);
                    let v = alpha * s;
                    let v = if beta == 0.0 { v } else { beta.mul_add(*dst, v) };
                    *dst = if g.bias.0.is_null() { v } else { v + *g.bias.0.add(j) };
                }
            }
            i += if two { 2 } else { 1 };
        }
    }

    /// The blocked product (AVX2 + FMA present).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gemm(m: usize, k: usize, n: usize, alpha: f32, beta: f32, g: &Operands) {
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 || alpha == 0.0 {
            for i in 0..m {
                for j in 0..n {
                    let p = g.c.0.add(i * g.rsc + j * g.csc);
                    let v = if beta == 0.0 { 0.0 } else { *p * beta };
                    *p = if g.bias.0.is_null() { v } else { v + *g.bias.0.add(j) };
                }
            }
            return;
        }
        let threads = rayon::current_num_threads();
        let par = threads > 1 && m * k + k * n >= PAR_MIN && m * k * n >= PAR_MIN_FMA;
        if n <= 4 && g.csa == 1 && k >= 8 {
            let mut bt = vec![0f32; 4 * k];
            let b = g.b.0 as *const f32;
            for j in 0..n {
                for p in 0..k {
                    bt[j * k + p] = *b.add(p * g.rsb + j * g.csb);
                }
            }
            if par {
                // Chunks of 16 rows (pairs stay whole): the split does not change any sum.
                (0..m.div_ceil(16)).into_par_iter().for_each(|t| {
                    // SAFETY: as the caller's; each chunk writes its own rows of C.
                    unsafe { narrow_rows(g, 16 * t, (16 * t + 16).min(m), k, n, &bt, alpha, beta) };
                });
            } else {
                narrow_rows(g, 0, m, k, n, &bt, alpha, beta);
            }
            return;
        }
        if !par {
            // Row blocks of at most MC rows, so that each packed A block stays in L2.
            let mut i0 = 0;
            while i0 < m {
                let i1 = (i0 + MC).min(m);
                task(g, k, i0, i1, 0, n, alpha, beta);
                i0 = i1;
            }
            return;
        }
        // Enough rows: row blocks of whole micro-tiles, a multiple of the thread count (balanced),
        // at most MC rows each. Few rows: one row block, and the column panels split over the
        // threads. One fork and join per product; each task walks the whole depth.
        let panels = n.div_ceil(NR);
        let (mc, col_split) = if m.div_ceil(MR) >= 2 * threads {
            let blocks = m.div_ceil(MC).div_ceil(threads) * threads;
            (m.div_ceil(blocks).div_ceil(MR) * MR, 1)
        } else {
            (m, threads.min(panels))
        };
        let row_blocks = m.div_ceil(mc);
        let per = panels.div_ceil(col_split) * NR;
        (0..row_blocks * col_split).into_par_iter().for_each(|t| {
            let (i0, j0) = (t / col_split * mc, t % col_split * per);
            if j0 < n {
                // SAFETY: as the caller's; each task writes its own tiles of C.
                unsafe { task(g, k, i0, (i0 + mc).min(m), j0, (j0 + per).min(n), alpha, beta) };
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f64 reference of `alpha A B + beta C` over the same strides (C's NaN ignored when beta 0).
    #[allow(clippy::too_many_arguments)]
    fn reference(m: usize, k: usize, n: usize, alpha: f32, a: &[f32], rsa: usize, csa: usize, b: &[f32], rsb: usize, csb: usize, beta: f32, c: &[f32], rsc: usize, csc: usize) -> Vec<f64> {
        let mut out = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k).map(|p| a[i * rsa + p * csa] as f64 * b[p * rsb + j * csb] as f64).sum();
                let c0 = if beta == 0.0 { 0.0 } else { beta as f64 * c[i * rsc + j * csc] as f64 };
                out[i * n + j] = alpha as f64 * s + c0;
            }
        }
        out
    }

    fn check(m: usize, k: usize, n: usize, ta: bool, tb: bool, csc: usize, alpha: f32, beta: f32) {
        let a = crate::testutil::rand_vec(m * k, (m * 31 + k) as u64, -1.0, 1.0);
        let b = crate::testutil::rand_vec(k * n, (n * 17 + k + 1) as u64, -1.0, 1.0);
        let (rsa, csa) = if ta { (1, m) } else { (k, 1) };
        let (rsb, csb) = if tb { (1, k) } else { (n, 1) };
        // C with a row stride larger than its width (and columns csc apart), NaN outside it and,
        // when beta is 0, inside it too.
        let rsc = n * csc + 3;
        let len = m * rsc;
        let mut c = crate::testutil::rand_vec(len, 7, -1.0, 1.0);
        if beta == 0.0 {
            c.iter_mut().for_each(|v| *v = f32::NAN);
        }
        let want = reference(m, k, n, alpha, &a, rsa, csa, &b, rsb, csb, beta, &c, rsc, csc);
        let before = c.clone();
        unsafe { sgemm(m, k, n, alpha, a.as_ptr(), rsa as isize, csa as isize, b.as_ptr(), rsb as isize, csb as isize, beta, c.as_mut_ptr(), rsc as isize, csc as isize) };
        for i in 0..m {
            for j in 0..n {
                let got = c[i * rsc + j * csc] as f64;
                let w = want[i * n + j];
                let tol = 1e-5 * (k as f64).sqrt() * (1.0 + w.abs()) + 1e-6;
                assert!((got - w).abs() <= tol, "m{m} k{k} n{n} ta{ta} tb{tb} csc{csc} alpha{alpha} beta{beta}: C[{i},{j}] = {got}, want {w}");
            }
        }
        // Nothing outside C's elements changed.
        for (idx, (x, y)) in c.iter().zip(&before).enumerate() {
            let (i, r) = (idx / rsc, idx % rsc);
            if !(r % csc == 0 && r / csc < n && i < m) {
                assert!(x.to_bits() == y.to_bits(), "m{m} k{k} n{n}: wrote outside C at {idx}");
            }
        }
    }

    #[test]
    fn matches_f64_on_edges_strides_and_betas() {
        for &(m, k, n) in &[(1, 1, 1), (5, 3, 7), (6, 16, 16), (7, 17, 17), (13, 300, 33), (1, 64, 384), (76, 256, 64), (128, 1152, 4), (9, 37, 3), (5, 8, 1), (3, 7, 2), (4, 1152, 128), (130, 520, 50)] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                check(m, k, n, ta, tb, 1, 1.0, 0.0);
            }
            check(m, k, n, false, false, 1, 0.5, 1.0);
            check(m, k, n, false, true, 2, -1.5, 0.25);
        }
    }

    #[test]
    fn bias_equals_accumulating_onto_bias_rows_bit_for_bit() {
        // sgemm_bias with beta 0 against the old way of a Linear's forward (C filled with bias
        // rows, then alpha = beta = 1), over the blocked path (edge tiles, depth past KC, column
        // strides), the narrow path (n <= 4), depth 0 and threaded sizes; and beta != 0 against f64.
        for &(m, k, n, ta, csc) in &[(5, 3, 7, false, 1), (7, 17, 17, true, 1), (13, 300, 33, false, 1), (6, 16, 16, false, 2), (9, 37, 3, false, 1), (4, 0, 5, false, 1), (268, 128, 512, false, 1), (700, 70, 40, true, 1), (1501, 1200, 4, false, 1)] {
            let a = crate::testutil::rand_vec(m * k, 11, -1.0, 1.0);
            let b = crate::testutil::rand_vec(k * n, 12, -1.0, 1.0);
            let bias = crate::testutil::rand_vec(n, 13, -1.0, 1.0);
            let (rsa, csa) = if ta { (1, m) } else { (k.max(1), 1) };
            let rsc = n * csc + 1;
            let mut want = vec![f32::NAN; m * rsc];
            for i in 0..m {
                for j in 0..n {
                    want[i * rsc + j * csc] = bias[j];
                }
            }
            let mut got = vec![f32::NAN; m * rsc];
            unsafe {
                sgemm(m, k, n, 1.0, a.as_ptr(), rsa as isize, csa as isize, b.as_ptr(), n as isize, 1, 1.0, want.as_mut_ptr(), rsc as isize, csc as isize);
                sgemm_bias(m, k, n, 1.0, a.as_ptr(), rsa as isize, csa as isize, b.as_ptr(), n as isize, 1, 0.0, got.as_mut_ptr(), rsc as isize, csc as isize, bias.as_ptr());
            }
            for i in 0..m {
                for j in 0..n {
                    let (x, y) = (got[i * rsc + j * csc], want[i * rsc + j * csc]);
                    assert!(x.to_bits() == y.to_bits(), "m{m} k{k} n{n} ta{ta} csc{csc}: C[{i},{j}] = {x} against {y}");
                }
            }
            // beta != 0 with a bias: alpha A B + beta C + bias.
            let c0 = crate::testutil::rand_vec(m * rsc, 14, -1.0, 1.0);
            let mut c = c0.clone();
            unsafe { sgemm_bias(m, k, n, -0.5, a.as_ptr(), rsa as isize, csa as isize, b.as_ptr(), n as isize, 1, 0.75, c.as_mut_ptr(), rsc as isize, csc as isize, bias.as_ptr()) };
            let r = reference(m, k, n, -0.5, &a, rsa, csa, &b, n, 1, 0.75, &c0, rsc, csc);
            for i in 0..m {
                for j in 0..n {
                    let (x, w) = (c[i * rsc + j * csc] as f64, r[i * n + j] + bias[j] as f64);
                    assert!((x - w).abs() <= 1e-5 * (k as f64 + 1.0).sqrt() * (1.0 + w.abs()) + 1e-6, "m{m} k{k} n{n} beta 0.75: C[{i},{j}] = {x}, want {w}");
                }
            }
        }
    }

    #[test]
    fn threaded_products_match_f64_and_one_thread_bit_for_bit() {
        // Sizes past PAR_MIN, with row counts that give one, several and uneven row blocks.
        for &(m, k, n) in &[(268, 128, 512), (8, 300, 2100), (700, 70, 40), (3, 4096, 100), (1501, 1200, 4)] {
            check(m, k, n, false, true, 1, 1.0, 0.0);
            check(m, k, n, true, false, 1, 1.0, 1.0);
            let a = crate::testutil::rand_vec(m * k, 1, -1.0, 1.0);
            let b = crate::testutil::rand_vec(k * n, 2, -1.0, 1.0);
            let run = |threads: usize| {
                let mut c = vec![0f32; m * n];
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                pool.install(|| unsafe { sgemm(m, k, n, 1.0, a.as_ptr(), k as isize, 1, b.as_ptr(), n as isize, 1, 0.0, c.as_mut_ptr(), n as isize, 1) });
                c
            };
            let one = run(1);
            for t in [2, 3, 5] {
                assert!(run(t).iter().zip(&one).all(|(x, y)| x.to_bits() == y.to_bits()), "m{m} k{k} n{n}: {t} threads differ from one");
            }
        }
    }
}
