//! The training loop: demos -> dataset -> policy (FPV-Net, DP3: EDM loss; BC-Transformer: GMM
//! likelihood) -> AdamW + EMA, with a progress bar, JSONL metrics, a loss plot and a checkpoint
//! every epoch that `--resume` continues from.
//!
//! Run directory layout (all writes are atomic: temporary file, then rename, [`crate::fsio`]):
//! `config.toml`, `model.safetensors` (weights + buffers; metadata: config, normaliser, epoch,
//! position in the epoch and noise stream), `model.optim.safetensors` (AdamW moments + EMA
//! shadows), `ema.safetensors` (EMA weights, what `fpv eval` uses) — these three are one
//! checkpoint set, replaced together ([`crate::fsio::write_set`]) — `metrics.jsonl`, `loss.png`.

use crate::data::dataset::{epoch_batches, samples_per_epoch, spawn_loader, Batch, Dataset, Normalizer};
use crate::data::{Episode, ACTION_DIM};
use crate::model::{Config, Observation, Policy};
use crate::nn::checkpoint::{checkpoint_bytes, load_checkpoint, read_checkpoint_meta, CheckpointMeta};
use crate::optim::{load_optimizer, optimizer_bytes, optimizer_path};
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

/// Optimiser companion file of a run (AdamW moments, EMA shadows).
pub const OPTIM_FILE: &str = "model.optim.safetensors";
/// The per-step log of a run.
pub const METRICS_FILE: &str = "metrics.jsonl";
/// The files of one checkpoint, written together by [`crate::fsio::write_set`].
pub const CHECKPOINT_SET: [&str; 3] = [MODEL_FILE, OPTIM_FILE, EMA_FILE];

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
    /// Continue from the run directory's last checkpoint (a run with none starts from step 0).
    pub resume: bool,
    /// Stop once this many optimiser steps are done in total (0: train nothing).
    pub max_steps: Option<u64>,
    /// Fine-tune: start from this run directory's EMA weights and normaliser instead of a fresh
    /// network (a DAgger round, more data, another schedule). Its config must equal this one
    /// except in `[train]` and `name`; the optimiser, EMA and learning-rate schedule start anew.
    /// Read only when the run starts: a resumed run continues from its own checkpoint.
    pub init: Option<PathBuf>,
    /// Show a progress bar.
    pub progress: bool,
    /// Profile this many steps, op by op, after two warm-up steps of the call, and write the table
    /// to `profile.md` in the run directory (`autograd::profile`; 0: no profile).
    pub profile_steps: u64,
}

/// What a run's checkpoint metadata carries besides the step. The optional fields are absent in
/// checkpoints written before exact resume existed (such a run resumes, but not bit-exactly).
#[derive(serde::Serialize, serde::Deserialize)]
struct RunMeta {
    config_toml: String,
    normalizer: Normalizer,
    /// Epochs finished.
    epoch: usize,
    text_encoder: String,
    /// Samples in the training data (with the batch size, the batches per epoch: a resumed run
    /// must see the same data to continue its epoch where it stopped).
    #[serde(default)]
    samples: Option<usize>,
    /// 32-bit words drawn so far from the noise generator (sigmas and noise), so a resumed run
    /// continues its stream.
    #[serde(default)]
    rng_words: Option<u64>,
    /// Sum and count of the losses of the unfinished epoch (for its `epoch_end` mean).
    #[serde(default)]
    epoch_loss: Option<(f64, usize)>,
    /// Points per stored cloud and image side of the training demos (what `fpv eval` must feed).
    #[serde(default)]
    data_points: Option<usize>,
    #[serde(default)]
    data_image_size: Option<usize>,
    /// The crop of the training demos' clouds (`None` for runs before it: the kitchen's).
    #[serde(default)]
    data_crop: Option<crate::data::PointCrop>,
    /// Whether the training demos' images were masked to that crop (absent: not).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    data_mask_images: bool,
    /// How many points per cloud of the training demos were sampled near the hand (absent: 0).
    #[serde(default, skip_serializing_if = "is_zero")]
    data_hand_points: usize,
    /// The expert that recorded the training demos (`None`: older runs, or data that does not say).
    #[serde(default)]
    data_expert: Option<crate::data::ExpertRecord>,
    /// The run this one was fine-tuned from (`--init`), and that run's step.
    #[serde(default)]
    init: Option<(String, u64)>,
}

fn is_zero(x: &usize) -> bool {
    *x == 0
}

/// The summary `train` returns.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    /// Optimiser steps taken in total.
    pub steps: u64,
    /// Optimiser steps taken by this call (0: the run was already at its limit; nothing written).
    pub new_steps: u64,
    /// Epochs finished in total.
    pub epochs: usize,
    /// Mean loss of the first epoch run in this call.
    pub first_loss: f32,
    /// Mean loss of the last epoch run in this call.
    pub last_loss: f32,
    /// Whether a Ctrl-C ([`STOP`]) ended the call early.
    pub interrupted: bool,
}

/// Turns a host batch into model inputs on `device`: the observation (with `b.frames` frames per
/// sample, laid out as `Observation` documents) and the actions `[B, frames * H, ACTION_DIM]` (the
/// chunk `[B, H, 7]` for one frame, the per-frame actions `[B, C, 7]` for the BC-Transformer's H = 1).
/// The observation carries the batch's goals (`Observation::goal`, used by `fpvnet.aux_goal`).
pub fn batch_to_observation(b: &Batch, device: Device) -> crate::Result<(Observation, Tensor)> {
    let mut obs = Observation::from_host(b.size, b.frames, b.points.clone(), b.num_points, b.images.clone(), b.views, b.image_size, b.lang.clone(), b.proprio.clone(), device)?;
    obs.goal = Some(Tensor::from_vec(b.goal.clone(), &[b.size, 4], device)?);
    let actions = Tensor::from_vec(b.actions.clone(), &[b.size, b.frames * b.horizon, ACTION_DIM], device)?;
    Ok((obs, actions))
}

/// Frozen text embeddings of every instruction in `episodes`.
pub fn embed_instructions(episodes: &[Episode], encoder: &crate::text::TextEncoder) -> Result<HashMap<String, Vec<f32>>> {
    embed_texts(episodes.iter().map(|e| e.lang.clone()), encoder)
}

/// Frozen text embeddings of `texts` (each once).
fn embed_texts(texts: impl IntoIterator<Item = String>, encoder: &crate::text::TextEncoder) -> Result<HashMap<String, Vec<f32>>> {
    let mut out = HashMap::new();
    for t in texts {
        if !out.contains_key(&t) {
            let v = encoder.encode(&t).with_context(|| format!("embedding {t:?}"))?;
            out.insert(t, v);
        }
    }
    Ok(out)
}

/// Set by the Ctrl-C handler: the loop finishes the current step, checkpoints, and returns.
pub static STOP: AtomicBool = AtomicBool::new(false);

/// The training noise generator with a count of the 32-bit words drawn from it, so that a
/// resumed run can continue the stream: ChaCha's output is one word sequence, and `next_u64`
/// takes two words, `fill_bytes` a word per started 4 bytes, whatever the position.
struct CountingRng {
    inner: rand::rngs::StdRng,
    words: u64,
}

impl CountingRng {
    /// The stream of `seed`, after `words` words.
    fn at(seed: u64, words: u64) -> CountingRng {
        use rand::RngCore;
        let mut inner = rand::rngs::StdRng::seed_from_u64(seed);
        for _ in 0..words {
            inner.next_u32();
        }
        CountingRng { inner, words }
    }
}

impl rand::RngCore for CountingRng {
    fn next_u32(&mut self) -> u32 {
        self.words += 1;
        self.inner.next_u32()
    }
    fn next_u64(&mut self) -> u64 {
        self.words += 2;
        self.inner.next_u64()
    }
    fn fill_bytes(&mut self, dest: &mut [u8]) {
        self.words += dest.len().div_ceil(4) as u64;
        self.inner.fill_bytes(dest)
    }
}

/// The config fields that may differ when a run is resumed: its length (`train.epochs`; the
/// learning-rate schedule is recomputed for the new total, see the README), its name, and the
/// pretrained-weights path (read only when a run starts; the checkpoint holds every weight).
const RESUMABLE_FIELDS: [&str; 3] = ["name", "train.epochs", "fpvnet.sugar_weights"];

fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, x, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// The fields in which `now` differs from the config a run was trained with (`run`) that a
/// resume cannot accept, each as `field: <run's value> in the run, <value> now`.
pub fn resume_differences(run: &Config, now: &Config) -> Vec<String> {
    let table = |c: &Config| {
        let mut m = std::collections::BTreeMap::new();
        if let Ok(v) = toml::Value::try_from(c) {
            flatten("", &v, &mut m);
        }
        m
    };
    let (a, b) = (table(run), table(now));
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let unset = "(unset)".to_string();
    keys.into_iter()
        .filter(|k| !RESUMABLE_FIELDS.contains(&k.as_str()) && a.get(*k) != b.get(*k))
        .map(|k| format!("{k}: {} in the run, {} now", a.get(k).unwrap_or(&unset), b.get(k).unwrap_or(&unset)))
        .collect()
}

/// The fields in which `now` differs from the config of the run it is initialised from (`init`)
/// that fine-tuning cannot accept: everything that shapes the network (all but `[train]`,
/// `name` and the pretrained-weights path, which the run's weights replace).
pub fn init_differences(init: &Config, now: &Config) -> Vec<String> {
    resume_differences(init, now).into_iter().filter(|d| !d.starts_with("train.")).collect()
}

/// `N field(s) differ: a; b` for a refusal message.
fn list_differences(diffs: &[String]) -> String {
    format!("{} field{} differ: {}", diffs.len(), if diffs.len() == 1 { "" } else { "s" }, diffs.join("; "))
}

/// Whether `cfg`'s network reads point clouds.
fn reads_points(cfg: &Config) -> bool {
    use crate::model::config::{Architecture, Variant};
    match cfg.model.architecture {
        Architecture::FpvNet => cfg.fpvnet.variant != Variant::RgbOnly,
        Architecture::Dp3 => true,
        Architecture::BcTransformer => false,
    }
}

/// Rewrites `metrics.jsonl` to what a checkpoint at `step` had logged: step lines up to `step`,
/// the `epoch_end` lines of the epochs it finished (`per_epoch` steps each) and the
/// `segment_end` lines (a call that stopped inside an epoch) up to `step`. Lines logged
/// after that checkpoint (a crash or kill came before the next) and a torn last line go.
fn truncate_metrics(path: &Path, step: u64, per_epoch: u64) -> Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(anyhow!("reading {}: {e}", path.display())),
    };
    let mut kept = String::new();
    let mut seen = Vec::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        let keep = if let Some(s) = v.get("step").and_then(|x| x.as_u64()) {
            let ok = s <= step && !seen.contains(&s);
            if ok {
                seen.push(s);
            }
            ok
        } else if let Some(e) = v.get("epoch_end").and_then(|x| x.as_u64()) {
            e * per_epoch <= step
        } else if let Some(s) = v.get("segment_end").and_then(|x| x.as_u64()) {
            s <= step
        } else {
            false
        };
        if keep {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    crate::fsio::atomic_write(path, kept.as_bytes())?;
    Ok(())
}

/// The checkpoint set of a run: weights, optimiser (with EMA shadows) and EMA weights, written
/// together (a crash leaves the previous set or this one).
fn save_run(model: &Policy, opt: &AdamW, ema: &mut Ema, out: &Path, meta: &RunMeta) -> Result<()> {
    let cm = CheckpointMeta { step: opt.steps(), config: serde_json::to_value(meta)? };
    let weights = checkpoint_bytes(&out.join(MODEL_FILE), model.store(), &cm)?;
    let optim = optimizer_bytes(&out.join(OPTIM_FILE), opt, Some(ema))?;
    ema.swap()?;
    let averaged = checkpoint_bytes(&out.join(EMA_FILE), model.store(), &cm);
    ema.swap()?;
    let averaged = averaged?;
    crate::fsio::write_set(out, &[(MODEL_FILE, &weights), (OPTIM_FILE, &optim), (EMA_FILE, &averaged)])
        .with_context(|| format!("writing the checkpoint of step {} in {} (the previous checkpoint is kept)", opt.steps(), out.display()))
}

/// Builds the network a checkpoint will be loaded into: the checkpoint holds every weight, so
/// pretrained-weight files the config names (`fpvnet.sugar_weights`) are not read again and may
/// have moved since training.
fn model_for_checkpoint(cfg: &Config, device: Device) -> crate::Result<Policy> {
    let mut cfg = cfg.clone();
    cfg.fpvnet.sugar_weights = None;
    Policy::new(&cfg, device)
}

/// Checks that the run in `dir` can start a fine-tuned run of `cfg` (same network, same text
/// encoder) and returns its directory, normaliser and step.
fn open_init(dir: &Path, cfg: &Config, text: &crate::text::TextEncoder) -> Result<(PathBuf, Normalizer, u64)> {
    let cfg_path = dir.join("config.toml");
    let ema = dir.join(EMA_FILE);
    if !cfg_path.exists() || !ema.exists() {
        bail!("--init {}: expected a training run (config.toml and {EMA_FILE}), found none there", dir.display());
    }
    let prev = Config::load(&cfg_path)?;
    let diffs = init_differences(&prev, cfg);
    if !diffs.is_empty() {
        bail!(
            "--init: the run in {} has another network ({}); only [train] fields and name may change when fine-tuning",
            dir.display(),
            list_differences(&diffs)
        );
    }
    let meta = read_checkpoint_meta(&ema)?;
    let rm: RunMeta = serde_json::from_value(meta.config).map_err(|e| anyhow!("{}: bad run metadata: {e}", ema.display()))?;
    if rm.text_encoder != text.fingerprint() {
        bail!(
            "--init: the run in {} was trained with the text encoder {}, but this one uses {}; fine-tune with the same text model",
            dir.display(),
            rm.text_encoder,
            text.fingerprint()
        );
    }
    Ok((dir.to_path_buf(), rm.normalizer, meta.step))
}

/// Reads a run directory's config, normaliser and weights (EMA weights when `ema`).
pub fn load_run(dir: &Path, device: Device, ema: bool) -> Result<(Policy, Normalizer)> {
    load_run_with_text(dir, device, ema).map(|(model, norm, _)| (model, norm))
}

/// [`load_run`], plus the fingerprint of the text encoder the run was trained with (compare it
/// with [`TextEncoder::fingerprint`](crate::text::TextEncoder::fingerprint) before evaluating).
pub fn load_run_with_text(dir: &Path, device: Device, ema: bool) -> Result<(Policy, Normalizer, String)> {
    let r = open_run(dir, device, ema)?;
    Ok((r.model, r.normalizer, r.text_encoder))
}

/// A run loaded for evaluation: [`open_run`].
pub struct LoadedRun {
    /// The network with the run's weights.
    pub model: Policy,
    /// The normaliser fitted on its training data.
    pub normalizer: Normalizer,
    /// Fingerprint of the text encoder it was trained with.
    pub text_encoder: String,
    /// Points per stored cloud of its training demos (`None` for runs older than this field).
    pub data_points: Option<usize>,
    /// Image side of its training demos (`None` for older runs).
    pub data_image_size: Option<usize>,
    /// The crop of its training demos' clouds (the kitchen's for runs older than this field).
    pub data_crop: crate::data::PointCrop,
    /// Whether its training demos' images were masked to that crop (`fpv eval` masks the same).
    pub data_mask_images: bool,
    /// How many points per cloud of its training demos were sampled near the hand (`fpv eval`
    /// samples the same).
    pub data_hand_points: usize,
    /// The expert that recorded its training demos (the first demo's; `None` when unknown).
    pub data_expert: Option<crate::data::ExpertRecord>,
    /// Optimiser steps it was trained for.
    pub step: u64,
}

/// Loads a run directory (EMA weights when `ema`) and checks that every weight is finite: a
/// diverged run is an error naming the tensor, not a policy that fails every episode.
pub fn open_run(dir: &Path, device: Device, ema: bool) -> Result<LoadedRun> {
    let cfg_path = dir.join("config.toml");
    let cfg = Config::load(&cfg_path)?;
    let model = model_for_checkpoint(&cfg, device)?;
    let file = dir.join(if ema { EMA_FILE } else { MODEL_FILE });
    let meta = load_checkpoint(&file, model.store())?;
    let rm: RunMeta = serde_json::from_value(meta.config).map_err(|e| anyhow!("{}: bad run metadata: {e}", file.display()))?;
    for p in model.store().all() {
        if p.dtype() == crate::DType::F32 {
            let v = p.value().to_vec_f32()?;
            let bad = v.iter().filter(|x| !x.is_finite()).count();
            if bad > 0 {
                bail!(
                    "{}: tensor {} holds {bad} non-finite values (NaN or infinity) of {}; expected finite weights (the run diverged: train it again from an earlier checkpoint or with a lower lr)",
                    file.display(),
                    p.name(),
                    v.len()
                );
            }
        }
    }
    Ok(LoadedRun {
        model,
        normalizer: rm.normalizer,
        text_encoder: rm.text_encoder,
        data_points: rm.data_points,
        data_image_size: rm.data_image_size,
        data_crop: rm.data_crop.unwrap_or_default(),
        data_mask_images: rm.data_mask_images,
        data_hand_points: rm.data_hand_points,
        data_expert: rm.data_expert,
        step: meta.step,
    })
}

/// Batches per epoch for `samples` samples (the last partial batch is dropped, as in training).
fn batches_per_epoch(samples: usize, batch_size: usize) -> u64 {
    epoch_batches(samples, batch_size, 0, 0, true).len() as u64
}

/// `train.drop_stalls`: in every DAgger episode, keeps the first step of each stretch of
/// [`crate::data::Episode::stalls`] and drops the others; returns (dropped, DAgger steps before).
fn drop_stalls(episodes: &mut [crate::data::Episode]) -> Result<(usize, usize)> {
    let (mut dropped, mut total) = (0, 0);
    for e in episodes.iter_mut().filter(|e| e.chunk_len > 0) {
        let stalls = e.stalls();
        let keep: Vec<bool> = (0..stalls.len()).map(|t| !(stalls[t] && t > 0 && stalls[t - 1])).collect();
        total += keep.len();
        dropped += keep.iter().filter(|&&k| !k).count();
        e.retain_steps(&keep)?;
    }
    Ok((dropped, total))
}

/// Trains; returns when the epochs (or `max_steps`) are done, or on Ctrl-C after a checkpoint.
///
/// A run resumed from any checkpoint (one per epoch, one on Ctrl-C or at `max_steps`) continues
/// exactly: same batches from the same position in the epoch, same noise stream, same schedule
/// position, same optimiser and EMA state, so its weights are bit-identical to a run that was
/// never interrupted, and `metrics.jsonl` is cut back to the checkpoint first, so that every
/// step is logged once.
///
/// The loop runs on a worker of its own rayon pool (`backend::cpu::on_pool`), where the CPU
/// kernels' parallel loops start without a hand-off to another thread.
pub fn train(args: TrainArgs, text: &crate::text::TextEncoder) -> Result<TrainSummary> {
    crate::backend::cpu::on_pool(move || train_here(args, text))
}

/// [`train`] on the calling thread.
fn train_here(mut args: TrainArgs, text: &crate::text::TextEncoder) -> Result<TrainSummary> {
    if args.config.train.drop_stalls {
        let (dropped, total) = drop_stalls(&mut args.episodes)?;
        eprintln!("train.drop_stalls: dropped {dropped} of {total} DAgger samples (stalls after the first of each stretch)");
    }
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
    let Some(first) = args.episodes.first() else { bail!("no episodes to train on") };
    if reads_points(cfg) && first.num_points == 0 {
        bail!(
            "config {:?} (fpvnet.variant / model.architecture {:?}) reads point clouds, but the demos have none (no obs/point_cloud in the HDF5 files); collect them with `fpv collect` or use an rgb_only config",
            cfg.name,
            cfg.model.architecture
        );
    }
    // What the checkpoints record about the data (the episodes themselves move into the dataset).
    let (data_points, data_image_size, data_crop, data_mask_images, data_hand_points, data_expert) =
        (first.file_points(), first.height, first.crop, first.mask_images, first.hand_points, first.expert);
    let samples = samples_per_epoch(args.episodes.iter().map(|e| e.len()), cfg.train.start_steps, cfg.train.start_repeat);
    let per_epoch = batches_per_epoch(samples, cfg.train.batch_size);
    if per_epoch == 0 {
        bail!("the demos hold no samples to train on");
    }
    let total_steps = per_epoch.checked_mul(cfg.train.epochs as u64).ok_or_else(|| anyhow!("train.epochs = {} is too large", cfg.train.epochs))?;
    let target = total_steps.min(args.max_steps.unwrap_or(u64::MAX));
    let out = &args.out;
    let cfg_path = out.join("config.toml");
    let metrics = out.join(METRICS_FILE);
    let summary = |steps: u64, new_steps: u64| TrainSummary {
        steps,
        new_steps,
        epochs: (steps / per_epoch) as usize,
        first_loss: f32::NAN,
        last_loss: f32::NAN,
        interrupted: STOP.load(Ordering::Relaxed),
    };
    // Finish or drop a checkpoint set that a crash interrupted before anything reads it.
    if out.is_dir() {
        crate::fsio::recover_set(out, &CHECKPOINT_SET).with_context(|| format!("recovering the checkpoint in {}", out.display()))?;
    }
    let have_ckpt = out.join(MODEL_FILE).exists();
    if !args.resume && have_ckpt {
        bail!("{} already holds a run; pass --resume to continue it or choose another --out", out.display());
    }
    if args.resume && cfg_path.exists() {
        let prev = Config::load(&cfg_path)?;
        let diffs = resume_differences(&prev, cfg);
        if !diffs.is_empty() {
            bail!(
                "--resume: the run in {} was trained with another config ({}); only train.epochs (and --epochs / --max-steps) may change; use a new --out for a new run",
                out.display(),
                list_differences(&diffs)
            );
        }
    }
    // The checkpoint to continue from: its metadata says where the run stands.
    let resume_from: Option<(u64, RunMeta)> = if args.resume && have_ckpt {
        let meta = read_checkpoint_meta(&out.join(MODEL_FILE))?;
        let rm: RunMeta = serde_json::from_value(meta.config).map_err(|e| anyhow!("{}: bad run metadata: {e}", out.join(MODEL_FILE).display()))?;
        if let Some(n) = rm.samples.filter(|&n| n != samples) {
            bail!(
                "--resume: the run in {} was trained on {n} samples, but --data now holds {samples}; resume with the same demo files (or start a new run)",
                out.display()
            );
        }
        Some((meta.step, rm))
    } else {
        None
    };
    let start_step = resume_from.as_ref().map_or(0, |(s, _)| *s);
    if start_step >= target {
        // Nothing to train: the run (if any) is left exactly as it is.
        return Ok(summary(start_step, 0));
    }
    if args.resume && !have_ckpt && args.progress {
        eprintln!("--resume: no checkpoint in {} yet; starting the run from step 0", out.display());
    }

    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cfg_text = cfg.to_toml();
    crate::fsio::atomic_write(&cfg_path, cfg_text.as_bytes())?;
    truncate_metrics(&metrics, start_step, per_epoch)?;

    // A fine-tuned run's starting point: the other run's EMA weights and normaliser.
    let init = match (&args.init, &resume_from) {
        (Some(dir), None) => Some(open_init(dir, cfg, text)?),
        _ => None,
    };
    let model = if resume_from.is_some() || init.is_some() { model_for_checkpoint(cfg, args.device)? } else { Policy::new(cfg, args.device)? };
    if let Some((dir, _, _)) = &init {
        load_checkpoint(&dir.join(EMA_FILE), model.store())?;
    }
    // Mirrored samples ask for the other side: their instructions are embedded (and centred) too.
    let mirror = cfg.train.augment.mirror > 0.0;
    let texts = args.episodes.iter().flat_map(|e| [Some(e.lang.clone()), mirror.then(|| crate::data::dataset::mirror_instruction(&e.lang))]).flatten();
    let embeddings = embed_texts(texts, text)?;
    let trainable = model.store().trainable();
    let mut opt = AdamW::new(
        trainable.clone(),
        AdamWConfig { lr: cfg.train.lr, weight_decay: cfg.train.weight_decay, ..AdamWConfig::default() },
    );
    let (normalizer, mut rng, mut epoch_loss) = match &resume_from {
        Some((step, rm)) => {
            load_checkpoint(&out.join(MODEL_FILE), model.store())?;
            // Checkpoints from before the word count continue with the old reseeding (not exact).
            let rng = match rm.rng_words {
                Some(w) => CountingRng::at(cfg.train.seed, w),
                None => CountingRng::at(cfg.train.seed ^ step, 0),
            };
            (rm.normalizer.clone(), rng, rm.epoch_loss.unwrap_or((0.0, 0)))
        }
        None => match &init {
            Some((_, norm, _)) => (norm.clone(), CountingRng::at(cfg.train.seed, 0), (0.0, 0)),
            None => {
                let mut n = Normalizer::fit(&args.episodes)?;
                n.fit_lang(&embeddings)?;
                (n, CountingRng::at(cfg.train.seed, 0), (0.0, 0))
            }
        },
    };
    // Where this run started from, kept in every checkpoint (a resumed run keeps its record).
    let init_record = match (&resume_from, &init) {
        (Some((_, rm)), _) => rm.init.clone(),
        (None, Some((dir, _, step))) => Some((dir.display().to_string(), *step)),
        (None, None) => None,
    };
    let mut ema = Ema::new(&trainable, cfg.train.ema_decay);
    if resume_from.is_some() {
        load_optimizer(&optimizer_path(&out.join(MODEL_FILE)), &mut opt, Some(&mut ema))?;
    }
    // Each sample: the frames the model sees, each with the actions one `sample` call returns.
    let (horizon, context) = (model.actions_per_call(), model.context());
    let data = Arc::new(
        // Moved, not copied: a training set can be most of the machine's memory.
        Dataset::new(args.episodes, normalizer.clone(), embeddings, horizon, cfg.model.image_size, context)?
            .with_augment(cfg.train.augment)?
            .with_start_repeat(cfg.train.start_steps, cfg.train.start_repeat)
            .with_action_clip(cfg.train.action_clip)
            .with_point_frame(cfg.model.point_frame)
            .with_points(if reads_points(cfg) { cfg.model.num_points } else { 0 }),
    );
    let schedule = if cfg.train.warmup_steps > 0 {
        LrSchedule::WarmupCosine { lr: cfg.train.lr, warmup_steps: cfg.train.warmup_steps as u64, total_steps, min_lr: cfg.train.lr * 0.1 }
    } else {
        LrSchedule::Constant { lr: cfg.train.lr }
    };
    if args.progress {
        // Said once, because `warmup_steps = 0` also turns the decay off (a fine-tune that meant
        // "no warm-up" ran at a constant rate: EXPERIMENTS.md, session 16).
        match schedule {
            LrSchedule::WarmupCosine { lr, warmup_steps, total_steps, min_lr } => {
                eprintln!("learning rate: {warmup_steps} warm-up steps to {lr:.2e}, then a cosine down to {min_lr:.2e} at step {total_steps}")
            }
            LrSchedule::Constant { lr } => eprintln!("learning rate: constant {lr:.2e} (train.warmup_steps = 0 means no warm-up and no decay; set it >= 1 for the cosine)"),
        }
    }
    let meta = |epoch: usize, rng_words: u64, epoch_loss: (f64, usize)| RunMeta {
        config_toml: cfg_text.clone(),
        normalizer: normalizer.clone(),
        epoch,
        text_encoder: text.fingerprint().to_string(),
        samples: Some(samples),
        rng_words: Some(rng_words),
        epoch_loss: Some(epoch_loss),
        data_points: Some(data_points),
        data_image_size: Some(data_image_size),
        data_crop: Some(data_crop),
        data_mask_images,
        data_hand_points,
        data_expert,
        init: init_record.clone(),
    };
    let bar = if args.progress { indicatif::ProgressBar::new(target) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  epoch {prefix}  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(start_step);
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&metrics).with_context(|| format!("opening {}", metrics.display()))?;
    let (mut first_loss, mut last_loss) = (f32::NAN, f32::NAN);
    let mut last_ckpt = resume_from.as_ref().map(|(s, _)| *s);
    let mut interrupted = false;
    // The op profile (`profile_steps`): steps of this call run so far, and the profiled time.
    let (mut call_steps, mut profiled) = (0u64, std::time::Duration::ZERO);
    let profile_window = 2..2 + args.profile_steps;
    while opt.steps() < target && !interrupted {
        let step0 = opt.steps();
        let epoch = (step0 / per_epoch) as usize;
        let skip = (step0 % per_epoch) as usize;
        bar.set_prefix(format!("{}/{}", epoch + 1, cfg.train.epochs));
        let mut batches = epoch_batches(data.len(), cfg.train.batch_size, cfg.train.seed, epoch as u64, true);
        // The batches still to run: those after the checkpoint's position, up to the target.
        let todo = ((target - step0) as usize).min(batches.len() - skip);
        batches = batches.into_iter().skip(skip).take(todo).collect();
        let rx = spawn_loader(data.clone(), batches);
        let t_epoch = Instant::now();
        for batch in rx {
            if STOP.load(Ordering::Relaxed) {
                interrupted = true;
                break;
            }
            let batch = batch?;
            let t0 = Instant::now();
            let (obs, actions) = batch_to_observation(&batch, args.device)?;
            let profiling = profile_window.contains(&call_steps);
            if profiling && call_steps == profile_window.start {
                crate::autograd::profile::enable(false);
            }
            let t_prof = profiling.then(|| {
                crate::autograd::profile::mark();
                Instant::now()
            });
            let loss = model.loss(&obs, &actions, &mut rng)?;
            let lv = loss.item()?;
            if !lv.is_finite() {
                bar.abandon();
                let last = match last_ckpt {
                    Some(s) => format!("the last good checkpoint (step {s}) is in {}", out.display()),
                    None => "no checkpoint was written yet".to_string(),
                };
                bail!("loss became {lv} at step {} (epoch {}); stopping. {last}", opt.steps() + 1, epoch + 1);
            }
            let mut grads = crate::autograd::backward(&loss)?;
            if let Some(max) = cfg.train.grad_clip {
                clip_grad_norm(&mut grads, &trainable, max)?;
            }
            opt.set_lr(schedule.lr_at(opt.steps()));
            opt.step(&grads)?;
            ema.update()?;
            if let Some(t_prof) = t_prof {
                if args.device == Device::Gpu {
                    crate::backend::gpu::context()?.sync()?;
                }
                profiled += t_prof.elapsed();
                if call_steps + 1 == profile_window.end {
                    write_profile(out, profiled, args.profile_steps)?;
                }
            }
            call_steps += 1;
            epoch_loss = (epoch_loss.0 + lv as f64, epoch_loss.1 + 1);
            let sps = batch.size as f64 / t0.elapsed().as_secs_f64();
            bar.inc(1);
            bar.set_message(format!("loss {lv:.4}  {sps:.1} samples/s"));
            let line = serde_json::json!({"step": opt.steps(), "epoch": epoch + 1, "loss": lv, "lr": schedule.lr_at(opt.steps()), "samples_per_s": sps});
            log.write_all(format!("{line}\n").as_bytes()).with_context(|| format!("appending to {}", metrics.display()))?;
            crate::fsio::fault_point(&format!("train:step-{}", opt.steps()));
            if STOP.load(Ordering::Relaxed) {
                interrupted = true;
                break;
            }
        }
        let step = opt.steps();
        if step == step0 {
            break; // interrupted before any step of this call
        }
        // The call's summary line: `epoch_end` when it finished the epoch, else `segment_end`
        // (step budget, interrupt), so that a run shorter than an epoch still records its time
        // and mean loss (a study cell's train time and loss were 0 and null without it).
        let epoch_done = step % per_epoch == 0;
        let mean = (epoch_loss.0 / epoch_loss.1.max(1) as f64) as f32;
        if first_loss.is_nan() {
            first_loss = mean;
        }
        last_loss = mean;
        let seconds = t_epoch.elapsed().as_secs_f64();
        let line = if epoch_done {
            serde_json::json!({"epoch_end": epoch + 1, "mean_loss": mean, "seconds": seconds})
        } else {
            serde_json::json!({"segment_end": step, "epoch": epoch + 1, "mean_loss": mean, "seconds": seconds})
        };
        log.write_all(format!("{line}\n").as_bytes()).with_context(|| format!("appending to {}", metrics.display()))?;
        if epoch_done {
            epoch_loss = (0.0, 0);
        }
        // The log reaches the disk before the checkpoint that it must not run behind.
        crate::fsio::sync_file(&log).with_context(|| format!("syncing {}", metrics.display()))?;
        save_run(&model, &opt, &mut ema, out, &meta((step / per_epoch) as usize, rng.words, epoch_loss))?;
        last_ckpt = Some(step);
    }
    bar.finish_and_clear();
    plot_loss(&metrics, &out.join("loss.png")).ok();
    let steps = opt.steps();
    Ok(TrainSummary { first_loss, last_loss, interrupted, ..summary(steps, steps - start_step) })
}

/// Stops the op profile and writes its table for `steps` steps that took `whole` to
/// `out/profile.md`.
fn write_profile(out: &Path, whole: std::time::Duration, steps: u64) -> Result<()> {
    use crate::autograd::profile;
    profile::disable();
    let rows = profile::take();
    let path = out.join("profile.md");
    let text = format!(
        "# Op profile of {steps} training steps\n\n{:.1} ms per step (forward, backward, optimiser and EMA; data loading excluded). \
         Forward times are the wall time between consecutive ops (fpvnet::autograd::profile).\n\n{}",
        1e3 * whole.as_secs_f64() / steps.max(1) as f64,
        profile::markdown(&rows, whole, steps)
    );
    crate::fsio::atomic_write(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    eprintln!("op profile of {steps} steps: {}", path.display());
    Ok(())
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
    crate::plot::line_png(&losses, png, true)
}
