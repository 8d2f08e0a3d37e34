//! Group normalisation on the CPU over `[b, c, s]` data (s = the product of the trailing axes).
//! GPU twin: `shaders/group_norm.wgsl` (one reduction per (sample, group), then a normalise pass).

use super::batch_norm::blocked_sum;
use rayon::prelude::*;

/// Per (sample, group): mean and variance (biased) over its `c / groups` channels and all of `s`,
/// then `y = (x - mean) / sqrt(var + eps) * weight[c] + bias[c]`.
pub fn group_norm(
    x: &[f32],
    (b, c, s): (usize, usize, usize),
    groups: usize,
    weight: Option<&[f32]>,
    bias: Option<&[f32]>,
    eps: f32,
) -> Vec<f32> {
    let cpg = c / groups;
    let len = cpg * s;
    let mut y = vec![0f32; b * c * s];
    if y.is_empty() {
        return y;
    }
    // A group's channels are contiguous in NCHW, so each (sample, group) is one slice.
    y.par_chunks_mut(len).zip(x.par_chunks(len)).enumerate().for_each(|(bg, (yo, xi))| {
        let g = bg % groups;
        let n = len as f64;
        let mean = blocked_sum(xi, |v| v) / n;
        let m = mean as f32;
        let var = blocked_sum(xi, |v| (v - m) * (v - m)) / n;
        let rstd = 1.0 / (var + eps as f64).sqrt();
        for (cl, (yc, xc)) in yo.chunks_mut(s).zip(xi.chunks(s)).enumerate() {
            let ch = g * cpg + cl;
            let a = (rstd * weight.map_or(1.0, |w| w[ch] as f64)) as f32;
            let d = (bias.map_or(0.0, |v| v[ch] as f64) - mean * a as f64) as f32;
            for (o, &v) in yc.iter_mut().zip(xc) {
                *o = v * a + d;
            }
        }
    });
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_groups_hand_computed() {
        // b=1, c=4, s=1, groups=2: group 0 = (1, 3) -> mean 2, var 1; group 1 = (10, 14) -> mean 12, var 4.
        let x = [1.0, 3.0, 10.0, 14.0];
        let y = group_norm(&x, (1, 4, 1), 2, None, None, 0.0);
        assert_eq!(y, vec![-1.0, 1.0, -1.0, 1.0]);
        let y = group_norm(&x, (1, 4, 1), 2, Some(&[1.0, 2.0, 3.0, 4.0]), Some(&[0.0, 0.0, 1.0, 1.0]), 0.0);
        assert_eq!(y, vec![-1.0, 2.0, -2.0, 5.0]);
    }

    #[test]
    fn one_group_per_channel_is_instance_norm() {
        // b=2, c=1, s=4; each sample normalised on its own; eps enters under the root.
        let x = [0.0, 0.0, 2.0, 2.0, 5.0, 5.0, 7.0, 7.0];
        let y = group_norm(&x, (2, 1, 4), 1, None, None, 0.0);
        assert_eq!(y, vec![-1.0, -1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0]);
        let y = group_norm(&x, (1, 2, 4), 1, None, None, 3.0);
        // one group over all 8 values, against a two-pass mean / variance computed here
        let mean = x.iter().sum::<f32>() / 8.0;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 8.0;
        let r = 1.0 / (var + 3.0).sqrt();
        for (g, v) in y.iter().zip(x) {
            assert!((g - (v - mean) * r).abs() < 1e-6, "{g}");
        }
    }
}
