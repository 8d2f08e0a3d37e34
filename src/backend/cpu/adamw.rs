//! Optimiser kernels on the CPU: the fused AdamW step and the EMA update.
//! GPU twin: `shaders/adamw.wgsl` (same formulas, same order of operations).

use crate::backend::desc::AdamWStep;
use rayon::prelude::*;

/// Elements per rayon task.
const PAR_CHUNK: usize = 1 << 14;

/// One AdamW step for one element: returns (p', m', v'); `scale` multiplies the gradient.
#[inline]
pub fn adamw_elem(h: &AdamWStep, scale: f32, p: f32, g: f32, m: f32, v: f32) -> (f32, f32, f32) {
    let g = g * scale;
    let m = h.beta1 * m + (1.0 - h.beta1) * g;
    let v = h.beta2 * v + (1.0 - h.beta2) * g * g;
    let p = p * (1.0 - h.lr * h.weight_decay);
    let denom = v.sqrt() / h.bias_correction2_sqrt + h.eps;
    (p - (h.lr / h.bias_correction1) * (m / denom), m, v)
}

/// The AdamW step over whole tensors: returns (p', m', v').
pub fn adamw(p: &[f32], g: &[f32], m: &[f32], v: &[f32], scale: f32, h: &AdamWStep) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = p.len();
    let (mut po, mut mo, mut vo) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    po.par_chunks_mut(PAR_CHUNK)
        .zip(mo.par_chunks_mut(PAR_CHUNK))
        .zip(vo.par_chunks_mut(PAR_CHUNK))
        .enumerate()
        .for_each(|(c, ((po, mo), vo))| {
            let base = c * PAR_CHUNK;
            for j in 0..po.len() {
                let i = base + j;
                (po[j], mo[j], vo[j]) = adamw_elem(h, scale, p[i], g[i], m[i], v[i]);
            }
        });
    (po, mo, vo)
}

/// shadow + (1 - decay) (p - shadow), elementwise (PyTorch's `shadow.lerp_(p, 1 - decay)`).
pub fn ema(shadow: &[f32], p: &[f32], decay: f32) -> Vec<f32> {
    let mut out = vec![0.0; p.len()];
    out.par_chunks_mut(PAR_CHUNK).enumerate().for_each(|(c, o)| {
        let base = c * PAR_CHUNK;
        for (j, o) in o.iter_mut().enumerate() {
            let s = shadow[base + j];
            *o = s + (1.0 - decay) * (p[base + j] - s);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_by_lr_times_sign() {
        // With bias correction, step 1 gives m_hat = g, v_hat = g^2, so p moves by lr * g/(|g|+eps).
        let h = AdamWStep::new(0.1, 0.9, 0.999, 1e-8, 0.0, 1);
        let (p, m, v) = adamw(&[1.0, 1.0], &[0.5, -2.0], &[0.0; 2], &[0.0; 2], 1.0, &h);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] - 1.1).abs() < 1e-6, "{p:?}");
        assert!((m[0] - 0.05).abs() < 1e-7 && (v[1] - 0.004).abs() < 1e-7, "{m:?} {v:?}");
    }

    #[test]
    fn matches_hand_computed_torch_adamw_steps() {
        // torch.optim.AdamW semantics by hand in f64 for 3 steps, lr 1e-2, wd 0.05, scale 0.5.
        let (lr, b1, b2, eps, wd) = (1e-2f64, 0.9f64, 0.999f64, 1e-8f64, 0.05f64);
        let grads = [0.3f64, -0.7, 1.1];
        let (mut p, mut m, mut v) = (0.8f64, 0.0f64, 0.0f64);
        let (mut pf, mut mf, mut vf) = (0.8f32, 0.0f32, 0.0f32);
        for (t, &g) in grads.iter().enumerate() {
            let t = t as i32 + 1;
            let g = g * 0.5;
            p *= 1.0 - lr * wd;
            m = b1 * m + (1.0 - b1) * g;
            v = b2 * v + (1.0 - b2) * g * g;
            let mh = m / (1.0 - b1.powi(t));
            let vh = v / (1.0 - b2.powi(t));
            p -= lr * mh / (vh.sqrt() + eps);
            let h = AdamWStep::new(lr as f32, b1 as f32, b2 as f32, eps as f32, wd as f32, t as u64);
            (pf, mf, vf) = adamw_elem(&h, 0.5, pf, grads[t as usize - 1] as f32, mf, vf);
        }
        assert!((pf as f64 - p).abs() < 1e-6, "p {pf} vs {p}");
        assert!((mf as f64 - m).abs() < 1e-7 && (vf as f64 - v).abs() < 1e-8);
    }

    #[test]
    fn ema_interpolates() {
        assert_eq!(ema(&[1.0, 0.0], &[3.0, 2.0], 0.75), vec![1.5, 0.5]);
    }
}
