//! The training loop: demos -> dataset -> policy (FPV-Net, DP3: EDM loss; BC-Transformer: GMM
//! likelihood) -> AdamW + EMA, with a progress bar, JSONL metrics, a loss plot and a checkpoint
//! every epoch that `--resume` continues from.
//!
//! Run directory layout (all writes are atomic: temporary file, then rename):
//! `config.toml`, `model.safetensors` (weights + buffers; metadata: config, normaliser, epoch),
//! `model.optim.safetensors` (AdamW moments + EMA shadows), `ema.safetensors` (EMA weights, what
//! `fpv eval` uses), `metrics.jsonl`, `loss.png`.

use crate::data::dataset::{epoch_batches, spawn_loader, Batch, Dataset, Normalizer, PROPRIO_DIM};
use crate::data::Episode;
use crate::model::{Config, Observation, Policy};
use crate::nn::checkpoint::{load_checkpoint, load_optimizer, optimizer_path, save_checkpoint, save_optimizer, CheckpointMeta};
use crate::optim::{clip_grad_norm, AdamW, AdamWConfig, Ema, LrSchedule};
use crate::{Device, Tensor};
use anyhow::{anyhow, bail, Context, Result};
use rand::SeedableRng;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// Weights file of a run.
pub const MODEL_FILE: &str = "model.safetensors";
/// EMA weights file of a run (used for evaluation).
pub const EMA_FILE: &str = "ema.safetensors";

/// What `fpv train` was asked to do.
#[derive(Clone, Debug)]
pub struct TrainArgs {
    /// The run's configuration.
    pub config: Config,
    /// Episodes to train on.
    pub episodes: Vec<Episode>,
    /// Run directory.
    pub out: PathBuf,
    /// Compute device.
    pub device: Device,
    /// Continue from the run directory's last checkpoint.
    pub resume: bool,
    /// Stop after this many optimiser steps in total (for tests and quick runs).
    pub max_steps: Option<u64>,
    /// Show a progress bar.
    pub progress: bool,
}

/// What a run's checkpoint metadata carries besides the step.
#[derive(serde::Serialize, serde::Deserialize)]
struct RunMeta {
    config_toml: String,
    normalizer: Normalizer,
    epoch: usize,
    text_encoder: String,
}

/// The summary `train` returns.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Optimiser steps taken in total.
    pub steps: u64,
    /// Epochs finished in total.
    pub epochs: usize,
    /// Mean loss of the first epoch run in this call.
    pub first_loss: f32,
    /// Mean loss of the last epoch run in this call.
    pub last_loss: f32,
}

/// Turns a host batch into model inputs on `device`: the observation (with `b.frames` frames per
/// sample, laid out as `Observation` documents) and the actions `[B, frames * H, 7]` (the chunk
/// `[B, H, 7]` for one frame, the per-frame actions `[B, C, 7]` for the BC-Transformer's H = 1).
pub fn batch_to_observation(b: &Batch, device: Device) -> crate::Result<(Observation, Tensor)> {
    let rows = b.size * b.frames;
    let obs = Observation {
        points: Some(Tensor::from_vec(b.points.clone(), &[rows, b.num_points, 6], device)?),
        images: Some(Tensor::from_vec(b.images.clone(), &[rows, b.views, 3, b.image_size, b.image_size], device)?),
        lang: Tensor::from_vec(b.lang.clone(), &[b.size, b.text_dim], device)?,
        proprio: Tensor::from_vec(b.proprio.clone(), &[rows, PROPRIO_DIM], device)?,
    };
    let actions = Tensor::from_vec(b.actions.clone(), &[b.size, b.frames * b.horizon, 7], device)?;
    Ok((obs, actions))
}

/// Frozen text embeddings of every instruction in `episodes`.
pub fn embed_instructions(episodes: &[Episode], encoder: &crate::text::TextEncoder) -> Result<HashMap<String, Vec<f32>>> {
    let mut out = HashMap::new();
    for e in episodes {
        if !out.contains_key(&e.lang) {
            out.insert(e.lang.clone(), encoder.encode(&e.lang).with_context(|| format!("embedding {:?}", e.lang))?);
        }
    }
    Ok(out)
}

/// Set by the Ctrl-C handler: the loop finishes the current step, checkpoints, and returns.
pub static STOP: AtomicBool = AtomicBool::new(false);

fn append_jsonl(path: &Path, v: &serde_json::Value) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening {}", path.display()))?;
    writeln!(f, "{v}")?;
    Ok(())
}

fn save_run(model: &Policy, opt: &AdamW, ema: &mut Ema, out: &Path, meta: &RunMeta) -> Result<()> {
    let cm = CheckpointMeta { step: opt.steps(), config: serde_json::to_value(meta)? };
    save_checkpoint(&out.join(MODEL_FILE), model.store(), &cm)?;
    save_optimizer(&optimizer_path(&out.join(MODEL_FILE)), opt, Some(ema))?;
    ema.swap()?;
    let r = save_checkpoint(&out.join(EMA_FILE), model.store(), &cm);
    ema.swap()?;
    r?;
    Ok(())
}

/// Builds the network a checkpoint will be loaded into: the checkpoint holds every weight, so
/// pretrained-weight files the config names (`model.sugar_weights`) are not read again and may
/// have moved since training.
fn model_for_checkpoint(cfg: &Config, device: Device) -> crate::Result<Policy> {
    let mut cfg = cfg.clone();
    cfg.model.sugar_weights = None;
    Policy::new(&cfg, device)
}

/// Reads a run directory's config, normaliser and weights (EMA weights when `ema`).
pub fn load_run(dir: &Path, device: Device, ema: bool) -> Result<(Policy, Normalizer)> {
    load_run_with_text(dir, device, ema).map(|(model, norm, _)| (model, norm))
}

/// [`load_run`], plus the fingerprint of the text encoder the run was trained with (compare it
/// with [`TextEncoder::fingerprint`](crate::text::TextEncoder::fingerprint) before evaluating).
pub fn load_run_with_text(dir: &Path, device: Device, ema: bool) -> Result<(Policy, Normalizer, String)> {
    let cfg_path = dir.join("config.toml");
    let cfg = Config::load(&cfg_path)?;
    let model = model_for_checkpoint(&cfg, device)?;
    let file = dir.join(if ema { EMA_FILE } else { MODEL_FILE });
    let meta = load_checkpoint(&file, model.store())?;
    let rm: RunMeta = serde_json::from_value(meta.config).map_err(|e| anyhow!("{}: bad run metadata: {e}", file.display()))?;
    Ok((model, rm.normalizer, rm.text_encoder))
}

/// Trains; returns when the epochs (or `max_steps`) are done, or on Ctrl-C after a checkpoint.
pub fn train(args: TrainArgs, text: &crate::text::TextEncoder) -> Result<TrainSummary> {
    let cfg = &args.config;
    if text.dim() != cfg.model.text_dim {
        bail!(
            "config {:?} expects text embeddings of width model.text_dim = {}, but the text encoder ({}) gives {}; set model.text_dim = {} or use another text model",
            cfg.name,
            cfg.model.text_dim,
            text.fingerprint(),
            text.dim(),
            text.dim()
        );
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let cfg_path = args.out.join("config.toml");
    let cfg_text = cfg.to_toml();
    if args.resume {
        let prev = std::fs::read_to_string(&cfg_path).with_context(|| format!("--resume: no run in {} ({} missing)", args.out.display(), cfg_path.display()))?;
        let prev = Config::from_toml(&prev, &cfg_path.display().to_string())?;
        if &prev != cfg {
            bail!(
                "--resume: the run in {} was trained with config {:?}, not {:?}; use a new --out or the same config",
                args.out.display(),
                prev.name,
                cfg.name
            );
        }
    } else if args.out.join(MODEL_FILE).exists() {
        bail!("{} already holds a run; pass --resume to continue it or choose another --out", args.out.display());
    }
    crate::nn::checkpoint::atomic_write(&cfg_path, cfg_text.as_bytes())?;

    let model = if args.resume { model_for_checkpoint(cfg, args.device)? } else { Policy::new(cfg, args.device)? };
    let embeddings = embed_instructions(&args.episodes, text)?;
    let mut normalizer = Normalizer::fit(&args.episodes)?;
    normalizer.fit_lang(&embeddings)?;
    let mut start_epoch = 0;
    let trainable = model.store().trainable();
    let mut opt = AdamW::new(
        trainable.clone(),
        AdamWConfig { lr: cfg.train.lr, weight_decay: cfg.train.weight_decay, ..AdamWConfig::default() },
    );
    if args.resume {
        let meta = load_checkpoint(&args.out.join(MODEL_FILE), model.store())?;
        let rm: RunMeta = serde_json::from_value(meta.config)?;
        normalizer = rm.normalizer;
        start_epoch = rm.epoch;
    }
    let mut ema = Ema::new(&trainable, cfg.train.ema_decay);
    if args.resume {
        load_optimizer(&optimizer_path(&args.out.join(MODEL_FILE)), &mut opt, Some(&mut ema))?;
    }
    // Each sample: the frames the model sees, each with the actions one `sample` call returns.
    let (horizon, context) = (model.actions_per_call(), model.context());
    let data = Arc::new(
        Dataset::new(args.episodes.clone(), normalizer.clone(), embeddings, horizon, cfg.model.image_size, context)?
            .with_augment(cfg.train.augment)?,
    );
    let per_epoch = epoch_batches(data.len(), cfg.train.batch_size, cfg.train.seed, 0, true).len() as u64;
    let total_steps = per_epoch * cfg.train.epochs as u64;
    let schedule = if cfg.train.warmup_steps > 0 {
        LrSchedule::WarmupCosine { lr: cfg.train.lr, warmup_steps: cfg.train.warmup_steps as u64, total_steps, min_lr: cfg.train.lr * 0.1 }
    } else {
        LrSchedule::Constant { lr: cfg.train.lr }
    };
    let metrics = args.out.join("metrics.jsonl");
    let meta = |epoch| RunMeta { config_toml: cfg_text.clone(), normalizer: normalizer.clone(), epoch, text_encoder: text.fingerprint().to_string() };
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.train.seed ^ opt.steps());
    let bar = if args.progress { indicatif::ProgressBar::new(total_steps) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  epoch {prefix}  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(opt.steps());
    let (mut first_loss, mut last_loss) = (f32::NAN, f32::NAN);
    let mut epochs_done = start_epoch;
    'epochs: for epoch in start_epoch..cfg.train.epochs {
        bar.set_prefix(format!("{}/{}", epoch + 1, cfg.train.epochs));
        let batches = epoch_batches(data.len(), cfg.train.batch_size, cfg.train.seed, epoch as u64, true);
        let rx = spawn_loader(data.clone(), batches);
        let (mut sum, mut n) = (0f64, 0usize);
        let t_epoch = Instant::now();
        let mut stopped = false;
        for batch in rx {
            let batch = batch?;
            let t0 = Instant::now();
            let (obs, actions) = batch_to_observation(&batch, args.device)?;
            let loss = model.loss(&obs, &actions, &mut rng)?;
            let lv = loss.item()?;
            if !lv.is_finite() {
                bar.abandon();
                bail!(
                    "loss became {lv} at step {} (epoch {}); stopping. The last good checkpoint is in {} (epoch {epochs_done})",
                    opt.steps() + 1,
                    epoch + 1,
                    args.out.display()
                );
            }
            let mut grads = crate::autograd::backward(&loss)?;
            if let Some(max) = cfg.train.grad_clip {
                clip_grad_norm(&mut grads, &trainable, max)?;
            }
            opt.set_lr(schedule.lr_at(opt.steps()));
            opt.step(&grads)?;
            ema.update()?;
            sum += lv as f64;
            n += 1;
            let sps = batch.size as f64 / t0.elapsed().as_secs_f64();
            bar.inc(1);
            bar.set_message(format!("loss {lv:.4}  {sps:.1} samples/s"));
            append_jsonl(&metrics, &serde_json::json!({"step": opt.steps(), "epoch": epoch + 1, "loss": lv, "lr": schedule.lr_at(opt.steps()), "samples_per_s": sps}))?;
            if args.max_steps.is_some_and(|m| opt.steps() >= m) || STOP.load(Ordering::Relaxed) {
                stopped = true;
                break;
            }
        }
        let mean = (sum / n.max(1) as f64) as f32;
        if first_loss.is_nan() {
            first_loss = mean;
        }
        last_loss = mean;
        // An epoch cut short by Ctrl-C or max_steps is not counted, so --resume repeats it.
        let finished = if stopped { epoch } else { epoch + 1 };
        save_run(&model, &opt, &mut ema, &args.out, &meta(finished))?;
        append_jsonl(&metrics, &serde_json::json!({"epoch_end": epoch + 1, "mean_loss": mean, "seconds": t_epoch.elapsed().as_secs_f64()}))?;
        epochs_done = finished;
        if stopped {
            break 'epochs;
        }
    }
    bar.finish_and_clear();
    plot_loss(&metrics, &args.out.join("loss.png")).ok();
    Ok(TrainSummary { steps: opt.steps(), epochs: epochs_done, first_loss, last_loss })
}

/// Draws the per-step loss of `metrics.jsonl` into a PNG (log-scale y), without text so that no
/// font is needed.
pub fn plot_loss(metrics: &Path, png: &Path) -> Result<()> {
    let text = std::fs::read_to_string(metrics)?;
    let losses: Vec<f32> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v.get("loss").and_then(|x| x.as_f64()).map(|x| x as f32))
        .filter(|x| x.is_finite() && *x > 0.0)
        .collect();
    crate::eval::plot::line_png(&losses, png, true)
}
