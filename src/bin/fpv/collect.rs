//! `fpv collect`: runs a task's scripted expert in fresh kitchens and stores the successful
//! episodes, with every observation, as an HDF5 file in the robomimic layout.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use fpvnet::data::hdf5::{partial_path, DemoWriter};
use fpvnet::data::{EnvArgs, Episode, Frame, Proprio, Step};
use fpvnet::sim::camera::CameraConfig;
use fpvnet::sim::pointcloud::{Aabb, Observer, PointCloudConfig, KITCHEN_WORKSPACE};
use fpvnet::sim::{task_by_name, tasks_in_group, Env, Expert, Split, CONTROL_HZ};

/// Arguments of `fpv collect`.
#[derive(Args, Debug, Clone)]
pub struct CollectArgs {
    /// Task name (see `fpv tasks`); `--out` is then the HDF5 file.
    #[arg(long, conflicts_with = "group", required_unless_present = "group")]
    pub task: Option<String>,
    /// Task group (e.g. Drawer): every task of it, one file each, `--out` is then a folder.
    #[arg(long)]
    pub group: Option<String>,
    /// Successful demonstrations to keep per task.
    #[arg(long, default_value_t = 50)]
    pub demos: usize,
    /// Scene split: train or eval.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Seed of the first attempt; attempt i uses seed + i (scene, initial state and expert noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output HDF5 file (with --task) or folder (with --group).
    #[arg(long)]
    pub out: PathBuf,
    /// Image width and height.
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    /// Points per stored point cloud.
    #[arg(long, default_value_t = 4096)]
    pub points: usize,
    /// Workspace crop in the robot base frame: xmin,ymin,zmin,xmax,ymax,zmax (metres), or `none`.
    #[arg(long, default_value = "kitchen", value_parser = parse_crop)]
    pub crop: Crop,
    /// Continue `<out>.partial` left by an interrupted run instead of starting over.
    #[arg(long)]
    pub resume: bool,
    /// Give up after this many attempts per task (default: 2 x demos + 10).
    #[arg(long)]
    pub max_attempts: Option<usize>,
    /// With --group: collect only shard I/N of its tasks (0-based; task j goes to shard j % N);
    /// `--shard` alone takes I/N from SLURM or Kubernetes (see README).
    #[arg(long, num_args = 0..=1, default_missing_value = "env")]
    pub shard: Option<String>,
}

/// A `--crop` value: a box, or none.
#[derive(Debug, Clone, Copy)]
pub struct Crop(pub Option<Aabb>);

/// Parses `--crop`: `kitchen` (the default workspace), `none`, or six comma-separated numbers.
pub fn parse_crop(s: &str) -> Result<Crop, String> {
    match s {
        "kitchen" => Ok(Crop(Some(KITCHEN_WORKSPACE))),
        "none" => Ok(Crop(None)),
        _ => s.parse::<Aabb>().map(|b| Crop(Some(b))),
    }
}

/// Builds the environment, with the valid names in the error for a bad task or split.
pub fn make_env(task: &str, seed: u64, split: &str) -> Result<Env> {
    let split: Split = split.parse()?;
    task_by_name(task)?;
    Env::new(task, seed, split).with_context(|| format!("building the {task} kitchen for seed {seed}"))
}

/// The scripted expert for `env` (its noise drawn from the episode's seed).
pub fn make_expert(env: &Env) -> Result<ExpertPolicy> {
    Ok(ExpertPolicy(Expert::new(env, env.seed())))
}

/// The scripted expert behind one `act` call, so render/collect/bench share it.
pub struct ExpertPolicy(Expert);

impl ExpertPolicy {
    /// The next action.
    pub fn act(&mut self, env: &Env) -> [f32; 7] {
        self.0.action(env)
    }
}

/// Proprioception in the dataset's f32 layout (world frame, quaternion w-x-y-z as MuJoCo's).
pub fn proprio(env: &Env) -> Proprio {
    let p = env.proprio();
    Proprio {
        eef_pos: p.eef_pos.map(|x| x as f32),
        eef_quat: p.eef_quat.map(|x| x as f32),
        gripper_qpos: p.gripper_qpos.map(|x| x as f32),
        joint_pos: p.joint_pos.iter().map(|&x| x as f32).collect(),
    }
}

/// Runs `fpv collect`.
pub fn run(args: &CollectArgs) -> Result<()> {
    let _: Split = args.split.parse()?;
    if args.demos == 0 {
        bail!("--demos must be at least 1");
    }
    if args.image_size == 0 || args.points == 0 {
        bail!("--image-size and --points must be at least 1 (got {} and {})", args.image_size, args.points);
    }
    match (&args.task, &args.group) {
        (Some(task), None) => {
            task_by_name(task)?;
            if let Some(s) = args.shard.as_deref().map(fpvnet::study::Shard::from_arg).transpose()?.filter(|s| s.count > 1) {
                bail!("--shard {s} splits a --group's tasks among shards; with --task there is one task to collect");
            }
            collect_task(task, &args.out, args)
        }
        (None, Some(group)) => {
            let shard = args.shard.as_deref().map(fpvnet::study::Shard::from_arg).transpose()?.unwrap_or(fpvnet::study::Shard::ALL);
            let tasks: Vec<_> = tasks_in_group(group)?.into_iter().enumerate().filter(|(j, _)| shard.owns(*j)).map(|(_, t)| t).collect();
            std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
            for t in tasks {
                collect_task(t.name, &args.out.join(format!("{}.hdf5", t.name)), args)?;
            }
            Ok(())
        }
        _ => bail!("give exactly one of --task NAME or --group G"),
    }
}

fn collect_task(task: &str, out: &Path, args: &CollectArgs) -> Result<()> {
    let cams = CameraConfig::square(args.image_size);
    let pc = PointCloudConfig { num_points: args.points, crop: args.crop.0, ..Default::default() };
    let env_args = EnvArgs {
        task: task.to_string(),
        split: args.split.clone(),
        seed: args.seed,
        camera_names: cams.names.clone(),
        image_height: cams.height,
        image_width: cams.width,
        num_points: pc.num_points,
        control_freq: CONTROL_HZ,
    };
    let mut writer = if args.resume {
        DemoWriter::resume(out, &env_args)?
    } else {
        DemoWriter::create(out, &env_args)?
    };
    // A resumed run continues after the last seed it stored, so no scene is used twice.
    let first_seed = writer.last_seed().map_or(args.seed, |s| s + 1);
    let max_attempts = args.max_attempts.unwrap_or(2 * args.demos + 10);
    let bar = ProgressBar::new(args.demos as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} demos {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(task.to_string());
    bar.set_position(writer.num_demos() as u64);
    let start = Instant::now();
    let (mut attempts, mut steps) = (0usize, 0usize);
    let mut kept = writer.num_demos();
    let kept_before = kept;
    // Compressing and writing a demo takes about as long as simulating it, so a second thread
    // writes demo k while this one simulates k + 1 (HDF5 calls stay on that one thread). The
    // channel holds one demo, bounding memory to three episodes.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Episode>(1);
    let wbar = bar.clone();
    let written: Result<DemoWriter> = std::thread::scope(|scope| {
        let handle = scope.spawn(move || -> Result<DemoWriter> {
            for ep in rx {
                writer.write_demo(&ep)?;
                wbar.inc(1);
            }
            Ok(writer)
        });
        let mut failure = None;
        while kept < args.demos {
            if attempts >= max_attempts {
                failure = Some(anyhow::anyhow!(
                    "{task}: only {kept} of {} demos succeeded in {attempts} attempts; the finished ones are in {}",
                    args.demos,
                    partial_path(out).display()
                ));
                break;
            }
            let seed = first_seed + attempts as u64;
            attempts += 1;
            let (ep, len) = match run_episode(task, seed, &args.split, &cams, &pc) {
                Ok(r) => r,
                Err(e) => {
                    failure = Some(e);
                    break;
                }
            };
            steps += len;
            if let Some(ep) = ep {
                // A send fails only when the writer thread stopped on an error; join reports it.
                if tx.send(ep).is_err() {
                    break;
                }
                kept += 1;
            }
            bar.set_message(format!("{attempts} attempts, {:.0} steps/s", steps as f64 / start.elapsed().as_secs_f64()));
        }
        drop(tx);
        let w = handle.join().map_err(|_| anyhow::anyhow!("{task}: the HDF5 writer thread panicked"))?;
        match failure {
            Some(e) => {
                bar.abandon();
                // The demos already written stay in the .partial file (flushed per demo); a file
                // with none is removed so that the next run need not --resume an empty file.
                drop(w);
                if kept_before == 0 && kept == 0 {
                    let _ = std::fs::remove_file(partial_path(out));
                }
                Err(e)
            }
            None => w,
        }
    });
    let writer = written?;
    bar.finish();
    let n = writer.num_demos();
    let path = writer.finish()?;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{task}: {n} demos ({attempts} attempts, {steps} steps, {:.0} steps/s in this run) -> {}",
        steps as f64 / secs.max(1e-9),
        path.display()
    );
    Ok(())
}

/// One expert episode with full observations and its length; `None` when the expert failed (not
/// kept).
pub fn run_episode(
    task: &str,
    seed: u64,
    split: &str,
    cams: &CameraConfig,
    pc: &PointCloudConfig,
) -> Result<(Option<Episode>, usize)> {
    let mut env = make_env(task, seed, split)?;
    // Each seed is a different kitchen (a different model), so the renderer is per episode.
    let mut observer = Observer::new(env.model(), cams, pc).context("opening the headless renderer")?;
    let mut expert = make_expert(&env)?;
    let mut ep = Episode::new(&cams.names, cams.height, cams.width);
    ep.model_file = env.mjcf().to_string();
    ep.lang = env.instruction().to_string();
    ep.seed = Some(seed);
    loop {
        let obs = observer.observe(env.data_mut()).with_context(|| format!("{task} seed {seed}: rendering"))?;
        let state = env.state();
        let proprio = proprio(&env);
        let action = expert.act(&env);
        let r = env.step(&action);
        let step = Step {
            frames: obs.views.into_iter().map(|v| Frame { rgb: v.rgb, depth: v.depth }).collect(),
            point_cloud: obs.point_cloud,
            proprio,
            action,
            state,
            reward: if r.success { 1.0 } else { 0.0 },
            done: r.done,
        };
        ep.push(&step)?;
        if r.done {
            let len = ep.len();
            return Ok((if r.success { Some(ep) } else { None }, len));
        }
    }
}
