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

/// Runs 5 AdamW steps (with global-norm clipping and an EMA) on a tiny quadratic on `device`.
fn optimise_on(device: fpvnet::Device) -> Vec<Tensor> {
    use fpvnet::autograd::{backward, sum_to_shape};
    use fpvnet::nn::{Builder, Init, ParamStore};
    use fpvnet::ops::elementwise as ew;
    use fpvnet::optim::{clip_factor, global_grad_norm, AdamW, AdamWConfig, Ema};
    let store = ParamStore::new();
    let b = Builder::new(&store, device, 3);
    let w = b.weight("w", &[7, 33], Init::Normal(1.0)).unwrap();
    let v = b.weight("v", &[33], Init::Uniform(1.0)).unwrap();
    let target = Tensor::from_vec(rand_vec(7 * 33, 9, -1.0, 1.0), &[7, 33], fpvnet::Device::Cpu).unwrap().to_device(device).unwrap();
    let mut opt = AdamW::new(store.trainable(), AdamWConfig { lr: 1e-2, ..Default::default() });
    let mut ema = Ema::new(&store.trainable(), 0.9);
    for _ in 0..5 {
        let d = ew::sub(&ew::mul(&w.value(), &v.value()).unwrap(), &target).unwrap();
        let loss = sum_to_shape(&ew::square(&d).unwrap(), &[1]).unwrap();
        let g = backward(&loss).unwrap();
        let norm = global_grad_norm(&g, &store.trainable()).unwrap().unwrap();
        assert_eq!(norm.device(), device, "the norm is computed on the parameters' device");
        let f = clip_factor(&norm, 5.0).unwrap();
        opt.step_scaled(&g, Some(&f)).unwrap();
        ema.update().unwrap();
    }
    let mut out: Vec<Tensor> = store.all().iter().map(|p| p.value()).collect();
    out.extend(ema.tensors().into_iter().map(|(_, t)| t));
    for t in &out {
        assert_eq!(t.device(), device);
    }
    out
}

#[test]
fn optimiser_steps_match_cpu() {
    if !gpu_available() {
        return;
    }
    // Five clipped AdamW steps and EMA updates: 1e-5 absolute + 1e-4 relative (reductions sum in
    // a different order on the GPU; AdamW's normalised step amplifies tiny gradient differences
    // only where v is near 0, which this quadratic avoids).
    let cpu = optimise_on(fpvnet::Device::Cpu);
    let gpu = optimise_on(fpvnet::Device::Gpu);
    for (i, (c, g)) in cpu.iter().zip(&gpu).enumerate() {
        assert_close(&g.to_vec_f32().unwrap(), &c.to_vec_f32().unwrap(), 1e-5, 1e-4, &format!("tensor {i}"));
    }
}

#[test]
fn checkpoint_round_trips_from_and_to_the_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::nn::{load_checkpoint, save_checkpoint, BatchNorm2d, Builder, CheckpointMeta, Linear, ParamStore};
    let dev = fpvnet::Device::Gpu;
    let make = |seed| {
        let s = ParamStore::new();
        let b = Builder::new(&s, dev, seed);
        Linear::new(&b.pp("fc"), 5, 3, true).unwrap();
        BatchNorm2d::new(&b.pp("bn"), 3).unwrap();
        s
    };
    let (a, b) = (make(1), make(2));
    let path = std::env::temp_dir().join(format!("fpvnet-gpu-ckpt-{}.safetensors", std::process::id()));
    save_checkpoint(&path, &a, &CheckpointMeta { step: 5, ..Default::default() }).unwrap();
    let meta = load_checkpoint(&path, &b).unwrap();
    assert_eq!(meta.step, 5);
    for (pa, pb) in a.all().iter().zip(b.all()) {
        assert_eq!(pb.device(), dev, "{} stays on the gpu", pb.name());
        let (va, vb) = (pa.value().to_vec_f32().unwrap(), pb.value().to_vec_f32().unwrap());
        assert_eq!(va.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), vb.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), "{}", pa.name());
    }
    std::fs::remove_file(&path).unwrap();
}
