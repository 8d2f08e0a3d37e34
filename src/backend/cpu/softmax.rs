//! CPU softmax and log-softmax over the last axis (rows of length `d`), rows in parallel.
//!
//! `exp` is a branch-free polynomial ([`exp_fast`], relative error about 2e-7) so that the row
//! loops vectorise; libm's scalar `expf` would dominate the time otherwise.

use super::alloc::{zeroed_output, NT_MIN_ELEMS};
use super::layer_norm::staged;
use rayon::prelude::*;

/// Elements per rayon task.
const TASK_ELEMS: usize = 1 << 14;

/// `e^x` for f32 with relative error about 2e-7: Cody-Waite reduction `x = n ln2 + r` and a
/// degree-6 polynomial in `r` (Cephes' `expf` coefficients). Written without branches or libm
/// calls so loops over it vectorise; `x < -87.3` gives 0 (so `-inf` gives exactly 0), `x > 88.7`
/// gives `inf`, NaN gives NaN.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer in the low bits
    let xc = x.clamp(-87.4, 88.8);
    let t = xc * LOG2E + MAGIC;
    let n_bits = t.to_bits().wrapping_sub(MAGIC.to_bits()); // round(x log2 e) as two's complement
    let n = t - MAGIC;
    let r = (xc - n * C1) - n * C2;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let e = p * r * r + r + 1.0;
    // 2^n split in two factors so that n = 128 (x near 88.7) does not overflow the exponent field
    // (wrapping: for NaN input the bits are garbage, and the result is NaN anyway)
    let half = (n_bits as i32) >> 1;
    let s1 = f32::from_bits((half.wrapping_add(127) as u32) << 23);
    let s2 = f32::from_bits(((n_bits as i32).wrapping_sub(half).wrapping_add(127) as u32) << 23);
    let v = e * s1 * s2;
    if x < -87.3 {
        0.0
    } else if x > 88.7 {
        f32::INFINITY
    } else {
        v
    }
}

/// Largest element of a row (`-inf` for an empty row); NaN is skipped here and propagates
/// through the exponentials instead.
#[inline(always)]
fn row_max(r: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let chunks = r.chunks_exact(8);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] = if c[l] > acc[l] { c[l] } else { acc[l] };
        }
    }
    let mut m = acc.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
    for &v in rem {
        if v > m {
            m = v;
        }
    }
    m
}

/// Sum of a row in 8 f32 lanes.
#[inline(always)]
fn row_sum(r: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = r.chunks_exact(8);
    let rem = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] += c[l];
        }
    }
    acc.iter().sum::<f32>() + rem.iter().sum::<f32>()
}

#[inline(always)]
fn rows_generic(x: &[f32], y: &mut [f32], d: usize, log: bool) {
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let m = row_max(xr);
        // a plain element loop, so the loop vectoriser takes exp_fast whole
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = exp_fast(v - m);
        }
        let s = row_sum(yr);
        if log {
            let lse = m + s.ln();
            for (o, &v) in yr.iter_mut().zip(xr) {
                *o = v - lse;
            }
        } else {
            let inv = 1.0 / s;
            for o in yr.iter_mut() {
                *o *= inv;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(x: &[f32], y: &mut [f32], d: usize, log: bool) {
    rows_generic(x, y, d, log)
}

fn rows(x: &[f32], y: &mut [f32], d: usize, log: bool) {
    #[cfg(target_arch = "x86_64")]
    if crate::backend::cpu::has_avx2_fma() {
        // SAFETY: the features the function is compiled for were detected at run time.
        return unsafe { rows_avx2(x, y, d, log) };
    }
    rows_generic(x, y, d, log)
}

/// Softmax (or log-softmax when `log`) of each row of length `d`: `exp(x - max) / sum`, or
/// `x - max - ln(sum)`. A row of all `-inf` gives NaN (as PyTorch does); NaN in a row spreads
/// over that row.
pub fn softmax(x: &[f32], d: usize, log: bool) -> Vec<f32> {
    let mut y = zeroed_output(x.len());
    if d == 0 || x.is_empty() {
        return y;
    }
    let nt = x.len() >= NT_MIN_ELEMS;
    let rows_per_task = (TASK_ELEMS / d).max(1);
    y.par_chunks_mut(rows_per_task * d)
        .zip(x.par_chunks(rows_per_task * d))
        .for_each(|(yc, xc)| staged(yc, nt, |yc| rows(xc, yc, d, log)));
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    fn softmax_ref(x: &[f32], d: usize, log: bool) -> Vec<f64> {
        let mut out = Vec::new();
        for r in x.chunks(d) {
            let m = r.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
            let s: f64 = r.iter().map(|&v| (v as f64 - m).exp()).sum();
            out.extend(r.iter().map(|&v| if log { v as f64 - m - s.ln() } else { (v as f64 - m).exp() / s }));
        }
        out
    }

    #[test]
    fn exp_fast_matches_libm() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.5 {
            let want = (x as f64).exp();
            let rel = ((exp_fast(x) as f64 - want) / want).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert_eq!(exp_fast(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_fast(-100.0), 0.0);
        assert_eq!(exp_fast(0.0), 1.0);
        assert_eq!(exp_fast(100.0), f32::INFINITY);
        assert!(exp_fast(f32::NAN).is_nan());
    }

    #[test]
    fn hand_computed_row() {
        // softmax([0, ln 2, ln 3]) = [1/6, 2/6, 3/6]
        let x = [0.0, 2f32.ln(), 3f32.ln()];
        let y = softmax(&x, 3, false);
        for (g, w) in y.iter().zip([1.0 / 6.0, 2.0 / 6.0, 0.5]) {
            assert!((g - w).abs() < 1e-6, "{g} vs {w}");
        }
        // shift invariance: a huge offset must not overflow
        let big = 1000.0f32 + 2f32.ln();
        let gap = (big - 1000.0) as f64; // the f32 gap, not ln 2 exactly
        let y2 = softmax(&[1000.0, big], 2, false);
        let w0 = 1.0 / (1.0 + gap.exp());
        assert!((y2[0] as f64 - w0).abs() < 1e-6 && (y2[1] as f64 - (1.0 - w0)).abs() < 1e-6, "{y2:?}");
        let l = softmax(&x, 3, true);
        assert!((l[2] - 0.5f32.ln()).abs() < 1e-6);
    }

    #[test]
    fn matches_f64_reference() {
        for &(rows, d) in &[(1, 1), (3, 7), (5, 128), (2, 300), (70, 33)] {
            let x: Vec<f32> = (0..rows * d).map(|i| ((i * 7919 % 1000) as f32 / 50.0) - 10.0).collect();
            for log in [false, true] {
                let got = softmax(&x, d, log);
                let want = softmax_ref(&x, d, log);
                for (g, w) in got.iter().zip(&want) {
                    assert!((*g as f64 - w).abs() <= 1e-6 + 1e-5 * w.abs(), "{rows}x{d} log {log}: {g} vs {w}");
                }
            }
        }
        // masked entries (-inf) get exactly 0; a fully masked row is NaN
        let y = softmax(&[0.0, f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY], 2, false);
        assert_eq!(&y[..2], &[1.0, 0.0]);
        assert!(y[2].is_nan() && y[3].is_nan());
    }
}

/// Backward of [`softmax`] over rows of length `d`, from the forward output `y` and the upstream
/// gradient `dy`: `y * (dy - sum(dy * y))`, or for log-softmax `dy - exp(y) * sum(dy)` (twin of
/// `softmax_backward_rows` in `shaders/softmax_backward.wgsl`). Row sums accumulate in f64.
pub fn softmax_backward(y: &[f32], dy: &[f32], d: usize, log: bool) -> Vec<f32> {
    let mut dx = vec![0f32; y.len()];
    if d == 0 || y.is_empty() {
        return dx;
    }
    let chunk = (TASK_ELEMS / d).max(1) * d;
    dx.par_chunks_mut(chunk).zip(y.par_chunks(chunk)).zip(dy.par_chunks(chunk)).for_each(|((dxc, yc), gc)| {
        for ((dxr, yr), gr) in dxc.chunks_exact_mut(d).zip(yc.chunks_exact(d)).zip(gc.chunks_exact(d)) {
            if log {
                let s = gr.iter().map(|&g| g as f64).sum::<f64>() as f32;
                for ((o, &yj), &gj) in dxr.iter_mut().zip(yr).zip(gr) {
                    *o = gj - yj.exp() * s;
                }
            } else {
                let s = gr.iter().zip(yr).map(|(&g, &y)| g as f64 * y as f64).sum::<f64>() as f32;
                for ((o, &yj), &gj) in dxr.iter_mut().zip(yr).zip(gr) {
                    *o = yj * (gj - s);
                }
            }
        }
    });
    dx
}
