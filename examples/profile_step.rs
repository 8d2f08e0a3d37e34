//! Where a policy's training step spends its time, op by op (`fpvnet::autograd::profile`).
//!
//! `cargo run --release --example profile_step -- [CONFIG] [--batch B] [--steps N] [--variant V]
//! [--by-shape] [--infer] [--off-pool]` (CONFIG: a name under configs/, default `tiny`; B default
//! 32; N default 5 after 2 warm-up steps; `--by-shape`: one row per op and input shapes; `--infer`:
//! time `Policy::sample` at batch B, default 1, instead of a training step, as the inference bench;
//! `--off-pool`: run on the main thread instead of a rayon worker, as `fpv train` did before
//! `backend::cpu::on_pool`)
//! runs forward + backward + AdamW on `Observation::synthetic` (the policy benches' batch) and
//! prints a Markdown table: each op's forward and backward milliseconds per step and share of the
//! measured step. Forward times are the wall time between consecutive recorded ops (see the
//! module's doc), so they include the op's own threads and nothing else on a quiet machine.

use anyhow::{bail, Context, Result};
use fpvnet::autograd::{backward, profile};
use fpvnet::model::{Config, Observation, Policy, Variant};
use fpvnet::optim::{AdamW, AdamWConfig};
use fpvnet::Device;
use rand::SeedableRng;
use std::time::Instant;

fn main() -> Result<()> {
    if std::env::args().any(|a| a == "--off-pool") {
        run()
    } else {
        fpvnet::backend::cpu::on_pool(run)
    }
}

fn run() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let (mut name, mut batch, mut steps, mut variant, mut by_shape, mut infer) = ("tiny".to_string(), None, 5u64, None, false, false);
    while let Some(a) = args.next() {
        let mut val = |what: &str| args.next().with_context(|| format!("{a}: expected {what} after it"));
        match a.as_str() {
            "--batch" => batch = Some(val("a batch size")?.parse::<usize>().context("--batch")?),
            "--steps" => steps = val("a step count")?.parse().context("--steps")?,
            "--variant" => variant = Some(val("a variant name")?),
            "--by-shape" => by_shape = true,
            "--infer" => infer = true,
            "--off-pool" => {}
            s if !s.starts_with('-') => name = s.to_string(),
            s => bail!("unknown argument {s:?}: expected [CONFIG] [--batch B] [--steps N] [--variant V] [--by-shape] [--infer] [--off-pool]"),
        }
    }
    let path = format!("{}/configs/{name}.toml", env!("CARGO_MANIFEST_DIR"));
    let mut cfg = Config::load(std::path::Path::new(&path)).with_context(|| format!("loading {path}"))?;
    if let Some(v) = variant {
        cfg.fpvnet.variant = match v.as_str() {
            "pc_only" => Variant::PcOnly,
            "rgb_only" => Variant::RgbOnly,
            "concat" => Variant::Concat,
            "cond_on_pc" => Variant::CondOnPc,
            "cond_on_rgb" => Variant::CondOnRgb,
            _ => bail!("--variant {v:?}: expected pc_only, rgb_only, concat, cond_on_pc or cond_on_rgb"),
        };
    }
    let dev = Device::Cpu;
    let model = Policy::new(&cfg, dev)?;
    let b = batch.unwrap_or(if infer { 1 } else { 32 });
    let (obs, act) = Observation::synthetic(&cfg, b, dev)?;
    let mut opt = AdamW::new(model.store().trainable(), AdamWConfig { lr: 1e-4, ..AdamWConfig::default() });
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut step = || -> Result<()> {
        if infer {
            model.sample(&obs, &mut rng)?;
        } else {
            let loss = model.loss(&obs, &act, &mut rng)?;
            opt.step(&backward(&loss)?)?;
        }
        Ok(())
    };
    for _ in 0..2 {
        step()?;
    }
    profile::enable(by_shape);
    let t0 = Instant::now();
    for _ in 0..steps {
        step()?;
    }
    let total = t0.elapsed();
    profile::disable();
    let rows = profile::take();
    let what = if infer { "inference (4 DDIM steps)" } else { "training step" };
    println!("\n{name} ({:?}), batch {b}: {:.1} ms per {what} over {steps} steps\n", cfg.fpvnet.variant, 1e3 * total.as_secs_f64() / steps as f64);
    print!("{}", profile::markdown(&rows, total, steps));
    Ok(())
}
