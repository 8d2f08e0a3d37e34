//! End-to-end check of autodiff, nn and optim: a 2-block DiT-style transformer with AdaLN-Zero
//! conditioning memorises a fixed random regression (64 samples) with AdamW.
//!
//! `cargo run --release --example overfit [-- --device cpu|gpu] [--steps N] [--every N]`
//! prints the loss every N steps and the final loss, and exits with an error unless the loss fell
//! at least 100x. `--compare K` instead runs the first K steps on the CPU and on the GPU from the
//! same initialisation and checks the two loss curves agree to 1e-3 relative (f32 kernels with
//! different summation orders; the curves drift apart slowly as AdamW amplifies rounding).

use anyhow::{bail, Context, Result};
use fpvnet::autograd::{backward, Gradients};
use fpvnet::nn::{Builder, DitBlock, LayerNorm, Linear, ParamStore, Rng};
use fpvnet::ops::elementwise as ew;
use fpvnet::optim::{clip_grad_norm, AdamW, AdamWConfig, LrSchedule};
use fpvnet::{Device, Tensor};

/// Samples, tokens per sample, input / condition / output widths, model width, heads.
const N: usize = 64;
const L: usize = 8;
const D_IN: usize = 16;
const D_C: usize = 16;
const D_OUT: usize = 4;
const D: usize = 32;
const HEADS: usize = 4;

struct Model {
    in_proj: Linear,
    cond_proj: Linear,
    blocks: Vec<DitBlock>,
    final_norm: LayerNorm,
    head: Linear,
}

impl Model {
    fn new(store: &ParamStore, device: Device, seed: u64) -> fpvnet::Result<Model> {
        let b = Builder::new(store, device, seed);
        Ok(Model {
            in_proj: Linear::new(&b.pp("in_proj"), D_IN, D, true)?,
            cond_proj: Linear::new(&b.pp("cond_proj"), D_C, D, true)?,
            blocks: (0..2).map(|i| DitBlock::new(&b.pp("blocks").pp(i), D, HEADS, 2)).collect::<fpvnet::Result<_>>()?,
            final_norm: LayerNorm::new(&b.pp("final_norm"), D, 1e-6, true)?,
            head: Linear::new(&b.pp("head"), D, D_OUT, true)?,
        })
    }

    /// `x [N, L, D_IN]`, `c [N, D_C]` -> `[N, L, D_OUT]`.
    fn forward(&self, x: &Tensor, c: &Tensor) -> fpvnet::Result<Tensor> {
        let c = self.cond_proj.forward(c)?;
        let mut h = self.in_proj.forward(x)?;
        for blk in &self.blocks {
            h = blk.forward(&h, &c)?;
        }
        self.head.forward(&self.final_norm.forward(&h)?)
    }
}

/// mean((pred - target)^2) as a one-element tensor.
fn mse(pred: &Tensor, target: &Tensor) -> fpvnet::Result<Tensor> {
    let d = ew::sub(pred, target)?;
    ew::mul_scalar(&ew::sum_to_shape(&ew::square(&d)?, &[1])?, 1.0 / d.numel() as f32)
}

/// The fixed data set: inputs, conditions and random targets of unit variance.
fn data(device: Device) -> fpvnet::Result<(Tensor, Tensor, Tensor)> {
    let mut r = Rng::new(2024);
    let x = Tensor::from_vec(r.normal_vec(N * L * D_IN, 1.0), &[N, L, D_IN], device)?;
    let c = Tensor::from_vec(r.normal_vec(N * D_C, 1.0), &[N, D_C], device)?;
    let y = Tensor::from_vec(r.normal_vec(N * L * D_OUT, 1.0), &[N, L, D_OUT], device)?;
    Ok((x, c, y))
}

/// Trains for `steps` steps on `device`, returning the loss before each step and the final one.
fn train(device: Device, steps: usize, every: usize, verbose: bool) -> Result<Vec<f32>> {
    let store = ParamStore::new();
    let model = Model::new(&store, device, 7)?;
    let (x, c, y) = data(device)?;
    let params = store.trainable();
    let cfg = AdamWConfig { lr: 3e-3, weight_decay: 0.0, ..AdamWConfig::default() };
    let sched = LrSchedule::WarmupCosine { lr: cfg.lr, warmup_steps: 20, total_steps: steps as u64, min_lr: 3e-4 };
    let mut opt = AdamW::new(params.clone(), cfg);
    if verbose {
        println!("overfit: {} parameters on {}, {N} samples x {L} tokens, {steps} steps", store.num_weight_elements(), device.describe());
    }
    let mut curve = Vec::with_capacity(steps + 1);
    for step in 0..steps {
        let loss = mse(&model.forward(&x, &c)?, &y)?;
        let mut grads: Gradients = backward(&loss)?;
        if step == 0 {
            let missing: Vec<&str> = params.iter().filter(|p| grads.get(&p.value()).is_none()).map(|p| p.name()).collect();
            if !missing.is_empty() {
                bail!("{} of {} parameters got no gradient (ops without a backward yet?): {}", missing.len(), params.len(), missing.join(", "));
            }
        }
        clip_grad_norm(&mut grads, &params, 1.0)?;
        opt.set_lr(sched.lr_at(step as u64));
        opt.step(&grads)?;
        let l = loss.item()?;
        if verbose && (step % every == 0) {
            println!("step {step:5}  loss {l:.4e}");
        }
        curve.push(l);
    }
    let last = mse(&model.forward(&x, &c)?, &y)?.item()?;
    curve.push(last);
    Ok(curve)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let steps: usize = get("--steps").map(|s| s.parse()).transpose().context("--steps")?.unwrap_or(300);
    let every: usize = get("--every").map(|s| s.parse()).transpose().context("--every")?.unwrap_or(25).max(1);
    if let Some(k) = get("--compare") {
        let k: usize = k.parse().context("--compare")?;
        Device::from_name("gpu").context("--compare needs a GPU adapter")?;
        let cpu = train(Device::Cpu, k, every, false)?;
        let gpu = train(Device::Gpu, k, every, false)?;
        let tol = 1e-3f32;
        let mut worst = 0f32;
        for (i, (a, b)) in cpu.iter().zip(&gpu).enumerate().take(k) {
            let rel = (a - b).abs() / a.abs().max(1e-12);
            worst = worst.max(rel);
            println!("step {i:3}  cpu {a:.6e}  gpu {b:.6e}  rel diff {rel:.2e}");
        }
        if worst > tol {
            bail!("CPU and GPU loss curves differ by {worst:.2e} relative over the first {k} steps (tolerance {tol:.0e})");
        }
        println!("CPU and GPU curves agree to {worst:.2e} relative over the first {k} steps (tolerance {tol:.0e})");
        return Ok(());
    }
    let device = match get("--device") {
        Some(d) => Device::from_name(&d)?,
        None => Device::Cpu,
    };
    let t0 = std::time::Instant::now();
    let curve = train(device, steps, every, true)?;
    let (first, last) = (curve[0], *curve.last().unwrap());
    println!("final loss {last:.4e} after {steps} steps (first {first:.4e}, drop {:.3e}x, {:.1} s)", first / last, t0.elapsed().as_secs_f64());
    if !(first / last >= 100.0) {
        bail!("loss fell only {:.1}x (needs >= 100x)", first / last);
    }
    Ok(())
}
