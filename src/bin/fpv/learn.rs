//! `fpv train` and `fpv eval`: train a policy on HDF5 demos, evaluate it by rollouts.

use anyhow::{bail, Context, Result};
use clap::Args;
use fpvnet::data::hdf5::DemoFile;
use fpvnet::data::Episode;
use fpvnet::eval::rollout::EvalArgs;
use fpvnet::model::config::Architecture;
use fpvnet::model::{Config, Variant};
use fpvnet::sim::tasks::{all_tasks, task_by_name, tasks_in_group, TaskSpec};
use fpvnet::train::{open_run, train, TrainArgs, STOP};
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
    /// cpu, gpu or auto (a hardware GPU if there is one); default: $FPV_DEVICE, else auto.
    #[arg(long)]
    pub device: Option<String>,
    /// Continue the run in --out from its last checkpoint (or start it, if it has none yet).
    #[arg(long)]
    pub resume: bool,
    /// Override the config's epochs (with --resume: train a finished run longer).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Stop once this many optimiser steps are done in total (0 trains nothing).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Fine-tune: start from this run's EMA weights and normaliser (its config must match
    /// --config except in [train] and name) with a fresh optimiser, EMA and schedule; e.g. a
    /// DAgger round on its demos plus `fpv collect --policy` data. Ignored by --resume once the
    /// run has a checkpoint (it continues from its own).
    #[arg(long, value_name = "RUN")]
    pub init: Option<PathBuf>,
    /// Time this many optimiser steps op by op (forward and backward of every op, after two
    /// warm-up steps) and write the table to OUT/profile.md: where a config's training time goes.
    #[arg(long, value_name = "STEPS", default_value_t = 0)]
    pub profile: u64,
    /// Every this many optimiser steps (and at the end), checkpoint and roll out the EMA policy
    /// on a few episodes: the success rate is printed and appended to OUT/evals.jsonl beside the
    /// loss. Training is unchanged (it resumes exactly after each evaluation).
    #[arg(long)]
    pub eval_every: Option<u64>,
    /// Tasks of those evaluations (task or group names; default: the training demos' tasks).
    #[arg(long)]
    pub eval_tasks: Option<String>,
    /// Episodes per task of those evaluations.
    #[arg(long, default_value_t = 5)]
    pub eval_episodes: usize,
    /// Scene split of those evaluations.
    #[arg(long, default_value = "eval")]
    pub eval_split: String,
    /// Scene seed of their first episode.
    #[arg(long, default_value_t = 1_000_000)]
    pub eval_seed: u64,
    /// Actions executed per sampled chunk in those evaluations (default: all).
    #[arg(long)]
    pub eval_execute: Option<usize>,
}

/// `fpv fit`.
#[derive(Args, Debug)]
pub struct FitCmd {
    /// Run directory written by `fpv train`.
    #[arg(long)]
    pub run: PathBuf,
    /// HDF5 demo files, or folders of them (the run's own demos answer "did it fit them").
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// cpu, gpu or auto; default: $FPV_DEVICE, else auto.
    #[arg(long)]
    pub device: Option<String>,
    /// Seed of the sampler's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also rebuild each demo's kitchen from its seed the way `fpv eval` does and compare the
    /// first observation with the stored one (the pipelines of collect and eval must agree).
    #[arg(long)]
    pub first_frames: bool,
}

/// Largest absolute difference of two equally long sequences (infinity when the lengths differ).
fn max_diff(a: impl ExactSizeIterator<Item = f32>, b: impl ExactSizeIterator<Item = f32>) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
}

/// `fpv fit --first-frames`: each demo's first observation against a fresh render of its scene.
fn check_first_frames(paths: &[PathBuf]) -> Result<()> {
    println!("{:<28} {:>12} {:>12} {:>14} {:>12}", "demo (task, seed)", "|d eef| m", "|d quat|", "|d rgb| (0-255)", "|d points| m");
    for f in demo_files(paths)? {
        let file = DemoFile::open(&f)?;
        let env_args = file.env_args()?;
        for i in 0..file.len() {
            let ep = file.read_demo(i)?;
            let seed = ep.seed.with_context(|| format!("{} demo {i} stores no seed", f.display()))?;
            let mut env = fpvnet::sim::Env::new(&env_args.task, seed, env_args.split.parse()?)?;
            let mut observer = fpvnet::eval::rollout::observer(&env, ep.height, ep.num_points, ep.crop, ep.mask_images, ep.hand_points)?;
            let o = observer.observe(env.data_mut())?;
            let p = env.proprio();
            let d_eef = max_diff(p.eef_pos.iter().map(|&x| x as f32), ep.eef_pos[..3].iter().copied());
            let d_quat = max_diff(p.eef_quat.iter().map(|&x| x as f32), ep.eef_quat[..4].iter().copied());
            let mut d_rgb = 0f32;
            for (c, v) in o.views.iter().enumerate() {
                let stored = &ep.images[c][..v.rgb.len().min(ep.images[c].len())];
                d_rgb = d_rgb.max(max_diff(v.rgb.iter().map(|&x| x as f32), stored.iter().map(|&x| x as f32)));
            }
            let n = ep.num_points * fpvnet::data::POINT_DIM;
            let d_pts = max_diff(o.point_cloud.iter().copied(), ep.point_cloud[..n].iter().copied());
            println!("{:<28} {d_eef:>12.2e} {d_quat:>12.2e} {d_rgb:>14.0} {d_pts:>12.2e}", format!("{} {}", env_args.task, seed));
        }
    }
    Ok(())
}

/// Runs `fpv fit`: the EMA policy samples a chunk on every recorded observation of the demos and
/// its first action is compared with the recorded one, in the action's own units (1 = the
/// controller's full 5 cm or 0.5 rad per step). Open loop, so a large error here is a fit
/// problem, and a small one with failing rollouts points at closed-loop drift.
pub fn run_fit(a: &FitCmd) -> Result<()> {
    use rand::SeedableRng;
    if a.first_frames {
        check_first_frames(&a.data)?;
    }
    let device = resolve_device(a.device.as_deref())?;
    let run = open_run(&a.run, device, true).with_context(|| format!("loading the run in {}", a.run.display()))?;
    let cfg = run.model.cfg().clone();
    let episodes = load_episodes(&a.data, &cfg)?;
    let text = fpvnet::text::TextEncoder::load_default().context("loading the text encoder (run `make setup`)")?;
    let emb = fpvnet::train::embed_instructions(&episodes, &text)?;
    let lens: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    let data = fpvnet::data::dataset::Dataset::new(episodes, run.normalizer.clone(), emb, run.model.actions_per_call(), cfg.model.image_size, run.model.context())?
        .with_point_frame(cfg.model.point_frame)
        .with_points(cfg.model.num_points);
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let dim = cfg.model.action_dim;
    // Per sample: max |error| over the 3 position components, and the gripper's |error|.
    let (mut pos_err, mut grip_err) = (Vec::with_capacity(data.len()), Vec::with_capacity(data.len()));
    let ids: Vec<usize> = (0..data.len()).collect();
    for chunk in ids.chunks(32) {
        let b = data.batch(chunk)?;
        let (obs, actions) = fpvnet::train::batch_to_observation(&b, device)?;
        let pred = run.model.sample(&obs, &mut rng)?.to_vec_f32()?;
        let rec = actions.to_vec_f32()?;
        let (ph, rh) = (pred.len() / chunk.len(), rec.len() / chunk.len());
        for i in 0..chunk.len() {
            let mut p = pred[i * ph..i * ph + dim].to_vec();
            let mut r = rec[i * rh..i * rh + dim].to_vec();
            run.normalizer.denormalize_action(&mut p);
            run.normalizer.denormalize_action(&mut r);
            pos_err.push((0..3).map(|d| (p[d].clamp(-1.0, 1.0) - r[d]).abs()).fold(0f32, f32::max));
            grip_err.push((p[dim - 1].clamp(-1.0, 1.0) - r[dim - 1]).abs());
        }
    }
    let report = |name: &str, e: &[f32], g: &[f32]| {
        let mean = e.iter().sum::<f32>() / e.len().max(1) as f32;
        let big = e.iter().filter(|&&x| x > 0.1).count();
        let gmean = g.iter().sum::<f32>() / g.len().max(1) as f32;
        println!("{name:<12} {:>6} {:>10.3} {:>10.3} {:>11.0}% {:>10.3}", e.len(), mean, e.iter().copied().fold(0f32, f32::max), 100.0 * big as f32 / e.len().max(1) as f32, gmean);
    };
    println!("open-loop fit of `{}` on {} demos ({} samples): first action of each sampled chunk vs the recorded one", cfg.name, lens.len(), data.len());
    println!("{:<12} {:>6} {:>10} {:>10} {:>12} {:>10}", "demo", "steps", "mean |dp|", "max |dp|", "|dp| > 0.1", "|dgrip|");
    let mut at = 0;
    for (i, n) in lens.iter().enumerate() {
        report(&format!("demo {i}"), &pos_err[at..at + n], &grip_err[at..at + n]);
        at += n;
    }
    report("all", &pos_err, &grip_err);
    println!("(|dp|: the largest of the 3 position components' errors, in action units: 0.1 = 5 mm of commanded motion)");
    Ok(())
}

/// The evaluations `fpv train --eval-every` runs between stretches of training.
struct TrainingEval {
    every: u64,
    tasks: Vec<&'static TaskSpec>,
    episodes: usize,
    split: fpvnet::sim::Split,
    seed: u64,
    execute: Option<usize>,
    render_size: usize,
    num_points: usize,
    crop: fpvnet::data::PointCrop,
    mask_images: bool,
    hand_points: usize,
}

impl TrainingEval {
    fn new(a: &TrainCmd, every: u64, episodes: &[Episode]) -> Result<TrainingEval> {
        let tasks = match &a.eval_tasks {
            Some(t) => parse_tasks(t)?,
            None => {
                let mut names = Vec::new();
                for f in demo_files(&a.data)? {
                    let task = DemoFile::open(&f)?.env_args().map(|e| e.task).map_err(|_| {
                        anyhow::anyhow!("--eval-every: {} does not name its task in env_args (not written by `fpv collect`); pass --eval-tasks", f.display())
                    })?;
                    if !names.contains(&task) {
                        names.push(task);
                    }
                }
                parse_tasks(&names.join(","))?
            }
        };
        if a.eval_episodes == 0 {
            bail!("--eval-episodes must be at least 1");
        }
        let first = &episodes[0];
        Ok(TrainingEval {
            every,
            tasks,
            episodes: a.eval_episodes,
            split: a.eval_split.parse()?,
            seed: a.eval_seed,
            execute: a.eval_execute,
            render_size: first.height,
            num_points: first.file_points(),
            crop: first.crop,
            mask_images: first.mask_images,
            hand_points: first.hand_points,
        })
    }

    /// Rolls out the run's EMA policy; prints the result and appends it to OUT/evals.jsonl.
    fn run(&self, out: &Path, device: Device, text: &fpvnet::text::TextEncoder, step: u64, loss: f32) -> Result<()> {
        let run = open_run(out, device, true).with_context(|| format!("loading the run in {} to evaluate it", out.display()))?;
        let args = EvalArgs {
            tasks: self.tasks.clone(),
            episodes: self.episodes,
            split: self.split,
            appearance: self.split,
            seed: self.seed,
            render_size: self.render_size,
            num_points: self.num_points,
            crop: self.crop,
            mask_images: self.mask_images,
            hand_points: self.hand_points,
            gif_dir: None,
            device,
            execute: self.execute,
            expert: run.data_expert,
            drive_expert: false,
            fixed_noise: false,
        };
        let t0 = std::time::Instant::now();
        let report = fpvnet::eval::rollout::evaluate(&run.model, &run.normalizer, text, &args, false)?;
        let (tasks, _, avg) = report.rows();
        let per_task: serde_json::Map<String, serde_json::Value> = tasks.iter().map(|r| (r.name.clone(), serde_json::json!(r.rate))).collect();
        println!(
            "eval at step {step}: {}/{} = {:.0}% ({:.0}-{:.0}%) on {} ({} split, seeds from {}), loss {loss:.4}, {:.0} s",
            avg.successes,
            avg.episodes,
            100.0 * avg.rate,
            100.0 * avg.ci95.0,
            100.0 * avg.ci95.1,
            tasks.iter().map(|r| format!("{} {:.0}%", r.name, 100.0 * r.rate)).collect::<Vec<_>>().join(", "),
            self.split,
            self.seed,
            t0.elapsed().as_secs_f64()
        );
        let line = serde_json::json!({
            "step": step, "loss": loss, "split": self.split.to_string(), "seed": self.seed, "episodes_per_task": self.episodes,
            "execute": self.execute, "success": avg.rate, "ci95": [avg.ci95.0, avg.ci95.1], "tasks": per_task,
        });
        let path = out.join("evals.jsonl");
        let mut text = std::fs::read_to_string(&path).unwrap_or_default();
        text.push_str(&format!("{line}\n"));
        write_atomic(&path, &text)
    }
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
    /// Diagnostic: draw the colours (cabinets, counter, handles, objects) and object sizes from
    /// this split (train or eval) while --split keeps choosing the layouts (fixture order, wall
    /// cabinets, hinge side), to tell the two halves of the eval split's shift apart. The layouts,
    /// the robot's start and the task's draws are the same as without it. Default: --split's own.
    #[arg(long)]
    pub appearance: Option<String>,
    /// Rendered view size (default: the training demos' image size).
    #[arg(long)]
    pub render_size: Option<usize>,
    /// Points in the fused cloud before the model's own FPS (default and only accepted value: the
    /// training demos' size).
    #[arg(long)]
    pub points: Option<usize>,
    /// cpu, gpu or auto; default: $FPV_DEVICE, else auto.
    #[arg(long)]
    pub device: Option<String>,
    /// Skip the GIF of each task's first episode.
    #[arg(long)]
    pub no_gif: bool,
    /// Actions of each sampled chunk to execute before observing again (default: the whole
    /// chunk, 10 for FPV-Net and DP3; the BC-Transformer acts one step per call).
    #[arg(long)]
    pub execute: Option<usize>,
    /// Where the table, JSON, chart and GIFs go (default: RUN/eval-<split>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Diagnostic: the scripted expert (in the training demos' style, without noise) acts and the
    /// policy is only asked at each step; success is then the expert's, and the action error and
    /// gripper agreement say how closely the policy follows it on its own path. Write it to
    /// another --out than the policy's evaluation.
    #[arg(long)]
    pub drive_expert: bool,
    /// Start every policy call of an episode from the same sampler noise (the episode's) instead
    /// of fresh noise per call: the policy then acts as a deterministic function of what it sees
    /// and cannot flip between the modes of its action distribution from one chunk to the next.
    /// A diagnostic: it did not help (R2lfc CloseDrawer 54% against 64% with fresh noise,
    /// EXPERIMENTS.md session 10).
    #[arg(long)]
    pub fixed_noise: bool,
    /// Classifier-free guidance weight on the instruction (FPV-Net trained with
    /// `fpvnet.lang_dropout > 0`): each denoiser output becomes `D(null) + W (D(instruction) -
    /// D(null))`; default: the run's `fpvnet.lang_guidance` (1, no guidance, unless set).
    #[arg(long)]
    pub lang_guidance: Option<f32>,
    /// Other runs sampled together with --run as one policy: comma-separated run directories of
    /// FPV-Net models trained on the same data (same `[model]`, `[diffusion]` and data
    /// statistics, e.g. other training seeds); every denoiser output is the mean of the members'.
    #[arg(long, value_delimiter = ',')]
    pub ensemble: Vec<PathBuf>,
    /// The shadow expert's style, `GAIN,MAX_ACTION,APPROACH` (as `fpv collect --expert-gain`,
    /// `--expert-max-action`, `--expert-approach`), for runs whose demos do not record it or to
    /// judge against another style; default: what the training demos record.
    #[arg(long, value_parser = parse_expert_style)]
    pub shadow_expert: Option<fpvnet::data::ExpertRecord>,
    /// Run only shard I/N of the episodes (0-based; episode seeds do not change) into
    /// OUT/shard-I-of-N.json; `--shard` alone takes I/N from SLURM or Kubernetes (see README).
    #[arg(long, num_args = 0..=1, default_missing_value = "env")]
    pub shard: Option<String>,
    /// Combine OUT/shard-*-of-N.json (same run and arguments) into the tables instead of running.
    #[arg(long, conflicts_with = "shard")]
    pub merge: bool,
}

/// The device `--device` names, else `FPV_DEVICE`, else `auto`; an unknown name is an error that
/// says where it came from.
pub fn resolve_device(flag: Option<&str>) -> Result<Device> {
    match flag {
        Some(name) => Device::from_name(name).with_context(|| format!("--device {name}")),
        None => {
            let env = std::env::var("FPV_DEVICE").unwrap_or_default();
            Device::from_name(&env).with_context(|| format!("FPV_DEVICE={env}"))
        }
    }
}

/// All `.hdf5` files named or inside the named folders, sorted; a file named twice (directly,
/// through a folder, or by another spelling of its path) is an error, not counted twice.
fn demo_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let files = demo_files_listed(paths)?;
    let mut seen: Vec<(PathBuf, &PathBuf)> = Vec::new();
    for f in &files {
        let canon = std::fs::canonicalize(f).with_context(|| format!("--data {}", f.display()))?;
        if let Some((_, first)) = seen.iter().find(|(c, _)| *c == canon) {
            bail!("--data names {} more than once (also as {}); each demo file must be given once", f.display(), first.display());
        }
        seen.push((canon, f));
    }
    Ok(files)
}

fn demo_files_listed(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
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

/// Reads the demos of every file through the config's key map (`[data.keys]`): those in
/// `mask/<filter_key>` when a file has that mask, else all of them. A model that needs point
/// clouds is refused on demos without one (RoboCasa's datasets have none), naming the key.
pub fn load_episodes(paths: &[PathBuf], config: &Config) -> Result<Vec<Episode>> {
    let data = &config.data;
    let m = &config.model;
    let needs_points = match m.architecture {
        Architecture::FpvNet => config.fpvnet.variant != Variant::RgbOnly,
        Architecture::Dp3 => true,
        Architecture::BcTransformer => false,
    };
    let mut eps = Vec::new();
    for f in demo_files(paths)? {
        let file = DemoFile::open(&f)?;
        let mask = if data.filter_key.is_empty() { None } else { file.mask(&data.filter_key)? };
        let ids: Vec<usize> = match mask {
            Some(ids) => {
                eprintln!("{}: {} of {} demos (mask/{})", f.display(), ids.len(), file.len(), data.filter_key);
                ids
            }
            None => (0..file.len()).collect(),
        };
        for i in ids {
            let mut ep = file.read_demo_with(i, &data.keys).with_context(|| format!("{} demo {i}", f.display()))?;
            // What training and fitting never read goes at once (depth maps were the largest
            // part of a loaded demo; the simulator states are for replay), and the clouds are
            // sampled down to the model's size, so that memory holds the training set only.
            for d in &mut ep.depths {
                *d = Vec::new();
            }
            (ep.states, ep.state_dim) = (Vec::new(), 0);
            if needs_points && ep.hand_points > 0 && m.num_points != ep.num_points {
                bail!(
                    "{}: its clouds hold {} points, the last {} sampled near the hand (fpv collect --hand-points), and config {:?} has model.num_points = {}; expected the same count (sampling such clouds down would mix the hand's points into the rest)",
                    f.display(),
                    ep.num_points,
                    ep.hand_points,
                    config.name,
                    m.num_points
                );
            }
            if needs_points {
                fpvnet::data::dataset::sample_points(&mut ep, m.num_points);
            }
            if needs_points && ep.num_points == 0 {
                bail!(
                    "{}: data/{}/obs/{} is missing, but config {:?} ({:?}, {:?}) needs point clouds (RoboCasa's datasets have none): \
                     train a model without points (fpvnet.variant = \"rgb_only\" or model.architecture = \"bc_transformer\"), \
                     or set [data.keys] point_cloud to a [T, N, 6] dataset",
                    f.display(),
                    file.demo_names()[i],
                    data.keys.point_cloud,
                    config.name,
                    m.architecture,
                    config.fpvnet.variant
                );
            }
            eps.push(ep);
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

/// Runs `fpv train`. A Ctrl-C checkpoints, then exits with code 130 (so that a wrapper can tell
/// an interrupted run from a finished one).
pub fn run_train(a: &TrainCmd) -> Result<()> {
    let mut config = Config::load(&a.config)?;
    if let Some(e) = a.epochs {
        config.train.epochs = e;
    }
    let device = resolve_device(a.device.as_deref())?;
    let episodes = load_episodes(&a.data, &config)?;
    let samples: usize = episodes.iter().map(|e| e.len()).sum();
    let t = &config.train;
    let per_epoch = fpvnet::data::dataset::samples_per_epoch(episodes.iter().map(|e| e.len()), t.start_steps, t.start_repeat);
    let repeat = if per_epoch != samples {
        format!(", {per_epoch} an epoch with the first {} steps of each demo {}x", t.start_steps, t.start_repeat)
    } else {
        String::new()
    };
    eprintln!("training `{}` on {} ({} demos, {samples} samples{repeat}) -> {}", config.name, device.describe(), episodes.len(), a.out.display());
    let text = fpvnet::text::TextEncoder::load_default().context("loading the text encoder (run `make setup`)")?;
    let evals = match a.eval_every {
        Some(0) => bail!("--eval-every 0: expected a number of steps >= 1 (leave it out to evaluate never)"),
        Some(k) => Some(TrainingEval::new(a, k, &episodes)?),
        None => None,
    };
    install_ctrlc();
    let s = match &evals {
        None => train(TrainArgs { config, episodes, out: a.out.clone(), device, resume: a.resume, max_steps: a.max_steps, init: a.init.clone(), progress: true, profile_steps: a.profile }, &text)?,
        Some(ev) => {
            // Train to the next multiple of `every`, evaluate, resume; exact resume makes the
            // weights those of one uninterrupted run.
            let (mut resume, mut target, mut profile) = (a.resume, ev.every, a.profile);
            let mut total: Option<fpvnet::train::TrainSummary> = None;
            loop {
                let max = a.max_steps.map_or(target, |m| m.min(target));
                let s = train(TrainArgs { config: config.clone(), episodes: episodes.clone(), out: a.out.clone(), device, resume, max_steps: Some(max), init: a.init.clone(), progress: true, profile_steps: profile }, &text)?;
                (resume, profile) = (true, 0);
                let mut t = total.take().unwrap_or(fpvnet::train::TrainSummary { new_steps: 0, ..s.clone() });
                if t.new_steps == 0 {
                    t.first_loss = s.first_loss;
                }
                t.new_steps += s.new_steps;
                (t.steps, t.epochs, t.last_loss, t.interrupted) = (s.steps, s.epochs, s.last_loss, s.interrupted);
                total = Some(t);
                if s.interrupted || STOP.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                if s.new_steps > 0 {
                    ev.run(&a.out, device, &text, s.steps, s.last_loss)?;
                }
                // Done: the epochs ran out before the target, or --max-steps is reached.
                if s.steps < max || a.max_steps.is_some_and(|m| s.steps >= m) {
                    break;
                }
                target = (s.steps / ev.every + 1) * ev.every;
            }
            total.expect("the loop trains at least once")
        }
    };
    if s.new_steps == 0 {
        let limit = match a.max_steps {
            Some(m) if m <= s.steps => format!("--max-steps {m}"),
            _ => format!("train.epochs = {}", s.epochs.max(a.epochs.unwrap_or(0))),
        };
        if a.out.join(fpvnet::train::MODEL_FILE).exists() {
            println!("nothing to train: the run in {} is at step {} ({} epochs), which already reaches {limit}; nothing was written (raise --max-steps or --epochs to train it longer)", a.out.display(), s.steps, s.epochs);
        } else {
            println!("nothing to train: {limit} allows no step; nothing was written");
        }
    } else {
        println!(
            "trained {} steps ({} in this run), {} epochs; mean loss first epoch {:.4}, last epoch {:.4}; checkpoint in {}",
            s.steps,
            s.new_steps,
            s.epochs,
            s.first_loss,
            s.last_loss,
            a.out.display()
        );
    }
    if s.interrupted || STOP.load(std::sync::atomic::Ordering::Relaxed) {
        println!("interrupted: continue with `fpv train ... --out {} --resume`", a.out.display());
        std::process::exit(130);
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
    fpvnet::fsio::atomic_write(path, text.as_bytes())?;
    Ok(())
}

/// Parses `--shadow-expert GAIN,MAX_ACTION,APPROACH`.
pub fn parse_expert_style(s: &str) -> std::result::Result<fpvnet::data::ExpertRecord, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || format!("--shadow-expert `{s}`: expected GAIN,MAX_ACTION,APPROACH with GAIN and MAX_ACTION in [0.01, 1] and APPROACH `waypoints`, `funnel` or `push`, e.g. 0.3,0.4,waypoints");
    let [g, m, a] = parts[..] else { return Err(bad()) };
    let (gain, max_action) = (g.parse::<f64>().map_err(|_| bad())?, m.parse::<f64>().map_err(|_| bad())?);
    if !(0.01..=1.0).contains(&gain) || !(0.01..=1.0).contains(&max_action) {
        return Err(bad());
    }
    let approach = fpvnet::sim::spec::Approach::parse(a).map_err(|_| bad())?;
    Ok(fpvnet::data::ExpertRecord::new(gain, max_action, approach))
}

/// Runs `fpv eval`.
pub fn run_eval(a: &EvalCmd) -> Result<()> {
    let tasks = parse_tasks(&a.tasks)?;
    let split = a.split.parse()?;
    let appearance: fpvnet::sim::Split = a.appearance.as_deref().map(|s| s.parse()).transpose().context("--appearance")?.unwrap_or(split);
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.seed.checked_add(a.episodes as u64 - 1).is_none() {
        bail!("--seed {} with --episodes {}: the last episode's seed would pass {} (u64::MAX); use a smaller --seed", a.seed, a.episodes, u64::MAX);
    }
    let device = resolve_device(a.device.as_deref())?;
    let run = open_run(&a.run, device, true).with_context(|| format!("loading the run in {}", a.run.display()))?;
    let (mut model, norm, trained_text, crop) = (run.model, run.normalizer, run.text_encoder, run.data_crop);
    if let Some(w) = a.lang_guidance {
        model.set_lang_guidance(w).with_context(|| format!("--lang-guidance {w}"))?;
    }
    if !a.ensemble.is_empty() {
        let mut members = vec![model];
        for dir in &a.ensemble {
            let other = open_run(dir, device, true).with_context(|| format!("loading the --ensemble run in {}", dir.display()))?;
            let what = |field: &str| format!("--ensemble {}: its {field} differs from --run {}'s; ensemble members must be trained on the same data", dir.display(), a.run.display());
            if other.normalizer != norm {
                bail!("{}", what("data statistics (normaliser)"));
            }
            if other.text_encoder != trained_text {
                bail!("{}", what("text encoder"));
            }
            if (other.data_points, other.data_image_size, &other.data_crop, other.data_mask_images, other.data_hand_points)
                != (run.data_points, run.data_image_size, &crop, run.data_mask_images, run.data_hand_points)
            {
                bail!("{}", what("demos' cloud size, image size, crop, image masking or hand points"));
            }
            members.push(other.model);
        }
        model = fpvnet::model::Policy::ensemble(members).context("--ensemble")?;
        eprintln!("ensemble of {} runs: {} and {}", a.ensemble.len() + 1, a.run.display(), a.ensemble.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", "));
    }
    let data_expert = a.shadow_expert.or(run.data_expert);
    // The demos' cloud size and image size are what the model was trained on: default to them,
    // refuse other cloud sizes (FPS from another count changes the point density it sees).
    let points = match (a.points, run.data_points) {
        (Some(p), Some(d)) if p != d => bail!("--points {p}: the run was trained on demos with {d} points per cloud; evaluate with --points {d} (or leave it out)"),
        (Some(p), _) => p,
        (None, d) => d.unwrap_or(4096),
    };
    if points < model.cfg().model.num_points {
        bail!("--points {points} is below the model's model.num_points = {}", model.cfg().model.num_points);
    }
    let render_size = a.render_size.or(run.data_image_size).unwrap_or(128);
    if render_size == 0 || render_size % model.cfg().model.image_size != 0 {
        bail!("--render-size {render_size} is not a multiple of the model's image size {}", model.cfg().model.image_size);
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
    if let Some(n) = a.execute {
        if n == 0 || n > model.actions_per_call() {
            bail!("--execute must be between 1 and the model's chunk length {}; found {n}", model.actions_per_call());
        }
    }
    let out = a.out.clone().unwrap_or_else(|| {
        let suffix = if appearance == split { String::new() } else { format!("-{appearance}-appearance") };
        a.run.join(format!("eval-{split}{suffix}"))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    eprintln!("evaluating `{}` on {} tasks x {} episodes ({} split, seeds from {}) on {}", model.cfg().name, tasks.len(), a.episodes, fpvnet::eval::rollout::split_label(split, appearance), a.seed, device.describe());
    match data_expert {
        Some(e) => eprintln!("shadow expert: {} (gain {}, commands capped at {}, {} approach)", if a.shadow_expert.is_some() { "--shadow-expert" } else { "the demos'" }, e.gain, e.max_action, e.approach().name()),
        None => eprintln!("shadow expert: the defaults (the training demos do not record their expert; --shadow-expert sets it)"),
    }
    if a.drive_expert {
        eprintln!("--drive-expert: the expert acts, the policy is only asked; success below is the expert's, action rmse and gripper agreement are the policy's");
    }
    let args = EvalArgs {
        tasks,
        episodes: a.episodes,
        split,
        appearance,
        seed: a.seed,
        render_size,
        num_points: points,
        crop,
        mask_images: run.data_mask_images,
        hand_points: run.data_hand_points,
        gif_dir: (!a.no_gif).then(|| out.clone()),
        device,
        execute: a.execute,
        expert: data_expert,
        drive_expert: a.drive_expert,
        fixed_noise: a.fixed_noise,
    };
    // Sharded runs write their share and stop here; --merge reads the shards instead of running.
    let t0 = std::time::Instant::now();
    let Some((report, episodes)) = crate::study::eval_episodes(a.shard.as_deref(), a.merge, &a.run, &model, &norm, &text, &args, &out)? else {
        return Ok(());
    };
    print!("{}", report.table());
    if !a.merge {
        let (n, secs) = (episodes.episodes.len(), t0.elapsed().as_secs_f64());
        println!("{n} episodes in {secs:.0} s ({:.1} episodes/min on {} threads)", n as f64 * 60.0 / secs.max(1e-9), rayon::current_num_threads());
    }
    let failures = report.failures();
    if !failures.is_empty() {
        print!("where the failures stopped (a noise-free scripted expert watching the policy's states):\n{failures}");
    }
    let md = if failures.is_empty() { report.markdown() } else { format!("{}\n## Failures\n\n```\n{failures}```\n", report.markdown()) };
    fpvnet::fsio::fault_point("eval:results");
    write_atomic(&out.join("results.md"), &md)?;
    let mut json = report.json();
    json["run"] = serde_json::json!(episodes.run);
    json["episodes"] = serde_json::to_value(&episodes.episodes)?;
    write_atomic(&out.join("results.json"), &serde_json::to_string_pretty(&json)?)?;
    let (rows, _, _) = report.rows();
    let labels: Vec<String> = rows.iter().map(|r| r.name.clone()).collect();
    let rates: Vec<f64> = rows.iter().map(|r| r.rate).collect();
    let cis: Vec<(f64, f64)> = rows.iter().map(|r| r.ci95).collect();
    fpvnet::plot::bars_png(&labels, &rates, &cis, &format!("{} ({} split)", model.cfg().name, a.split), &out.join("success.png"))?;
    println!("results: {}/results.md, results.json, success.png", out.display());
    Ok(())
}
