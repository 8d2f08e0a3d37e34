//! `fpv study`: runs a plan's grid of (variant, seed, unit) cells on demos collected once, resumably,
//! and writes `study.md`, `study.json` and `study.png`; `--shard I/N` runs a share of the cells and
//! `--merge` combines the shards' files. Also the shard / merge step of `fpv eval`.
//!
//! Output folder layout: `plan.toml` (copy) and `plan.lock.json` (the resolved plan later runs are
//! checked against), `data/<Task>.hdf5` (demos shared by all cells), `cells/<variant>/seed<S>/<unit>/`
//! (a `fpv train` run directory, plus `train.done.json` and `cell.json` when finished),
//! `shards/shard-I-of-N.json`, and the reports.

use crate::collect::{self, CollectArgs};
use crate::learn::load_episodes;
use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Parser};
use fpvnet::data::dataset::epoch_batches;
use fpvnet::data::hdf5::partial_path;
use fpvnet::eval::rollout::{all_jobs, evaluate_jobs, EvalArgs};
use fpvnet::eval::Report;
use fpvnet::sim::tasks::{all_tasks, task_by_name, tasks_in_group, TaskSpec};
use fpvnet::study::merge::{merge_eval, merge_study, shard_files, EvalShardFile, StudyShardFile};
use fpvnet::study::plan::Cell;
use fpvnet::study::{chart, fnv1a, write_atomic, CellResult, PaperNumbers, Plan, ResolvedPlan, Shard, StudyReport};
use fpvnet::train::{train, TrainArgs, STOP};
use fpvnet::Device;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Instant;

/// `fpv study`.
#[derive(Args, Debug)]
pub struct StudyCmd {
    /// The plan (studies/*.toml).
    #[arg(long)]
    pub plan: PathBuf,
    /// Output folder (demos, one run folder per cell, reports).
    #[arg(long)]
    pub out: PathBuf,
    /// Use the plan's [paper_scale] table and each variant's paper_config (the paper's sizes).
    #[arg(long)]
    pub paper_scale: bool,
    /// Run only shard I/N of the cells (0-based); `--shard` alone takes I/N from
    /// SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT or JOB_COMPLETION_INDEX/FPV_SHARD_COUNT.
    #[arg(long, num_args = 0..=1, default_missing_value = "env")]
    pub shard: Option<String>,
    /// Combine OUT/shards/shard-*-of-N.json into study.md, study.json and study.png.
    #[arg(long, conflicts_with_all = ["shard", "collect_only"])]
    pub merge: bool,
    /// With --merge: report the shards finished so far (the training seeds and units they cover,
    /// every variant of each) instead of refusing a missing shard.
    #[arg(long, requires = "merge")]
    pub partial: bool,
    /// Only collect the demos (with --shard: this shard's share of the tasks), then stop.
    #[arg(long)]
    pub collect_only: bool,
    /// cpu, gpu or auto.
    #[arg(long, default_value = "auto")]
    pub device: String,
}

/// `fpv collect`'s arguments on their own, to build them from an argument list.
#[derive(Parser)]
struct CollectOnly {
    #[command(flatten)]
    args: CollectArgs,
}

fn task_groups(g: &str) -> Result<Vec<(String, String)>> {
    let ts: Vec<&'static TaskSpec> = if g.eq_ignore_ascii_case("all") { all_tasks().iter().collect() } else { tasks_in_group(g)? };
    Ok(ts.iter().map(|t| (t.name.to_string(), t.group.to_string())).collect())
}

fn task_group(t: &str) -> Result<String> {
    Ok(task_by_name(t)?.group.to_string())
}

/// Reads and resolves the plan (paths relative to its folder) and checks every variant against
/// the demos' image size.
pub fn load_plan(path: &Path, paper_scale: bool) -> Result<(ResolvedPlan, PaperNumbers)> {
    let plan = Plan::load(path, paper_scale)?;
    let base = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let r = plan.resolve(base, paper_scale, &task_groups, &task_group).with_context(|| format!("plan {}", path.display()))?;
    for c in r.cells().iter().take(r.variants.len() * r.seeds.len() * r.units.len()) {
        let cfg = r.cell_config(c)?;
        if r.image_size % cfg.model.image_size != 0 {
            bail!(
                "plan {}: image_size {} is not a multiple of variant {}'s model.image_size {}",
                path.display(),
                r.image_size,
                c.variant,
                cfg.model.image_size
            );
        }
    }
    let paper = match &plan.paper_numbers {
        Some(p) => PaperNumbers::load(&base.join(p))?,
        None => PaperNumbers::default(),
    };
    Ok((r, paper))
}

/// A task's demo files with their noise seeds: `data/<Task>.hdf5` for a plan of one noise seed,
/// `data/<Task>-n<K>.hdf5` for K in 0..noise_seeds otherwise.
fn data_files(plan: &ResolvedPlan, out: &Path, task: &str) -> Vec<(u64, PathBuf)> {
    let dir = out.join("data");
    match plan.collect.noise_seeds {
        1 => vec![(0, dir.join(format!("{task}.hdf5")))],
        n => (0..n).map(|k| (k, dir.join(format!("{task}-n{k}.hdf5")))).collect(),
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "unknown".into())
}

/// Collects `task`'s demos (one file per noise seed) unless they exist.
fn ensure_demos(plan: &ResolvedPlan, out: &Path, task: &str) -> Result<()> {
    for (k, path) in data_files(plan, out, task) {
        ensure_demo_file(plan, out, task, k, &path)?;
        if STOP.load(Ordering::Relaxed) {
            break;
        }
    }
    Ok(())
}

/// Collects one demo file of `task` (noise seed `noise_seed`) unless it exists, under a lock file
/// so that shards sharing a folder collect each once. A lock left by a dead process on this host
/// is taken over.
fn ensure_demo_file(plan: &ResolvedPlan, out: &Path, task: &str, noise_seed: u64, path: &Path) -> Result<()> {
    let lock = path.with_extension("hdf5.lock");
    let mut said = false;
    loop {
        if path.exists() {
            return Ok(());
        }
        std::fs::create_dir_all(path.parent().unwrap_or(out))?;
        match std::fs::OpenOptions::new().write(true).create_new(true).open(&lock) {
            Ok(mut f) => {
                use std::io::Write;
                writeln!(f, "{} {}", hostname(), std::process::id())?;
                break;
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                let holder = std::fs::read_to_string(&lock).unwrap_or_default();
                let mut it = holder.split_whitespace();
                let (host, pid) = (it.next().unwrap_or(""), it.next().and_then(|p| p.parse::<u32>().ok()));
                if host == hostname() && pid.is_some_and(|p| !Path::new(&format!("/proc/{p}")).exists()) {
                    eprintln!("[study] {}: taking over the lock of process {} (no longer running)", task, pid.unwrap_or(0));
                    let _ = std::fs::remove_file(&lock);
                    continue;
                }
                if !said {
                    eprintln!("[study] {task}: another process collects it ({} holds {}); waiting. Delete the lock if that process is gone.", holder.trim(), lock.display());
                    said = true;
                }
                std::thread::sleep(std::time::Duration::from_secs(5));
            }
            Err(e) => return Err(anyhow!("creating {}: {e}", lock.display())),
        }
    }
    let resume = partial_path(path).exists();
    let of_seed = if plan.collect.noise_seeds > 1 { format!(" (noise seed {noise_seed})") } else { String::new() };
    eprintln!("[study] collecting {} demos of {task}{of_seed}{}", plan.demos, if resume { " (resuming)" } else { "" });
    // Parsed like the command line, so that fields added to `fpv collect` keep their defaults.
    let mut argv: Vec<String> = vec!["collect".into(), "--task".into(), task.into(), "--out".into(), path.display().to_string()];
    for (k, v) in [("--demos", plan.demos), ("--image-size", plan.image_size), ("--points", plan.points)] {
        argv.extend([k.to_string(), v.to_string()]);
    }
    argv.extend(["--split".into(), "train".into(), "--seed".into(), plan.collect_seed.to_string(), "--crop".into(), "kitchen".into()]);
    let c = &plan.collect;
    for (k, v) in [
        ("--noise-seed", noise_seed.to_string()),
        ("--expert-gain", c.expert_gain.to_string()),
        ("--expert-max-action", c.expert_max_action.to_string()),
        ("--expert-approach", c.expert_approach.clone()),
        ("--valid-fraction", c.valid_fraction.to_string()),
    ] {
        argv.extend([k.to_string(), v]);
    }
    if resume {
        argv.push("--resume".into());
    }
    let args = CollectOnly::try_parse_from(&argv).map_err(|e| anyhow!("building the collect arguments {argv:?}: {e}"))?.args;
    let r = collect::run(&args);
    let _ = std::fs::remove_file(&lock);
    r
}

/// A cell's training time and last mean loss from its `metrics.jsonl`: the `seconds` of every
/// `epoch_end` and `segment_end` line (each covers one call's part of an epoch, so a resumed run
/// is counted once), and the `mean_loss` of the last of them.
fn train_cost(dir: &Path) -> (f64, f32) {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap_or_default();
    let (mut secs, mut loss) = (0.0, f32::NAN);
    for v in text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()) {
        if let Some(s) = v.get("seconds").and_then(|x| x.as_f64()) {
            secs += s;
            loss = v.get("mean_loss").and_then(|x| x.as_f64()).unwrap_or(f64::NAN) as f32;
        }
    }
    (secs, loss)
}

enum CellEnd {
    Done(CellResult),
    Interrupted,
}

fn run_cell(plan: &ResolvedPlan, out: &Path, cell: &Cell, device: Device, text: &fpvnet::text::TextEncoder, gifs: bool) -> Result<CellEnd> {
    let dir = cell.dir(out);
    let unit = plan.unit(&cell.unit)?;
    let mut cfg = plan.cell_config(cell)?;
    let done_marker = dir.join("train.done.json");
    let mut steps_done = None;
    if let Ok(t) = std::fs::read_to_string(&done_marker) {
        steps_done = serde_json::from_str::<serde_json::Value>(&t).ok().and_then(|v| v["steps"].as_u64());
    }
    let steps_done = match steps_done {
        Some(s) => s,
        None => {
            let files: Vec<PathBuf> = unit.tasks.iter().flat_map(|t| data_files(plan, out, t)).map(|(_, p)| p).collect();
            let episodes = load_episodes(&files, &cfg)?;
            let max_steps = plan.steps;
            if let Some(s) = plan.steps {
                // Steps become epochs so that the learning-rate schedule spans the training.
                let samples: usize = episodes.iter().map(|e| e.len()).sum();
                let per_epoch = epoch_batches(samples, cfg.train.batch_size, cfg.train.seed, 0, true).len().max(1) as u64;
                cfg.train.epochs = s.div_ceil(per_epoch) as usize;
            }
            let resume = dir.join(fpvnet::train::MODEL_FILE).exists();
            let s = train(TrainArgs { config: cfg.clone(), episodes, out: dir.clone(), device, resume, max_steps, init: None, progress: true, profile_steps: 0 }, text)
                .with_context(|| format!("training cell {}", cell.label()))?;
            let finished = max_steps.map_or(s.epochs >= cfg.train.epochs, |m| s.steps >= m);
            if !finished {
                return Ok(CellEnd::Interrupted);
            }
            write_atomic(&done_marker, &serde_json::json!({"steps": s.steps, "epochs": s.epochs}).to_string())?;
            s.steps
        }
    };
    if STOP.load(Ordering::Relaxed) {
        return Ok(CellEnd::Interrupted);
    }
    let run = fpvnet::train::open_run(&dir, device, true)?;
    let (model, norm, trained_text, run_expert) = (run.model, run.normalizer, run.text_encoder, run.data_expert);
    if trained_text != text.fingerprint() {
        bail!("cell {} was trained with text encoder {trained_text}, the one loaded now is {}", cell.label(), text.fingerprint());
    }
    let specs: Vec<&'static TaskSpec> = unit.tasks.iter().map(|t| task_by_name(t)).collect::<Result<_, _>>()?;
    let split: fpvnet::sim::Split = plan.split.parse()?;
    let args = EvalArgs {
        tasks: specs,
        episodes: plan.episodes,
        split,
        appearance: split,
        seed: plan.eval_seed,
        render_size: plan.image_size,
        num_points: plan.points,
        // A study collects its demos with collect's default crop.
        crop: fpvnet::data::PointCrop::Kitchen,
        mask_images: false,
        hand_points: 0,
        gif_dir: gifs.then(|| dir.join("gifs")),
        device,
        execute: plan.execute,
        expert: run_expert,
        drive_expert: false,
        fixed_noise: false,
    };
    let t0 = Instant::now();
    let episodes = evaluate_jobs(&model, &norm, text, &args, &all_jobs(&args), true).with_context(|| format!("evaluating cell {}", cell.label()))?;
    let (train_seconds, last_loss) = train_cost(&dir);
    let r = CellResult {
        variant: cell.variant.clone(),
        seed: cell.seed,
        unit: cell.unit.clone(),
        train_steps: steps_done,
        last_loss,
        train_seconds,
        eval_seconds: t0.elapsed().as_secs_f64(),
        episodes,
    };
    write_atomic(&dir.join("cell.json"), &serde_json::to_string_pretty(&r)?)?;
    Ok(CellEnd::Done(r))
}

fn read_cell(dir: &Path) -> Result<Option<CellResult>> {
    let p = dir.join("cell.json");
    match std::fs::read_to_string(&p) {
        Ok(t) => Ok(Some(serde_json::from_str(&t).map_err(|e| anyhow!("{}: {e}", p.display()))?)),
        Err(_) => Ok(None),
    }
}

/// The reports of `cells`: of the whole `plan`, or with `partial` of the part they cover
/// (`ResolvedPlan::covering`, `StudyReport::build_partial`).
fn write_reports(out: &Path, plan: &ResolvedPlan, cells: &[CellResult], paper: &PaperNumbers, partial: bool) -> Result<()> {
    let report = if partial {
        StudyReport::build_partial(&plan.covering(&cells.iter().map(|c| (c.seed, c.unit.clone())).collect::<Vec<_>>()), cells, paper)?
    } else {
        StudyReport::build(plan, cells, paper)?
    };
    write_atomic(&out.join("study.json"), &serde_json::to_string_pretty(&report)?)?;
    write_atomic(&out.join("study.md"), &report.markdown())?;
    chart::grouped_bars_png(&report, &out.join("study.png"))?;
    print!("{}", report.markdown());
    println!("reports: {0}/study.md, {0}/study.json, {0}/study.png", out.display());
    Ok(())
}

fn fmt_secs(s: f64) -> String {
    let s = s.max(0.0) as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

/// Checks the stored plan against this one (refusing a change that would invalidate finished
/// work), then stores this one.
fn lock_plan(out: &Path, plan: &ResolvedPlan, plan_file: &Path) -> Result<()> {
    let lock = out.join("plan.lock.json");
    if let Ok(text) = std::fs::read_to_string(&lock) {
        let old: ResolvedPlan = serde_json::from_str(&text).map_err(|e| anyhow!("{}: {e}", lock.display()))?;
        let data = old.tasks.iter().flat_map(|(t, _)| data_files(&old, out, t)).any(|(_, p)| p.exists() || partial_path(&p).exists());
        let cells = old.cells();
        let started = |v: &str| cells.iter().any(|c| (v.is_empty() || c.variant == v) && c.dir(out).join("config.toml").exists());
        let finished = cells.iter().any(|c| c.dir(out).join("cell.json").exists());
        old.check_compatible(plan, data, &started, finished).with_context(|| format!("{} was made by another plan", out.display()))?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write_atomic(&lock, &serde_json::to_string_pretty(plan)?)?;
    let text = std::fs::read_to_string(plan_file)?;
    write_atomic(&out.join("plan.toml"), &text)
}

fn install_ctrlc() {
    let _ = ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!(
            "\ninterrupted: checkpointing the running cell (a cell being evaluated finishes its episodes first, up to a few minutes; Ctrl-C again to quit now and redo that evaluation later); run the same command to resume"
        );
    });
}

/// Runs `fpv study`.
pub fn run(a: &StudyCmd) -> Result<()> {
    let (plan, paper) = load_plan(&a.plan, a.paper_scale)?;
    let gifs = Plan::load(&a.plan, a.paper_scale)?.gifs;
    if a.merge {
        let cells = merge_study(&shard_files(&a.out.join("shards"))?, &plan, a.partial)?;
        return write_reports(&a.out, &plan, &cells, &paper, a.partial);
    }
    let shard = a.shard.as_deref().map(Shard::from_arg).transpose()?.unwrap_or(Shard::ALL);
    lock_plan(&a.out, &plan, &a.plan)?;
    let cells: Vec<Cell> = plan.cells().into_iter().filter(|c| shard.owns(c.index)).collect();
    // The demos this process needs: its share of the tasks (--collect-only) or its cells' tasks.
    let tasks: Vec<String> = if a.collect_only {
        plan.tasks.iter().enumerate().filter(|(i, _)| shard.owns(*i)).map(|(_, t)| t.0.clone()).collect()
    } else {
        let mut v: Vec<String> = Vec::new();
        for c in &cells {
            for t in &plan.unit(&c.unit)?.tasks {
                if !v.contains(t) {
                    v.push(t.clone());
                }
            }
        }
        v
    };
    install_ctrlc();
    for t in &tasks {
        ensure_demos(&plan, &a.out, t)?;
        if STOP.load(Ordering::Relaxed) {
            bail!("interrupted while collecting; run the same command to resume");
        }
    }
    if a.collect_only {
        println!("collected {} task(s) into {}", tasks.len(), a.out.join("data").display());
        return Ok(());
    }
    let device = Device::from_name(&a.device)?;
    let text = fpvnet::text::TextEncoder::load_default().context("loading the text encoder (run `make setup`)")?;
    let total = cells.len();
    let mut results: Vec<CellResult> = Vec::new();
    let (t_start, mut ran) = (Instant::now(), 0usize);
    for (k, cell) in cells.iter().enumerate() {
        if let Some(r) = read_cell(&cell.dir(&a.out))? {
            results.push(r);
            continue;
        }
        let left = total - results.len();
        let eta = if ran == 0 {
            "ETA after the first cell".to_string()
        } else {
            let per = t_start.elapsed().as_secs_f64() / ran as f64;
            format!("{} per cell, ~{} left", fmt_secs(per), fmt_secs(per * left as f64))
        };
        let stage = if cell.dir(&a.out).join("train.done.json").exists() {
            "evaluating"
        } else if cell.dir(&a.out).join(fpvnet::train::MODEL_FILE).exists() {
            "resuming training"
        } else {
            "training"
        };
        eprintln!(
            "[study {}{}] cell {}/{total} ({}): {stage}; {} done, {} ran in this process in {}, {eta}",
            plan.name,
            if shard.count > 1 { format!(" shard {shard}") } else { String::new() },
            k + 1,
            cell.label(),
            results.len(),
            ran,
            fmt_secs(t_start.elapsed().as_secs_f64())
        );
        match run_cell(&plan, &a.out, cell, device, &text, gifs)? {
            CellEnd::Done(r) => {
                eprintln!("[study] {}: {}/{} episodes succeeded", cell.label(), r.episodes.iter().filter(|e| e.success).count(), r.episodes.len());
                results.push(r);
                ran += 1;
            }
            CellEnd::Interrupted => {
                println!("stopped in cell {}: run the same command to resume", cell.label());
                return Ok(());
            }
        }
    }
    if shard.count > 1 {
        let f = StudyShardFile { fingerprint: plan.fingerprint(), plan: plan.clone(), shard, cells: results };
        let p = a.out.join("shards").join(format!("{}.json", shard.file_stem()));
        write_atomic(&p, &serde_json::to_string_pretty(&f)?)?;
        println!("shard {shard}: {total} cells -> {}; when every shard is done: fpv study --plan {} --out {} --merge", p.display(), a.plan.display(), a.out.display());
        return Ok(());
    }
    write_reports(&a.out, &plan, &results, &paper, false)
}

/// Fingerprint of a trained run: its config and EMA weights.
pub fn run_fingerprint(run: &Path) -> Result<String> {
    let mut bytes = std::fs::read(run.join("config.toml")).with_context(|| format!("reading {}/config.toml", run.display()))?;
    bytes.extend(std::fs::read(run.join(fpvnet::train::EMA_FILE)).with_context(|| format!("reading {}/{}", run.display(), fpvnet::train::EMA_FILE))?);
    Ok(format!("{:016x}", fnv1a(&bytes)))
}

/// `fpv eval`'s episodes for `--shard` / `--merge`: runs this shard's share (writing
/// OUT/shard-I-of-N.json and returning None when there is more than one shard), merges the shard
/// files in `out` (`merge`), or runs everything; returns the report and its episodes otherwise.
#[allow(clippy::too_many_arguments)]
pub fn eval_episodes(
    shard: Option<&str>,
    merge: bool,
    run: &Path,
    model: &fpvnet::model::Policy,
    norm: &fpvnet::data::dataset::Normalizer,
    text: &fpvnet::text::TextEncoder,
    args: &EvalArgs,
    out: &Path,
) -> Result<Option<(Report, EvalShardFile)>> {
    let file = |shard: Shard, episodes: Vec<fpvnet::eval::EpisodeResult>| EvalShardFile {
        run: String::new(),
        model: model.cfg().name.clone(),
        tasks: args.tasks.iter().map(|t| (t.name.to_string(), t.group.to_string())).collect(),
        episodes_per_task: args.episodes,
        split: args.split_label(),
        seed: args.seed,
        render_size: args.render_size,
        points: args.num_points,
        execute: args.execute,
        fixed_noise: args.fixed_noise,
        shard,
        episodes,
    };
    let fp = run_fingerprint(run)?;
    let f = if merge {
        let merged = merge_eval(&shard_files(out)?)?;
        let mut want = file(Shard::ALL, merged.episodes.clone());
        want.run = fp;
        if let Some((found, expected)) = merged.first_difference(&want) {
            bail!(
                "the shards in {} do not match this command: {} ({}) is {} in the shards, {} here",
                out.display(),
                found.what,
                found.flag,
                found.value,
                expected.value
            );
        }
        merged
    } else {
        let shard = shard.map(Shard::from_arg).transpose()?.unwrap_or(Shard::ALL);
        let jobs: Vec<(usize, usize)> = all_jobs(args).into_iter().enumerate().filter(|(j, _)| shard.owns(*j)).map(|(_, x)| x).collect();
        if shard.count > 1 {
            eprintln!("shard {shard}: {} of {} episodes", jobs.len(), args.tasks.len() * args.episodes);
        }
        let episodes = evaluate_jobs(model, norm, text, args, &jobs, true)?;
        let mut f = file(shard, episodes);
        f.run = fp;
        if shard.count > 1 {
            let p = out.join(format!("{}.json", shard.file_stem()));
            write_atomic(&p, &serde_json::to_string_pretty(&f)?)?;
            println!("shard {shard}: {} episodes -> {}; when every shard is done, run the same command with --merge instead of --shard", f.episodes.len(), p.display());
            return Ok(None);
        }
        f
    };
    let report = Report::from_episodes(&f.model, &f.split, f.seed, &f.tasks, &f.episodes);
    Ok(Some((report, f)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run shorter than one epoch (the Doors cells of the fusion study: 2000 steps of a
    /// 3000-step epoch) has only `segment_end` lines; a resumed one has one per call, each with
    /// its own time.
    #[test]
    fn train_cost_counts_epoch_and_segment_lines() {
        let dir = std::env::temp_dir().join(format!("fpv-train-cost-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let lines = [
            r#"{"step":1,"epoch":1,"loss":2.0}"#,
            r#"{"segment_end":1,"epoch":1,"mean_loss":2.0,"seconds":1.5}"#,
            r#"{"step":2,"epoch":1,"loss":1.0}"#,
            r#"{"epoch_end":1,"mean_loss":1.5,"seconds":2.0}"#,
            r#"{"step":3,"epoch":2,"loss":0.5}"#,
            r#"{"segment_end":3,"epoch":2,"mean_loss":0.5,"seconds":0.25}"#,
        ];
        std::fs::write(dir.join("metrics.jsonl"), lines.join("\n") + "\n").unwrap();
        assert_eq!(train_cost(&dir), (3.75, 0.5));
        std::fs::write(dir.join("metrics.jsonl"), lines[..2].join("\n")).unwrap();
        assert_eq!(train_cost(&dir), (1.5, 2.0));
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Every plan shipped in `studies/` resolves, with every cell's config, at its default scale
    /// and (where it has a `[paper_scale]` table) at the paper's: a renamed config field or task
    /// group breaks this test rather than the first `fpv study` a user starts.
    #[test]
    fn every_shipped_plan_resolves() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("studies");
        let mut plans = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue; // studies/results/ holds finished shards, not plans
            }
            let text = std::fs::read_to_string(&path).unwrap();
            if !text.contains("[[variants]]") {
                continue; // paper.toml holds the paper's numbers, not a plan
            }
            for paper_scale in [false, true] {
                if paper_scale && !text.contains("[paper_scale]") {
                    continue;
                }
                let (r, _) = load_plan(&path, paper_scale).unwrap_or_else(|e| panic!("{} (paper_scale {paper_scale}): {e:#}", path.display()));
                assert!(!r.cells().is_empty(), "{}", path.display());
                for c in r.cells() {
                    r.cell_config(&c).unwrap_or_else(|e| panic!("{} cell {}: {e:#}", path.display(), c.label()));
                }
            }
            plans += 1;
        }
        assert!(plans >= 5, "expected the shipped plans (smoke, fusion, fusion_drawer, tokens, baselines) in {}; found {plans}", dir.display());
    }
}
