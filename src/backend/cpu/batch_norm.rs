//! Batch normalisation on the CPU over `[b, c, s]` data (s = H*W, or 1 for `[B, C]`).
//! GPU twin: `shaders/batch_norm.wgsl` (a per-channel reduction, then a normalise pass).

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
    let mut y = vec![0f32; b * c * s];
    if y.is_empty() {
        return y;
    }
    y.par_chunks_mut(s).zip(x.par_chunks(s)).enumerate().with_min_len((1 << 14) / s.max(1) + 1).for_each(
        |(plane, (yo, xi))| {
            let ch = plane % c;
            let (a, d) = (scale[ch], shift[ch]);
            for (o, &v) in yo.iter_mut().zip(xi) {
                *o = v * a + d;
            }
        },
    );
    y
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
    fn inference_uses_given_stats_and_eps() {
        let x = [4.0, 0.0];
        let y = normalize(&x, (1, 2, 1), &[2.0, 1.0], &[3.0, 0.0], None, None, 1.0);
        assert_eq!(y, vec![1.0, -1.0]);
    }
}
