//! `fpv train` and `fpv eval`: train a policy on HDF5 demos, evaluate it by rollouts.

use anyhow::{bail, Context, Result};
use clap::Args;
use fpvnet::data::hdf5::DemoFile;
use fpvnet::data::Episode;
use fpvnet::eval::rollout::EvalArgs;
use fpvnet::model::Config;
use fpvnet::sim::tasks::{all_tasks, task_by_name, tasks_in_group, TaskSpec};
use fpvnet::train::{load_run_with_text, train, TrainArgs, STOP};
use fpvnet::Device;
use std::path::{Path, PathBuf};

/// `fpv train`.
#[derive(Args, Debug)]
pub struct TrainCmd {
    /// Model / training config (configs/*.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// HDF5 demo files, or folders of them.
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// Run directory (checkpoints, metrics, plots).
    #[arg(long)]
    pub out: PathBuf,
    /// cpu, gpu or auto (a hardware GPU if there is one).
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Override the config's epochs.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Stop after this many optimiser steps in total.
    #[arg(long)]
    pub max_steps: Option<u64>,
}

/// `fpv eval`.
#[derive(Args, Debug)]
pub struct EvalCmd {
    /// Run directory written by `fpv train`.
    #[arg(long)]
    pub run: PathBuf,
    /// Comma-separated task names and / or group names, or `all`.
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Scene split: eval (unseen kitchens and objects) or train.
    #[arg(long, default_value = "eval")]
    pub split: String,
    /// Scene seed of the first episode (episode i uses seed + i).
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
    /// Rendered view size (the demos' image size).
    #[arg(long, default_value_t = 128)]
    pub render_size: usize,
    /// Points in the fused cloud before the model's own FPS (the demos' size).
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// cpu, gpu or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
    /// Skip the GIF of each task's first episode.
    #[arg(long)]
    pub no_gif: bool,
    /// Where the table, JSON, chart and GIFs go (default: RUN/eval-<split>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run only shard I/N of the episodes (0-based; episode seeds do not change) into
    /// OUT/shard-I-of-N.json; `--shard` alone takes I/N from SLURM or Kubernetes (see README).
    #[arg(long, num_args = 0..=1, default_missing_value = "env")]
    pub shard: Option<String>,
    /// Combine OUT/shard-*-of-N.json (same run and arguments) into the tables instead of running.
    #[arg(long, conflicts_with = "shard")]
    pub merge: bool,
}

/// All `.hdf5` files named or inside the named folders, sorted.
fn demo_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().and_then(|x| x.to_str()) == Some("hdf5"))
                .collect();
            v.sort();
            if v.is_empty() {
                bail!("{} holds no .hdf5 files", p.display());
            }
            out.extend(v);
        } else if p.exists() {
            out.push(p.clone());
        } else {
            bail!("--data {}: no such file or folder", p.display());
        }
    }
    Ok(out)
}

/// Reads every demo of every file.
pub fn load_episodes(paths: &[PathBuf]) -> Result<Vec<Episode>> {
    let mut eps = Vec::new();
    for f in demo_files(paths)? {
        let file = DemoFile::open(&f)?;
        for i in 0..file.len() {
            eps.push(file.read_demo(i).with_context(|| format!("{} demo {i}", f.display()))?);
        }
    }
    if eps.is_empty() {
        bail!("the demo files hold no episodes");
    }
    Ok(eps)
}

fn install_ctrlc() {
    // The first Ctrl-C asks the loop to checkpoint and stop; a second one exits at once.
    let _ = ctrlc::set_handler(|| {
        if STOP.swap(true, std::sync::atomic::Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ninterrupted: finishing this step and writing a checkpoint (Ctrl-C again to quit now)");
    });
}

/// Runs `fpv train`.
pub fn run_train(a: &TrainCmd) -> Result<()> {
    let mut config = Config::load(&a.config)?;
    if let Some(e) = a.epochs {
        config.train.epochs = e;
    }
    let device = Device::from_name(&a.device)?;
    let episodes = load_episodes(&a.data)?;
    let steps: usize = episodes.iter().map(|e| e.len()).sum();
    eprintln!("training `{}` on {} ({} demos, {steps} steps) -> {}", config.name, device.describe(), episodes.len(), a.out.display());
    let text = fpvnet::text::TextEncoder::load_default().context("loading the text encoder (run `make setup`)")?;
    install_ctrlc();
    let s = train(TrainArgs { config, episodes, out: a.out.clone(), device, resume: a.resume, max_steps: a.max_steps, progress: true }, &text)?;
    println!(
        "trained {} steps, {} epochs; mean loss first epoch {:.4}, last epoch {:.4}; checkpoint in {}",
        s.steps,
        s.epochs,
        s.first_loss,
        s.last_loss,
        a.out.display()
    );
    if STOP.load(std::sync::atomic::Ordering::Relaxed) {
        println!("stopped early: continue with `fpv train ... --out {} --resume`", a.out.display());
    }
    Ok(())
}

/// The tasks named by a comma-separated list of task and group names (or `all`).
pub fn parse_tasks(list: &str) -> Result<Vec<&'static TaskSpec>> {
    let mut out: Vec<&'static TaskSpec> = Vec::new();
    for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let add: Vec<&'static TaskSpec> = if item.eq_ignore_ascii_case("all") {
            all_tasks().iter().collect()
        } else if let Ok(t) = task_by_name(item) {
            vec![t]
        } else {
            tasks_in_group(item).map_err(|_| {
                let groups: Vec<&str> = {
                    let mut g: Vec<&str> = all_tasks().iter().map(|t| t.group).collect();
                    g.dedup();
                    g
                };
                let names: Vec<&str> = all_tasks().iter().map(|t| t.name).collect();
                anyhow::anyhow!("--tasks: {item:?} is neither a task nor a group; groups: {}; tasks: {}", groups.join(", "), names.join(", "))
            })?
        };
        for t in add {
            if !out.iter().any(|o| o.name == t.name) {
                out.push(t);
            }
        }
    }
    if out.is_empty() {
        bail!("--tasks names no task");
    }
    Ok(out)
}

fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Runs `fpv eval`.
pub fn run_eval(a: &EvalCmd) -> Result<()> {
    let tasks = parse_tasks(&a.tasks)?;
    let split = a.split.parse()?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let device = Device::from_name(&a.device)?;
    let (model, norm, trained_text) = load_run_with_text(&a.run, device, true).with_context(|| format!("loading the run in {}", a.run.display()))?;
    if a.render_size % model.cfg().model.image_size != 0 {
        bail!("--render-size {} is not a multiple of the model's image size {}", a.render_size, model.cfg().model.image_size);
    }
    let text = fpvnet::text::TextEncoder::load_default().context("loading the text encoder (run `make setup`)")?;
    if text.dim() != model.cfg().model.text_dim {
        bail!(
            "the run in {} was trained on text embeddings of width {}, but the text encoder ({}) gives {}; set FPV_TEXT_MODEL to the model it was trained with",
            a.run.display(),
            model.cfg().model.text_dim,
            text.fingerprint(),
            text.dim()
        );
    }
    if text.fingerprint() != trained_text {
        bail!(
            "the run in {} was trained with text encoder {trained_text}, but the one loaded now is {}; set FPV_TEXT_MODEL to the model it was trained with",
            a.run.display(),
            text.fingerprint()
        );
    }
    let out = a.out.clone().unwrap_or_else(|| a.run.join(format!("eval-{}", a.split)));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    eprintln!("evaluating `{}` on {} tasks x {} episodes ({} split, seeds from {}) on {}", model.cfg().name, tasks.len(), a.episodes, a.split, a.seed, device.describe());
    let args = EvalArgs {
        tasks,
        episodes: a.episodes,
        split,
        seed: a.seed,
        render_size: a.render_size,
        num_points: a.points,
        gif_dir: (!a.no_gif).then(|| out.clone()),
        device,
    };
    // Sharded runs write their share and stop here; --merge reads the shards instead of running.
    let Some((report, episodes)) = crate::study::eval_episodes(a.shard.as_deref(), a.merge, &a.run, &model, &norm, &text, &args, &out)? else {
        return Ok(());
    };
    print!("{}", report.table());
    write_atomic(&out.join("results.md"), &report.markdown())?;
    let mut json = report.json();
    json["run"] = serde_json::json!(episodes.run);
    json["episodes"] = serde_json::to_value(&episodes.episodes)?;
    write_atomic(&out.join("results.json"), &serde_json::to_string_pretty(&json)?)?;
    let (rows, _, _) = report.rows();
    let labels: Vec<String> = rows.iter().map(|r| r.name.clone()).collect();
    let rates: Vec<f64> = rows.iter().map(|r| r.rate).collect();
    let cis: Vec<(f64, f64)> = rows.iter().map(|r| r.ci95).collect();
    fpvnet::eval::plot::bars_png(&labels, &rates, &cis, &format!("{} ({} split)", model.cfg().name, a.split), &out.join("success.png"))?;
    println!("results: {}/results.md, results.json, success.png", out.display());
    Ok(())
}
