//! CPU AdaLN modulation and the gated residual, rows in parallel (the DiT block's two fused
//! elementwise stages; semantics on `ops::adaln`).

use super::alloc::{assume_init, uninit_output, zeroed_output, NT_MIN_ELEMS};
use super::layer_norm::{row_stats, staged};
use rayon::prelude::*;

/// Elements per rayon task.
const TASK_ELEMS: usize = 1 << 14;

// Row loops are plain `for` loops: closures would not inherit the AVX2 of the wrappers below.
#[inline(always)]
fn adaln_chunk(x: &[f32], y: &mut [f32], first_row: usize, l: usize, d: usize, shift: &[f32], scale: &[f32], eps: f32) {
    for (k, (xr, yr)) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)).enumerate() {
        let bd = ((first_row + k) / l) * d;
        let (c, m, var) = row_stats(xr);
        let rstd = 1.0 / (var + eps).sqrt();
        for (((o, &v), &sc), &sh) in yr.iter_mut().zip(xr).zip(&scale[bd..bd + d]).zip(&shift[bd..bd + d]) {
            *o = ((v - c) - m) * rstd * (1.0 + sc) + sh;
        }
    }
}

#[inline(always)]
fn gated_chunk(x: &[f32], y: &[f32], out: &mut [f32], first_row: usize, l: usize, d: usize, gate: &[f32]) {
    for (k, ((xr, yr), or)) in x.chunks_exact(d).zip(y.chunks_exact(d)).zip(out.chunks_exact_mut(d)).enumerate() {
        let bd = ((first_row + k) / l) * d;
        for (((o, &xv), &yv), &g) in or.iter_mut().zip(xr).zip(yr).zip(&gate[bd..bd + d]) {
            *o = xv + g * yv;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn adaln_chunk_avx2(x: &[f32], y: &mut [f32], r0: usize, l: usize, d: usize, sh: &[f32], sc: &[f32], eps: f32) {
    adaln_chunk(x, y, r0, l, d, sh, sc, eps)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gated_chunk_avx2(x: &[f32], y: &[f32], out: &mut [f32], r0: usize, l: usize, d: usize, gate: &[f32]) {
    gated_chunk(x, y, out, r0, l, d, gate)
}

/// `LN(x) * (1 + scale[b]) + shift[b]` for `x` `[B, L, D]` and `shift`, `scale` `[B, D]`; the
/// layer norm has no affine part and the biased variance (statistics as `cpu::layer_norm`).
pub fn adaln(x: &[f32], l: usize, d: usize, shift: &[f32], scale: &[f32], eps: f32) -> Vec<f32> {
    let mut y = zeroed_output(x.len());
    if d == 0 || l == 0 || x.is_empty() {
        return y;
    }
    let nt = x.len() >= NT_MIN_ELEMS;
    let rows_per_task = (TASK_ELEMS / d).max(1);
    let avx2 = super::has_avx2_fma();
    y.par_chunks_mut(rows_per_task * d).zip(x.par_chunks(rows_per_task * d)).enumerate().for_each(|(t, (yc, xc))| {
        let r0 = t * rows_per_task;
        staged(yc, nt, |yc| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the features the function is compiled for were detected at run time.
                return unsafe { adaln_chunk_avx2(xc, yc, r0, l, d, shift, scale, eps) };
            }
            let _ = avx2;
            adaln_chunk(xc, yc, r0, l, d, shift, scale, eps)
        })
    });
    y
}

/// `x + gate[b] * y` for `x`, `y` `[B, L, D]` and `gate` `[B, D]`.
pub fn gated_residual(x: &[f32], y: &[f32], l: usize, d: usize, gate: &[f32]) -> Vec<f32> {
    let mut out = zeroed_output(x.len());
    if d == 0 || l == 0 || x.is_empty() {
        return out;
    }
    let nt = x.len() >= NT_MIN_ELEMS;
    let rows_per_task = (TASK_ELEMS / d).max(1);
    let avx2 = super::has_avx2_fma();
    let n = rows_per_task * d;
    out.par_chunks_mut(n).zip(x.par_chunks(n).zip(y.par_chunks(n))).enumerate().for_each(|(t, (oc, (xc, yc)))| {
        let r0 = t * rows_per_task;
        staged(oc, nt, |oc| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: the features the function is compiled for were detected at run time.
                return unsafe { gated_chunk_avx2(xc, yc, oc, r0, l, d, gate) };
            }
            let _ = avx2;
            gated_chunk(xc, yc, oc, r0, l, d, gate)
        })
    });
    out
}

/// Backward of [`adaln`] from `x` and the output gradient `gy` (`[B, L, D]`): `(dx, dshift,
/// dscale)` with `dshift[b] = sum_L gy`, `dscale[b] = sum_L gy xhat` (`[B, D]`) and `dx` the layer
/// norm backward of `g = gy (1 + scale[b])`. One fused pass per sample (see
/// `layer_norm::rows_backward_fast`); samples in parallel.
pub fn backward(x: &[f32], gy: &[f32], l: usize, d: usize, scale: &[f32], eps: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut dshift = vec![0f32; scale.len()];
    let mut dscale = vec![0f32; scale.len()];
    if d == 0 || l == 0 || x.is_empty() {
        return (vec![0f32; x.len()], dshift, dscale);
    }
    let n = l * d;
    assert!(gy.len() == x.len() && x.len() == scale.len() / d * n, "adaln backward: x, gy [B, L, D] and scale [B, D] disagree");
    let mut dx = uninit_output(x.len());
    dx.par_chunks_mut(n)
        .zip(x.par_chunks(n).zip(gy.par_chunks(n)))
        .zip(dshift.par_chunks_mut(d).zip(dscale.par_chunks_mut(d)))
        .enumerate()
        .for_each(|(bi, ((o, (xs, gs)), (dsh, dsc)))| {
            let w: Vec<f32> = scale[bi * d..(bi + 1) * d].iter().map(|&v| 1.0 + v).collect();
            super::layer_norm::rows_backward_fast(xs, gs, o, d, Some(&w), eps, false, dsc, dsh);
        });
    // SAFETY: the per-sample chunks of dx, x and gy pair up one to one, and rows_backward_fast
    // writes every element of each.
    (unsafe { assume_init(dx) }, dshift, dscale)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adaln_hand_computed() {
        // B = 2, L = 1, D = 2: rows [0, 2] and [1, 5] normalise to [-1, 1] (eps 0)
        let x = [0., 2., 1., 5.];
        let shift = [10., 20., 0., 0.];
        let scale = [1., 0., -1., 2.];
        // batch 0: [-1 * 2 + 10, 1 * 1 + 20]; batch 1: [-1 * 0 + 0, 1 * 3 + 0]
        assert_eq!(adaln(&x, 1, 2, &shift, &scale, 0.0), vec![8., 21., 0., 3.]);
    }

    #[test]
    fn adaln_matches_f64_reference_with_tokens() {
        let (b, l, d) = (3usize, 5usize, 300usize);
        let x: Vec<f32> = (0..b * l * d).map(|i| ((i * 7919 % 1013) as f32 / 101.3) - 5.0 + (i / d) as f32 * 100.0).collect();
        let shift: Vec<f32> = (0..b * d).map(|i| (i % 17) as f32 * 0.1).collect();
        let scale: Vec<f32> = (0..b * d).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect();
        let y = adaln(&x, l, d, &shift, &scale, 1e-6);
        for r in 0..b * l {
            let row = &x[r * d..(r + 1) * d];
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            let bb = r / l;
            for j in 0..d {
                let want = (row[j] as f64 - mean) / (var + 1e-6).sqrt() * (1.0 + scale[bb * d + j] as f64) + shift[bb * d + j] as f64;
                assert!((y[r * d + j] as f64 - want).abs() < 1e-4, "row {r} col {j}: {} vs {want}", y[r * d + j]);
            }
        }
    }

    #[test]
    fn backward_matches_composition() {
        // dx against the layer norm backward of g = gy (1 + scale[b]); dshift, dscale against f64 sums.
        let (b, l, d) = (3usize, 4usize, 9usize);
        let x: Vec<f32> = (0..b * l * d).map(|i| ((i * 7919 % 1013) as f32 / 101.3) - 5.0).collect();
        let gy: Vec<f32> = (0..b * l * d).map(|i| ((i * 31 % 97) as f32 / 48.5) - 1.0).collect();
        let scale: Vec<f32> = (0..b * d).map(|i| (i % 13) as f32 * 0.05 - 0.3).collect();
        let (dx, dshift, dscale) = backward(&x, &gy, l, d, &scale, 1e-6);
        let g: Vec<f32> = gy.iter().enumerate().map(|(i, &v)| v * (1.0 + scale[(i / (l * d)) * d + i % d])).collect();
        let want = super::super::layer_norm::normalize_backward(&x, &g, d, 1e-6, false);
        for (i, (a, w)) in dx.iter().zip(&want).enumerate() {
            assert!((a - w).abs() <= 1e-4 * (1.0 + w.abs()), "dx[{i}] {a} vs {w}");
        }
        let xhat = super::super::layer_norm::normalize(&x, d, None, None, 1e-6, false);
        for bi in 0..b {
            for j in 0..d {
                let at = |t: usize| (bi * l + t) * d + j;
                let sh: f64 = (0..l).map(|t| gy[at(t)] as f64).sum();
                let sc: f64 = (0..l).map(|t| gy[at(t)] as f64 * xhat[at(t)] as f64).sum();
                assert!((dshift[bi * d + j] as f64 - sh).abs() < 1e-5, "dshift");
                assert!((dscale[bi * d + j] as f64 - sc).abs() < 1e-4, "dscale");
            }
        }
    }

    #[test]
    fn gated_residual_broadcasts_gate_over_tokens() {
        // B = 2, L = 2, D = 1
        let x = [1., 2., 3., 4.];
        let y = [10., 20., 30., 40.];
        assert_eq!(gated_residual(&x, &y, 2, 1, &[0.5, -1.0]), vec![6., 12., -27., -36.]);
    }
}
