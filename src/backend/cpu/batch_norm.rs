//! Batch normalisation on the CPU over `[b, c, s]` data (s = H*W, or 1 for `[B, C]`).
//! GPU twin: `shaders/batch_norm.wgsl` (a per-channel reduction, then a normalise pass).

use super::alloc::{assume_init, uninit_output};
use rayon::prelude::*;

/// `y = (x - mean[c]) / sqrt(var[c] + eps) * weight[c] + bias[c]` for `x` laid out `[b, c, s]`.
pub fn normalize(
    x: &[f32],
    (b, c, s): (usize, usize, usize),
    mean: &[f32],
    var: &[f32],
    weight: Option<&[f32]>,
    bias: Option<&[f32]>,
    eps: f32,
) -> Vec<f32> {
    // Folding into one scale and shift per channel makes the pass a single fused multiply-add.
    let scale: Vec<f32> =
        (0..c).map(|ch| weight.map_or(1.0, |w| w[ch]) / (var[ch] + eps).sqrt()).collect();
    let shift: Vec<f32> = (0..c).map(|ch| bias.map_or(0.0, |v| v[ch]) - mean[ch] * scale[ch]).collect();
    assert_eq!(x.len(), b * c * s, "batch_norm: x must hold b * c * s values");
    if b * c * s == 0 {
        return Vec::new();
    }
    let mut y = uninit_output(b * c * s);
    y.par_chunks_mut(s).zip(x.par_chunks(s)).enumerate().with_min_len((1 << 14) / s + 1).for_each(|(plane, (yo, xi))| {
        let ch = plane % c;
        let (a, d) = (scale[ch], shift[ch]);
        for (o, &v) in yo.iter_mut().zip(xi) {
            o.write(v * a + d);
        }
    });
    // SAFETY: the planes of y and x pair up one to one and every element of each is written.
    unsafe { assume_init(y) }
}

/// `sum f(v)` over `x`: 8 f32 lanes (vectorisable) over blocks of 512, block sums added in f64,
/// so the error stays that of a 64-term f32 sum however long `x` is.
#[inline]
pub fn blocked_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut total = 0f64;
    for block in x.chunks(512) {
        let mut lanes = [0f32; 8];
        let mut it = block.chunks_exact(8);
        for c in &mut it {
            for (l, &v) in lanes.iter_mut().zip(c) {
                *l += f(v);
            }
        }
        let tail: f32 = it.remainder().iter().map(|&v| f(v)).sum();
        total += lanes.iter().map(|&l| l as f64).sum::<f64>() + tail as f64;
    }
    total
}

/// Per-channel mean and biased variance over the batch and spatial axes (two passes: mean, then
/// mean squared deviation), for `x` laid out `[b, c, s]`.
pub fn stats(x: &[f32], (b, c, s): (usize, usize, usize)) -> (Vec<f32>, Vec<f32>) {
    let n = (b * s) as f64;
    let per: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = || (0..b).map(move |bi| &x[(bi * c + ch) * s..][..s]);
            let mean = planes().map(|p| blocked_sum(p, |v| v)).sum::<f64>() / n;
            let m = mean as f32;
            let sq: f64 = planes().map(|p| blocked_sum(p, |v| (v - m) * (v - m))).sum();
            (m, (sq / n) as f32)
        })
        .collect();
    per.into_iter().unzip()
}

/// `(sum dy, sum dy * (x - m))` over one plane: 8 f32 lanes over blocks of 512, blocks added
/// in f64 (the precision of [`blocked_sum`]).
#[inline]
fn plane_grad_sums(x: &[f32], dy: &[f32], m: f32) -> (f64, f64) {
    let (mut t1, mut t2) = (0f64, 0f64);
    for (xb, db) in x.chunks(512).zip(dy.chunks(512)) {
        let (mut l1, mut l2) = ([0f32; 8], [0f32; 8]);
        let (xc, dc) = (xb.chunks_exact(8), db.chunks_exact(8));
        let (xr, dr) = (xc.remainder(), dc.remainder());
        for (xv, dv) in xc.zip(dc) {
            for l in 0..8 {
                l1[l] += dv[l];
                l2[l] += dv[l] * (xv[l] - m);
            }
        }
        let (mut r1, mut r2) = (0f32, 0f32);
        for (&xv, &dv) in xr.iter().zip(dr) {
            r1 += dv;
            r2 += dv * (xv - m);
        }
        t1 += l1.iter().map(|&v| v as f64).sum::<f64>() + r1 as f64;
        t2 += l2.iter().map(|&v| v as f64).sum::<f64>() + r2 as f64;
    }
    (t1, t2)
}

/// The gradients of batch norm over `[b, c, s]` data normalised with the per-channel `mean` and
/// (biased) `var`: `(dx, dweight, dbias)` with `dbias = sum(dy)` and `dweight = sum(dy * xhat)`
/// over all axes but the channel, `xhat = (x - mean) rstd`, `rstd = 1 / sqrt(var + eps)`, and,
/// when `need_dx`, `dx = weight rstd (dy - mean(dy) - xhat mean(dy xhat))` if `train` (the
/// statistics are the batch's) or `dx = weight rstd dy` if not. Two passes over `x` and `dy`:
/// per-plane sums (in memory order, added per channel in batch order, so the result does not
/// depend on the thread count), then dx. GPU path: the same formulas composed from elementwise
/// ops in `ops::batch_norm`.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    x: &[f32],
    dy: &[f32],
    (b, c, s): (usize, usize, usize),
    mean: &[f32],
    var: &[f32],
    weight: Option<&[f32]>,
    eps: f32,
    train: bool,
    need_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    assert!(x.len() == b * c * s && dy.len() == x.len(), "batch_norm backward: x and dy must hold b * c * s values");
    let rstd: Vec<f32> = var.iter().map(|&v| 1.0 / (v + eps).sqrt()).collect();
    let mut dweight = vec![0f32; c];
    let mut dbias = vec![0f32; c];
    if b * c * s == 0 {
        return (need_dx.then(|| vec![0f32; b * c * s]), dweight, dbias);
    }
    let min_planes = (1 << 14) / s + 1;
    let sums: Vec<(f64, f64)> = x
        .par_chunks(s)
        .zip(dy.par_chunks(s))
        .enumerate()
        .with_min_len(min_planes)
        .map(|(plane, (xp, dp))| plane_grad_sums(xp, dp, mean[plane % c]))
        .collect();
    let n = (b * s) as f64;
    // Per channel: dx = a * (dy - mdy - (x - mean) * q), a = weight * rstd, q = rstd * mean(dy xhat).
    let mut coef = vec![(0f32, 0f32, 0f32); c];
    for ch in 0..c {
        let (sdy, sdxm) = (0..b).map(|bi| sums[bi * c + ch]).fold((0f64, 0f64), |a, v| (a.0 + v.0, a.1 + v.1));
        let r = rstd[ch];
        let sdyx = sdxm * r as f64;
        dbias[ch] = sdy as f32;
        dweight[ch] = sdyx as f32;
        let a = weight.map_or(1.0, |w| w[ch]) * r;
        coef[ch] = if train { (a, (sdy / n) as f32, r * (sdyx / n) as f32) } else { (a, 0.0, 0.0) };
    }
    if !need_dx {
        return (None, dweight, dbias);
    }
    let mut dx = uninit_output(b * c * s);
    dx.par_chunks_mut(s).zip(x.par_chunks(s).zip(dy.par_chunks(s))).enumerate().with_min_len(min_planes).for_each(
        |(plane, (o, (xp, dp)))| {
            let ch = plane % c;
            let (a, mdy, q) = coef[ch];
            let m = mean[ch];
            if train {
                for ((o, &xv), &dv) in o.iter_mut().zip(xp).zip(dp) {
                    o.write(a * ((dv - mdy) - (xv - m) * q));
                }
            } else {
                for (o, &dv) in o.iter_mut().zip(dp) {
                    o.write(a * dv);
                }
            }
        },
    );
    // SAFETY: the planes of dx, x and dy pair up one to one and every element of each is written.
    (Some(unsafe { assume_init(dx) }), dweight, dbias)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_and_normalize_hand_computed() {
        // b=2, c=2, s=2: channel 0 holds 1,2,5,6; channel 1 holds 3,4,7,8.
        let x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        let (mean, var) = stats(&x, (2, 2, 2));
        assert_eq!(mean, vec![3.5, 5.5]);
        // deviations -2.5 -1.5 1.5 2.5 -> (6.25 + 2.25) * 2 / 4 = 4.25 (biased)
        assert_eq!(var, vec![4.25, 4.25]);
        let y = normalize(&x, (2, 2, 2), &mean, &var, Some(&[2.0, 1.0]), Some(&[0.0, -1.0]), 0.0);
        let r = 1.0 / 4.25f32.sqrt();
        let want = [-2.5 * r * 2.0, -1.5 * r * 2.0, -2.5 * r - 1.0, -1.5 * r - 1.0, 1.5 * r * 2.0, 2.5 * r * 2.0, 1.5 * r - 1.0, 2.5 * r - 1.0];
        for (g, w) in y.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{g} vs {w}");
        }
    }

    #[test]
    fn backward_matches_f64_reference() {
        // b=3, c=2, s=5 (odd plane length: lane remainders), train and inference, with/without weight.
        let (b, c, s) = (3, 2, 5);
        let x: Vec<f32> = (0..b * c * s).map(|i| ((i * 37 % 17) as f32) * 0.3 - 2.0).collect();
        let dy: Vec<f32> = (0..b * c * s).map(|i| ((i * 11 % 13) as f32) * 0.2 - 1.1).collect();
        let (mean, var) = stats(&x, (b, c, s));
        let w = [1.5f32, -0.5];
        let eps = 1e-5;
        for train in [true, false] {
            for weight in [Some(&w[..]), None] {
                let (dx, dw, db) = backward(&x, &dy, (b, c, s), &mean, &var, weight, eps, train, true);
                let dx = dx.unwrap();
                let n = (b * s) as f64;
                for ch in 0..c {
                    let idx: Vec<usize> = (0..b).flat_map(|bi| (0..s).map(move |k| (bi * c + ch) * s + k)).collect();
                    let r = 1.0 / (var[ch] as f64 + eps as f64).sqrt();
                    let xh = |i: usize| (x[i] as f64 - mean[ch] as f64) * r;
                    let sdy: f64 = idx.iter().map(|&i| dy[i] as f64).sum();
                    let sdyx: f64 = idx.iter().map(|&i| dy[i] as f64 * xh(i)).sum();
                    assert!((db[ch] as f64 - sdy).abs() < 1e-5, "dbias {ch}");
                    assert!((dw[ch] as f64 - sdyx).abs() < 1e-4, "dweight {ch}");
                    let a = weight.map_or(1.0, |w| w[ch] as f64) * r;
                    for &i in &idx {
                        let want = if train { a * (dy[i] as f64 - sdy / n - xh(i) * sdyx / n) } else { a * dy[i] as f64 };
                        assert!((dx[i] as f64 - want).abs() < 1e-4, "dx[{i}] train {train}: {} vs {want}", dx[i]);
                    }
                }
                assert!(backward(&x, &dy, (b, c, s), &mean, &var, weight, eps, train, false).0.is_none());
            }
        }
    }

    #[test]
    fn inference_uses_given_stats_and_eps() {
        let x = [4.0, 0.0];
        let y = normalize(&x, (1, 2, 1), &[2.0, 1.0], &[3.0, 0.0], None, None, 1.0);
        assert_eq!(y, vec![1.0, -1.0]);
    }
}
