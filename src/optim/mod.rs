//! Optimisation: AdamW, global-norm gradient clipping, learning-rate schedules and an EMA of the
//! parameters. Every update runs on the parameters' device (fused kernels in `ops::adamw`) and
//! replaces each [`Param`](crate::nn::Param)'s tensor; nothing is read back to the host.

mod adamw;
mod checkpoint;
mod clip;
mod ema;
mod schedule;

pub use adamw::{AdamW, AdamWConfig, AdamWState};
pub use checkpoint::{load_optimizer, optimizer_bytes, optimizer_path, save_optimizer, OPTIM_FORMAT};
pub use clip::{clip_factor, clip_grad_norm, global_grad_norm};
pub use ema::Ema;
pub use schedule::LrSchedule;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::{backward, sum_to_shape};
    use crate::nn::Param;
    use crate::ops::elementwise as ew;
    use crate::{Device, Tensor};

    fn t(v: Vec<f32>) -> Tensor {
        let n = v.len();
        Tensor::from_vec(v, &[n], Device::Cpu).unwrap()
    }

    #[test]
    fn adamw_minimises_a_quadratic_and_skips_frozen() {
        let p = Param::new("w", t(vec![3.0, -2.0, 0.5]));
        let frozen = Param::new("f", t(vec![1.0]));
        frozen.set_trainable(false);
        let target = t(vec![1.0, 1.0, 1.0]);
        let mut opt = AdamW::new(vec![p.clone(), frozen.clone()], AdamWConfig { lr: 0.05, weight_decay: 0.0, ..Default::default() });
        for _ in 0..400 {
            let d = ew::sub(&p.value(), &target).unwrap();
            let loss = sum_to_shape(&ew::add(&ew::square(&d).unwrap(), &ew::mul(&frozen.value(), &d).unwrap()).unwrap(), &[]).unwrap();
            let g = backward(&loss).unwrap();
            assert!(g.get(&frozen.value()).is_none());
            opt.step(&g).unwrap();
        }
        // Minimum of (d^2 + d) is d = -0.5.
        for v in p.value().to_vec_f32().unwrap() {
            assert!((v - 0.5).abs() < 1e-2, "{v}");
        }
        assert_eq!(frozen.value().to_vec_f32().unwrap(), vec![1.0]);
        assert_eq!(opt.state(0).unwrap().step, 400);
        assert!(opt.state(1).is_none());
    }

    #[test]
    fn weight_decay_is_decoupled() {
        // Zero gradient: m = v = 0, so only the decay moves p: p *= 1 - lr * wd.
        let p = Param::new("w", t(vec![2.0]));
        let mut opt = AdamW::new(vec![p.clone()], AdamWConfig { lr: 0.1, weight_decay: 0.5, ..Default::default() });
        let mut g = crate::autograd::Gradients::new();
        g.insert(&p.value(), t(vec![0.0]));
        opt.step(&g).unwrap();
        assert!((p.value().to_vec_f32().unwrap()[0] - 1.9).abs() < 1e-6);
    }

    #[test]
    fn clipping_scales_to_max_norm() {
        let a = Param::new("a", t(vec![0.0, 0.0]));
        let b = Param::new("b", t(vec![0.0]));
        let mut g = crate::autograd::Gradients::new();
        g.insert(&a.value(), t(vec![3.0, 0.0]));
        g.insert(&b.value(), t(vec![4.0]));
        let params = vec![a.clone(), b.clone()];
        let norm = clip_grad_norm(&mut g, &params, 1.0).unwrap().unwrap();
        assert!((norm.item().unwrap() - 5.0).abs() < 1e-6);
        let ga = g.get(&a.value()).unwrap().to_vec_f32().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-5, "{ga:?}");
        assert!((global_grad_norm(&g, &params).unwrap().unwrap().item().unwrap() - 1.0).abs() < 1e-5);
        // Below the limit nothing changes.
        let f = clip_factor(&t(vec![0.5]), 1.0).unwrap();
        assert_eq!(f.to_vec_f32().unwrap(), vec![1.0]);
    }

    #[test]
    fn ema_tracks_and_swaps() {
        let p = Param::new("w", t(vec![0.0]));
        let mut ema = Ema::new(&[p.clone()], 0.995);
        p.set(t(vec![1.0])).unwrap();
        ema.update().unwrap();
        assert!((ema.get("w").unwrap().to_vec_f32().unwrap()[0] - 0.005).abs() < 1e-7);
        ema.swap().unwrap();
        assert!((p.value().to_vec_f32().unwrap()[0] - 0.005).abs() < 1e-7);
        ema.swap().unwrap();
        assert_eq!(p.value().to_vec_f32().unwrap(), vec![1.0]);
    }
}
