//! Scaled dot-product attention on the CPU: per (batch, head) two GEMMs with a numerically stable
//! softmax between them, heads in parallel with rayon.
//! Files: `fused.rs` (the x86-64 register-blocked path), `softmax.rs` (the row softmax both
//! paths share), `backward.rs`. GPU twin: `shaders/attention.wgsl` (fused, online softmax; same masking rules).

mod backward;
#[cfg(target_arch = "x86_64")]
mod fused;
mod softmax;

pub use backward::attention_backward;

use super::matmul::sgemm_strided;
use crate::backend::desc::AttnShape;
use rayon::prelude::*;
use softmax::softmax_rows;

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
        if d % 8 == 0 && crate::backend::cpu::has_avx2_fma() {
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

#[cfg(test)]
mod tests {
    use super::*;
    use super::backward::backward_chunked;
    use super::softmax::exp_le0;

    fn vals(n: usize, seed: u32) -> Vec<f32> {
        crate::testutil::rand_vec(n, seed as u64, -1.0, 1.0)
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
