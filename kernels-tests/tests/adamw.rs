//! GPU vs CPU parity of the optimiser kernels (AdamW step, EMA). Tolerance: 1e-6 absolute +
//! 1e-5 relative (same formulas and operation order; differences are the GPU's sqrt ulps).

use fpvnet::ops::adamw::{adamw_step, ema_update, AdamWStep};
use fpvnet::Tensor;
use kernels_tests::*;

#[test]
fn adamw_step_matches_cpu() {
    if !gpu_available() {
        return;
    }
    for (i, n) in [1usize, 255, 257, 4099].into_iter().enumerate() {
        let p = rand_tensor(&[n], 100 + i as u64);
        let g = rand_tensor(&[n], 200 + i as u64);
        let m = rand_tensor(&[n], 300 + i as u64);
        let v = Tensor::from_vec(rand_vec(n, 400 + i as u64, 0.0, 0.1), &[n], fpvnet::Device::Cpu).unwrap();
        let scale = Tensor::from_vec(vec![0.37], &[1], fpvnet::Device::Cpu).unwrap();
        for t in [1u64, 7, 1000] {
            let h = AdamWStep::new(1e-3, 0.9, 0.999, 1e-8, 0.05, t);
            parity(&format!("adamw n={n} t={t}"), &[p.clone(), g.clone(), m.clone(), v.clone()], 1e-6, 1e-5, |x| {
                let (a, b, c) = adamw_step(&x[0], &x[1], &x[2], &x[3], None, &h)?;
                Ok(vec![a, b, c])
            });
            parity(&format!("adamw scaled n={n} t={t}"), &[p.clone(), g.clone(), m.clone(), v.clone(), scale.clone()], 1e-6, 1e-5, |x| {
                let (a, b, c) = adamw_step(&x[0], &x[1], &x[2], &x[3], Some(&x[4]), &h)?;
                Ok(vec![a, b, c])
            });
        }
    }
}

#[test]
fn ema_matches_cpu() {
    if !gpu_available() {
        return;
    }
    let s = rand_tensor(&[3, 333], 1);
    let p = rand_tensor(&[3, 333], 2);
    parity("ema", &[s, p], 1e-6, 1e-5, |x| Ok(vec![ema_update(&x[0], &x[1], 0.995)?]));
}

#[test]
fn shape_mismatch_is_an_error() {
    let p = rand_tensor(&[4], 1);
    let g = rand_tensor(&[5], 2);
    let h = AdamWStep::new(1e-3, 0.9, 0.999, 1e-8, 0.0, 1);
    let e = adamw_step(&p, &g, &p, &p, None, &h).unwrap_err().to_string();
    assert!(e.contains("adamw_step") && e.contains("[5]") && e.contains("[4]"), "{e}");
}
