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
use fpvnet::sim::pointcloud::{Aabb, Observer, PointCloudConfig, COUNTER_FRONT, KITCHEN_WORKSPACE};
use fpvnet::sim::{task_by_name, tasks_in_group, Env, Expert, Split, CONTROL_HZ};
use fpvnet::sim::expert::Approach;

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
    /// Workspace crop in the robot base frame: `kitchen` (the whole workspace), `counter` (the
    /// counter front: drawers, cabinet fronts and the hand, without the fixtures behind them),
    /// xmin,ymin,zmin,xmax,ymax,zmax (metres), or `none`.
    #[arg(long, default_value = "kitchen", value_parser = parse_crop)]
    pub crop: Crop,
    /// Store every image pixel that the cloud drops (nothing hit, or outside --crop) black, so the
    /// images show only what the cloud holds: with `--crop counter` the agent views no longer show
    /// the fixtures behind the counter. Recorded in the file; `fpv eval` masks the same way.
    #[arg(long)]
    pub mask_images: bool,
    /// Of the --points, sample this many among the cropped points within 12 cm of the hand and
    /// store them last, so the geometry a grasp depends on is dense (the others cover the crop as
    /// before). Recorded in the file; `fpv eval` samples the same way. 0: off.
    #[arg(long, default_value_t = 0)]
    pub hand_points: usize,
    /// Continue `<out>.partial` left by an interrupted run instead of starting over.
    #[arg(long)]
    pub resume: bool,
    /// Give up after this many attempts per task (default: 2 x demos + 10).
    #[arg(long)]
    pub max_attempts: Option<usize>,
    /// Which expert action a demo stores: `clean` (the script's command; the noisy one is
    /// executed, DART-style) or `executed` (the noisy command itself, as before 2026-12-16).
    #[arg(long, default_value = "clean", value_parser = ["clean", "executed"])]
    pub record: String,
    /// Std of the expert's action noise on the motion components, in action units.
    #[arg(long, default_value_t = 0.04)]
    pub noise: f64,
    /// Which noise the expert draws: 0 (the default) from each attempt's scene seed; another
    /// value gives other noise in the same kitchens, so files collected with --noise-seed 0, 1, ...
    /// and one --seed hold several differently perturbed demos of each kitchen (DART coverage).
    #[arg(long, default_value_t = 0)]
    pub noise_seed: u64,
    /// Rotate the part each instruction names by this many places among the task's choices, in
    /// the same kitchens: the drawer of OpenDrawer/CloseDrawer (1 asks for the other one), the
    /// burner of TurnOnStove/TurnOffStove (of 4), the direction of TurnSinkSpout. Files of one
    /// --seed with shifts 0 and 1 pair every kitchen with both instructions, so that a policy
    /// cannot tell the side from the layout alone. Other tasks ignore it.
    #[arg(long, default_value_t = 0)]
    pub part_shift: usize,
    /// Start each demo with a detour: for its first k steps (k drawn per attempt from 0..=K) the
    /// hand is driven as if to a part on a random side (sideways at --expert-max-action, out
    /// from the counter and down), while the demo records what the expert would command from
    /// each of those states. The data then shows the way to the named part
    /// from a hand that set off towards another one, so the instruction decides every step's
    /// label rather than only the first few (the side a policy takes is otherwise settled in its
    /// first chunk and never corrected). Measured on the Drawer demo recipe with K = 15 it made
    /// policies worse (50.5% against 66.75%, EXPERIMENTS.md session 24), and the expert failed
    /// 4-24% of the detoured attempts (not kept). 0 (the default): no detour. Not with --policy
    /// (the policy drives there).
    #[arg(long, default_value_t = 0, value_name = "K", conflicts_with = "policy")]
    pub detour: usize,
    /// Demos with a missed grasp and its recovery: in this fraction of attempts (drawn per
    /// attempt) the hand, coming down onto a handle, closes 1.2-4 cm short of it and pulls back
    /// 5-12 steps with nothing in its fingers, before the expert takes over again; the demo
    /// records what the expert commands from each of those states (go back, open, grasp), so a
    /// policy sees how to recover from the miss its own failures end in (Drawer policies that
    /// pull back empty: EXPERIMENTS.md session 28). Tasks without a grasp ignore it. 0 (the
    /// default): none. Not with --policy.
    #[arg(long, default_value_t = 0.0, value_name = "P", conflicts_with = "policy")]
    pub miss_grasp: f64,
    /// The expert's tracking gain: the fraction of the remaining error to each target that one
    /// step asks for (lower: slower, smoother, longer demos).
    #[arg(long, default_value_t = fpvnet::sim::expert::DEFAULT_GAIN)]
    pub expert_gain: f64,
    /// Cap on each motion component of the expert's command (1: the controller's full 5 cm and
    /// 0.5 rad per step).
    #[arg(long, default_value_t = 1.0)]
    pub expert_max_action: f64,
    /// How the expert approaches the handle (Drawer tasks; others always use waypoints):
    /// `waypoints` (a point above it, then down), `funnel` (one target that descends as the
    /// hand comes over the handle: a continuous command) or `push` (waypoints for OpenDrawer;
    /// CloseDrawer pushes the drawer front with the closed hand, no grasp); see
    /// `sim::expert::Approach`.
    #[arg(long, default_value = "waypoints", value_parser = Approach::NAMES)]
    pub expert_approach: String,
    /// Replace an existing output file (without it, an existing `.hdf5` is never overwritten).
    #[arg(long)]
    pub force: bool,
    /// Fraction of demos listed in `mask/valid` (every 1/f-th one); the rest go to `mask/train`.
    #[arg(long, default_value_t = fpvnet::data::hdf5::DEFAULT_VALID_FRACTION)]
    pub valid_fraction: f64,
    /// With --group: collect only shard I/N of its tasks (0-based; task j goes to shard j % N);
    /// `--shard` alone takes I/N from SLURM or Kubernetes (see README).
    #[arg(long, num_args = 0..=1, default_missing_value = "env")]
    pub shard: Option<String>,
    /// Episodes simulated at once (default: every core). The demos, their order and the file's
    /// contents do not depend on it: attempts run in waves of N seeds and are kept in seed order.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// DAgger: a training run (its EMA policy) acts instead of the expert, and every state it
    /// visits is labelled with the chunk of actions the scripted expert (in the style the
    /// --expert-* flags give, without noise) would execute from there, found by looking ahead in
    /// the simulator (`action_chunks` in the file; training learns those chunks). Every episode is
    /// kept, failed or not; train on these files together with the demos. --image-size, --points
    /// and --crop must be the run's demos'.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// With --policy: actions of each sampled chunk executed before observing again.
    #[arg(long, default_value_t = 5, requires = "policy")]
    pub execute: usize,
    /// With --policy: the expert takes over after the policy's first k steps (k drawn per episode
    /// from 1..=K), and only the expert's part is recorded, as a demo that starts where the
    /// policy had drifted to (kept when it succeeds). Without it every step is the policy's,
    /// labelled by the expert's look-ahead.
    #[arg(long, value_name = "K", requires = "policy")]
    pub takeover: Option<usize>,
    /// With --policy: the labelling expert skips a waypoint the policy's hand has already passed
    /// (the hand lies on the path from that waypoint to the next, within its tolerance) instead
    /// of sending it back to the waypoint; e.g. a hand that went straight for a drawer handle is
    /// labelled "close here", as the demos do, not "back up 7 cm first" (`Expert::with_catch_up`).
    /// On by default since 2026-12-18 (OpenDrawer 64% -> 88% after one round, EXPERIMENTS.md
    /// R2lfc); `--catch-up false` gives the labels of earlier versions.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, value_name = "BOOL", requires = "policy")]
    pub catch_up: bool,
}

/// The policy that acts in `fpv collect --policy` (DAgger), with what it needs to act.
pub struct PolicyDriver {
    model: fpvnet::model::Policy,
    norm: fpvnet::data::dataset::Normalizer,
    text: fpvnet::text::TextEncoder,
    execute: usize,
    takeover: Option<usize>,
    /// Actions per chunk label of a policy-driven step (the policy's horizon).
    label_chunk: usize,
    /// `--catch-up`.
    catch_up: bool,
    device: fpvnet::Device,
}

impl PolicyDriver {
    /// Loads the run's EMA policy and checks that collect's observations are what it was trained on.
    fn open(run: &Path, args: &CollectArgs) -> Result<PolicyDriver> {
        let device = crate::learn::resolve_device(None)?;
        let r = fpvnet::train::open_run(run, device, true).with_context(|| format!("--policy: loading the run in {}", run.display()))?;
        let crop = fpvnet::eval::rollout::crop_record(args.crop.0);
        if r.data_points.is_some_and(|p| p != args.points) || r.data_image_size.is_some_and(|s| s != args.image_size) || r.data_crop != crop
            || r.data_mask_images != args.mask_images
            || r.data_hand_points != args.hand_points
        {
            bail!(
                "--policy {}: its demos had {:?} points, image size {:?}, crop {:?}, mask_images {} and {} hand points; collect with the same (--points, --image-size, --crop, --mask-images, --hand-points), found {}, {}, {:?}, {} and {}",
                run.display(),
                r.data_points,
                r.data_image_size,
                r.data_crop,
                r.data_mask_images,
                r.data_hand_points,
                args.points,
                args.image_size,
                crop,
                args.mask_images,
                args.hand_points
            );
        }
        let chunk = r.model.actions_per_call();
        if args.execute == 0 || args.execute > chunk {
            bail!("--execute must be between 1 and the policy's chunk length {chunk}; found {}", args.execute);
        }
        let text = fpvnet::text::TextEncoder::load_default().context("loading the text encoder (run `make setup`)")?;
        if text.fingerprint() != r.text_encoder {
            bail!("--policy {}: trained with text encoder {}, but the one loaded now is {}; set FPV_TEXT_MODEL to the model it was trained with", run.display(), r.text_encoder, text.fingerprint());
        }
        if args.takeover == Some(0) {
            bail!("--takeover must be at least 1 (the policy's steps before the expert takes over); found 0");
        }
        let label_chunk = r.model.cfg().model.horizon.max(1);
        Ok(PolicyDriver { model: r.model, norm: r.normalizer, text, execute: args.execute, takeover: args.takeover, label_chunk, catch_up: args.catch_up, device })
    }
}

/// How the scripted expert acts and what a demonstration records.
#[derive(Debug, Clone, Copy)]
pub struct ExpertStyle {
    /// Action noise std (executed).
    pub noise: f64,
    /// Tracking gain.
    pub gain: f64,
    /// Cap on each motion component.
    pub max_action: f64,
    /// Record the clean command (DART) instead of the executed one.
    pub record_clean: bool,
    /// `--noise-seed` (0: the noise follows the scene seed).
    pub noise_seed: u64,
    /// `--expert-approach`.
    pub approach: Approach,
    /// `--detour`: the longest initial detour, in steps.
    pub detour: usize,
    /// `--miss-grasp`: the fraction of attempts that miss their grasp first.
    pub miss_grasp: f64,
}

/// A missed grasp (`--miss-grasp`): the hand closes when it comes within `at` metres of the
/// handle, waits `CLOSE_STEPS` steps, then pulls back for `pull` steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Miss {
    /// Distance to the grasp target at which the hand closes.
    pub at: f64,
    /// Steps it pulls back, closed.
    pub pull: usize,
}

impl Miss {
    /// Steps the closed hand waits before pulling (the expert's own grasp waits 8).
    pub const CLOSE_STEPS: usize = 5;
}

impl ExpertStyle {
    /// What the demo file records of this style (`env_args.expert`).
    pub fn record(&self) -> fpvnet::data::ExpertRecord {
        fpvnet::data::ExpertRecord::new(self.gain, self.max_action, self.approach)
    }

    /// The seed of the expert's noise in the attempt of scene seed `seed`: the scene seed itself
    /// for noise seed 0 (files collected before `--noise-seed` existed), a well-mixed other one
    /// otherwise.
    pub fn noise_rng_seed(&self, seed: u64) -> u64 {
        match self.noise_seed {
            0 => seed,
            n => seed ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17),
        }
    }

    /// The initial detour of the attempt of scene seed `seed` (`--detour`): its length in steps
    /// (0..=K) and the position command it executes, per component within the expert's cap as
    /// the expert's own first steps are: sideways at the cap to a random side, out from the
    /// counter (-y, 50-100% of the cap) and down (0-100%), the way the expert sets off towards a
    /// part on that side. (Random directions over the counter made the expert fail one attempt
    /// in five: the hand starts above the counter's front edge, among its fixtures.) Drawn from
    /// the noise seed too, so files of several noise seeds detour differently in one kitchen.
    pub fn detour(&self, seed: u64) -> (usize, [f32; 3]) {
        if self.detour == 0 {
            return (0, [0.0; 3]);
        }
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(self.noise_rng_seed(seed) ^ 0xDE70_0125);
        let k = rand::Rng::random_range(&mut rng, 0..=self.detour);
        let sx = if rand::Rng::random_bool(&mut rng, 0.5) { 1.0 } else { -1.0 };
        let (y, z): (f64, f64) = (rand::Rng::random_range(&mut rng, 0.5..=1.0), rand::Rng::random_range(&mut rng, 0.0..=1.0));
        (k, [sx, -y, -z].map(|x| (x * self.max_action) as f32))
    }

    /// The missed grasp of the attempt of scene seed `seed` (`--miss-grasp`), if it has one;
    /// drawn from the noise seed, like the detour.
    pub fn miss(&self, seed: u64) -> Option<Miss> {
        if self.miss_grasp <= 0.0 {
            return None;
        }
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(self.noise_rng_seed(seed) ^ 0x0015_5ED6);
        let hit = rand::Rng::random_bool(&mut rng, self.miss_grasp);
        let m = Miss { at: rand::Rng::random_range(&mut rng, 0.012..=0.04), pull: rand::Rng::random_range(&mut rng, 5..=12) };
        hit.then_some(m)
    }
}

impl CollectArgs {
    /// Episodes to simulate at once: `--jobs`, else every core.
    pub fn jobs(&self) -> Result<usize> {
        match self.jobs {
            Some(0) => bail!("--jobs 0: expected at least 1 episode at a time"),
            Some(n) => Ok(n),
            None => Ok(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
        }
    }

    /// The expert settings these arguments ask for, checked.
    pub fn expert_style(&self) -> Result<ExpertStyle> {
        let ok = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !ok(self.noise, 0.0, 1.0) || !ok(self.expert_gain, 0.01, 1.0) || !ok(self.expert_max_action, 0.01, 1.0) || !ok(self.miss_grasp, 0.0, 1.0) {
            bail!(
                "expected --noise and --miss-grasp in [0, 1], --expert-gain and --expert-max-action in [0.01, 1]; found {}, {}, {}, {}",
                self.noise,
                self.miss_grasp,
                self.expert_gain,
                self.expert_max_action
            );
        }
        Ok(ExpertStyle { noise: self.noise, gain: self.expert_gain, max_action: self.expert_max_action, record_clean: self.record == "clean", noise_seed: self.noise_seed,
            approach: Approach::parse(&self.expert_approach).context("--expert-approach")?,
            detour: self.detour,
            miss_grasp: self.miss_grasp,
        })
    }
}

/// A `--crop` value: a box, or none.
#[derive(Debug, Clone, Copy)]
pub struct Crop(pub Option<Aabb>);

/// Parses `--crop`: `kitchen` (the default workspace), `counter` (the counter front,
/// `COUNTER_FRONT`), `none`, or six comma-separated numbers.
pub fn parse_crop(s: &str) -> Result<Crop, String> {
    match s {
        "kitchen" => Ok(Crop(Some(KITCHEN_WORKSPACE))),
        "counter" => Ok(Crop(Some(COUNTER_FRONT))),
        "none" => Ok(Crop(None)),
        _ => {
            let b = s.parse::<Aabb>()?;
            // NaN compares false, so `min > max` lets it through: check finiteness and volume.
            if b.min.iter().chain(&b.max).any(|x| !x.is_finite()) {
                return Err(format!("crop box `{s}`: expected six finite numbers, found a NaN or infinity"));
            }
            if (0..3).any(|k| b.min[k] >= b.max[k]) {
                return Err(format!("crop box `{s}`: expected each minimum below its maximum, found an empty box"));
            }
            Ok(Crop(Some(b)))
        }
    }
}

/// Builds the environment (its named part rotated by `part_shift`, see `--part-shift`), with the
/// valid names in the error for a bad task or split.
pub fn make_env(task: &str, seed: u64, split: &str, part_shift: usize) -> Result<Env> {
    let split: Split = split.parse()?;
    task_by_name(task)?;
    Env::new_shifted(task, seed, split, part_shift).with_context(|| format!("building the {task} kitchen for seed {seed}"))
}

/// The scripted expert for `env` (its noise drawn from the episode's seed).
pub fn make_expert(env: &Env) -> Result<ExpertPolicy> {
    Ok(ExpertPolicy(Expert::new(env, env.seed())))
}

/// The scripted expert behind one `act` call, so render/collect/bench share it.
pub struct ExpertPolicy(Expert);

impl ExpertPolicy {
    /// The next action (noise included: what is executed).
    pub fn act(&mut self, env: &Env) -> [f32; 7] {
        self.0.action(env)
    }

    /// The next action, clean and as executed (see [`Expert::actions`]).
    pub fn actions(&mut self, env: &Env) -> fpvnet::sim::ExpertAction {
        self.0.actions(env)
    }

    /// How far the hand is from the grasp the expert is moving onto ([`Expert::grasp_distance`]).
    pub fn grasp_distance(&self, env: &Env) -> Option<f64> {
        self.0.grasp_distance(env)
    }

    /// Back to the stage before that grasp ([`Expert::restart_grasp`]).
    pub fn restart_grasp(&mut self, env: &Env) -> bool {
        self.0.restart_grasp(env)
    }

    /// The expert's next `steps` clean actions from this state, looked ahead ([`Expert::plan`]).
    pub fn plan(&self, env: &mut Env, steps: usize) -> Result<Vec<[f32; 7]>> {
        Ok(self.0.plan(env, steps)?)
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
    args.expert_style()?;
    let _: Split = args.split.parse()?;
    if args.demos == 0 {
        bail!("--demos must be at least 1");
    }
    if !(0.0..1.0).contains(&args.valid_fraction) {
        bail!("--valid-fraction must be in [0, 1), got {}", args.valid_fraction);
    }
    if args.image_size == 0 || args.points == 0 {
        bail!("--image-size and --points must be at least 1 (got {} and {})", args.image_size, args.points);
    }
    if args.max_attempts == Some(0) {
        bail!("--max-attempts must be at least 1 (got 0)");
    }
    // Attempt i uses seed + i: the whole range must fit in a u64 (no silent wrap-around).
    let attempts = max_attempts(args)?;
    if args.seed.checked_add(attempts as u64 - 1).is_none() {
        bail!("--seed {} with up to {attempts} attempts: the last attempt's seed would pass {} (u64::MAX); use a smaller --seed or --max-attempts", args.seed, u64::MAX);
    }
    // Every output is checked before anything is collected.
    let outs: Vec<(&str, PathBuf)> = match (&args.task, &args.group) {
        (Some(task), None) => {
            task_by_name(task)?;
            if let Some(s) = args.shard.as_deref().map(fpvnet::study::Shard::from_arg).transpose()?.filter(|s| s.count > 1) {
                bail!("--shard {s} splits a --group's tasks among shards; with --task there is one task to collect");
            }
            if args.out.is_dir() {
                bail!("--out {} is a folder; with --task, --out is the .hdf5 file to write (use --group for a folder)", args.out.display());
            }
            vec![(task.as_str(), args.out.clone())]
        }
        (None, Some(group)) => {
            if args.out.exists() && !args.out.is_dir() {
                bail!("--out {} is a file; with --group, --out is the folder for one .hdf5 per task", args.out.display());
            }
            let shard = args.shard.as_deref().map(fpvnet::study::Shard::from_arg).transpose()?.unwrap_or(fpvnet::study::Shard::ALL);
            tasks_in_group(group)?
                .into_iter()
                .enumerate()
                .filter(|(j, _)| shard.owns(*j))
                .map(|(_, t)| (t.name, args.out.join(format!("{}.hdf5", t.name))))
                .collect()
        }
        _ => bail!("give exactly one of --task NAME or --group G"),
    };
    for (_, out) in &outs {
        // A finished file with no .partial beside it goes on to `--resume`'s check (kept when
        // the settings match, refused otherwise); every other existing file needs --force.
        let resumes_past = args.resume && !partial_path(out).exists();
        if out.exists() && !args.force && !resumes_past {
            bail!("{} already exists; pass --force to replace it (or choose another --out)", out.display());
        }
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            if parent.exists() && !parent.is_dir() {
                bail!("cannot write {}: {} is not a folder", out.display(), parent.display());
            }
        }
    }
    let driver = args.policy.as_deref().map(|run| PolicyDriver::open(run, args)).transpose()?;
    if args.group.is_some() {
        std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    }
    for (task, out) in &outs {
        collect_task(task, out, args, driver.as_ref())?;
    }
    Ok(())
}

/// The attempt limit per task: `--max-attempts`, else 2 x demos + 10 (an error when that
/// overflows, e.g. for `--demos 9223372036854775808`).
fn max_attempts(args: &CollectArgs) -> Result<usize> {
    match args.max_attempts {
        Some(n) => Ok(n),
        None => args
            .demos
            .checked_mul(2)
            .and_then(|n| n.checked_add(10))
            .ok_or_else(|| anyhow::anyhow!("--demos {}: too many (the default attempt limit 2 x demos + 10 overflows); pass a smaller --demos", args.demos)),
    }
}

fn collect_task(task: &str, out: &Path, args: &CollectArgs, driver: Option<&PolicyDriver>) -> Result<()> {
    let cams = CameraConfig::square(args.image_size);
    if args.hand_points >= args.points {
        bail!("--hand-points {}: expected fewer than --points {} (the rest cover the crop)", args.hand_points, args.points);
    }
    let pc = PointCloudConfig { num_points: args.points, crop: args.crop.0, mask_images: args.mask_images, hand_points: args.hand_points, ..Default::default() };
    let style = args.expert_style()?;
    let env_args = EnvArgs {
        task: task.to_string(),
        split: args.split.clone(),
        seed: args.seed,
        camera_names: cams.names.clone(),
        image_height: cams.height,
        image_width: cams.width,
        num_points: pc.num_points,
        control_freq: CONTROL_HZ,
        noise_seed: args.noise_seed,
        part_shift: args.part_shift,
        detour: style.detour,
        miss_grasp: style.miss_grasp,
        crop: fpvnet::eval::rollout::crop_record(args.crop.0),
        mask_images: args.mask_images,
        hand_points: args.hand_points,
        expert: Some(style.record()),
    };
    // `--resume` with nothing to resume: a file that an earlier run finished with these settings
    // is kept (so a `--group` run resumes past its finished tasks), and no file at all starts
    // from the first seed, as `fpv train --resume` does without a checkpoint.
    let mut resume = args.resume;
    if resume && !partial_path(out).exists() {
        if out.exists() {
            let f = fpvnet::data::hdf5::DemoFile::open(out)?;
            let stored = f.env_args()?;
            if stored == env_args && f.len() == args.demos {
                println!("{task}: {} already holds its {} demos (--resume); kept", out.display(), f.len());
                return Ok(());
            }
            let what = if stored == env_args {
                format!("with {} demos, not the {} demos asked for", f.len(), args.demos)
            } else {
                format!("with other settings: {stored:?}, not {env_args:?}")
            };
            bail!("--resume: {} is finished, {what}; delete it or choose another --out", out.display());
        }
        eprintln!("--resume: no {} yet; collecting {task} from its first seed", partial_path(out).display());
        resume = false;
    }
    if resume {
        // Refuse another seed before the writer touches the file (resume drops a torn demo).
        let stored = fpvnet::data::hdf5::DemoFile::open(&partial_path(out)).and_then(|f| f.env_args());
        if let Ok(stored) = stored {
            if stored.seed != args.seed {
                bail!(
                    "--resume: {} was collected with --seed {}, not {}; resume with --seed {} (or delete it to start over)",
                    partial_path(out).display(),
                    stored.seed,
                    args.seed,
                    stored.seed
                );
            }
        }
    }
    let mut writer = if resume {
        DemoWriter::resume(out, &env_args)?
    } else {
        DemoWriter::create(out, &env_args)?
    };
    writer.set_valid_fraction(args.valid_fraction)?;
    // A resumed run continues after the last seed it stored, so no scene is used twice.
    let first_seed = match writer.last_seed() {
        Some(s) => s.checked_add(1).ok_or_else(|| anyhow::anyhow!("{}: its last demo used seed {s} (u64::MAX); no seed is left to continue with", partial_path(out).display()))?,
        None => args.seed,
    };
    let max_attempts = max_attempts(args)?;
    let jobs = args.jobs()?;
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
                fpvnet::fsio::fault_point("collect:demo");
            }
            Ok(writer)
        });
        let mut failure = None;
        // Waves of `jobs` seeds run at once; their results are taken in seed order and the
        // wave's tail is dropped once enough demos are kept, so the outcome is that of one
        // attempt after another, whatever `jobs` is.
        'waves: while kept < args.demos {
            if attempts >= max_attempts {
                let kept_where = if kept == 0 {
                    "none was kept, so no file was written".to_string()
                } else {
                    format!("the finished ones are in {} (continue with --resume)", partial_path(out).display())
                };
                failure = Some(anyhow::anyhow!("{task}: only {kept} of {} demos succeeded in {attempts} attempts; {kept_where}", args.demos));
                break;
            }
            let wave: Vec<u64> = (0..jobs.min(max_attempts - attempts).min(args.demos - kept).max(1))
                .map_while(|k| first_seed.checked_add((attempts + k) as u64))
                .collect();
            if wave.is_empty() {
                failure = Some(anyhow::anyhow!("{task}: the next attempt's seed would pass u64::MAX (after seed {})", first_seed.saturating_add(attempts as u64).saturating_sub(1)));
                break;
            }
            let results: Vec<Result<(Option<Episode>, usize)>> = if wave.len() == 1 {
                vec![run_episode(task, wave[0], args, &cams, &pc, &style, driver)]
            } else {
                let (cams, pc, style) = (&cams, &pc, &style);
                std::thread::scope(|s| {
                    let hs: Vec<_> = wave.iter().map(|&seed| s.spawn(move || run_episode(task, seed, args, cams, pc, style, driver))).collect();
                    hs.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("{task}: an episode thread panicked")))).collect()
                })
            };
            for r in results {
                if kept >= args.demos {
                    break;
                }
                attempts += 1;
                let (ep, len) = match r {
                    Ok(r) => r,
                    Err(e) => {
                        failure = Some(e);
                        break 'waves;
                    }
                };
                steps += len;
                if let Some(ep) = ep {
                    // A send fails only when the writer thread stopped on an error; join reports it.
                    if tx.send(ep).is_err() {
                        break 'waves;
                    }
                    kept += 1;
                }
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
    fpvnet::fsio::fault_point("collect:finish");
    let path = writer.finish()?;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{task}: {n} demos ({attempts} attempts, {steps} steps, {:.0} steps/s in this run) -> {}",
        steps as f64 / secs.max(1e-9),
        path.display()
    );
    Ok(())
}

/// The expert's step `a` with its position command replaced by `cmd` and the expert's own noise
/// kept on top (`a.executed - a.clean`), clamped to the controller's range.
fn with_expert_noise(cmd: [f32; 3], a: &fpvnet::sim::ExpertAction) -> [f32; 7] {
    let mut ex = a.executed;
    for i in 0..3 {
        ex[i] = (cmd[i] + a.executed[i] - a.clean[i]).clamp(-1.0, 1.0);
    }
    ex
}

/// One expert episode with full observations and its length; `None` when the expert failed (not
/// kept), in the scene `args` names (`--split`, `--part-shift`). The expert executes its noisy
/// action; the demo stores the clean one when `style.record_clean`.
pub fn run_episode(
    task: &str,
    seed: u64,
    args: &CollectArgs,
    cams: &CameraConfig,
    pc: &PointCloudConfig,
    style: &ExpertStyle,
    driver: Option<&PolicyDriver>,
) -> Result<(Option<Episode>, usize)> {
    let mut env = make_env(task, seed, &args.split, args.part_shift)?;
    // Each seed is a different kitchen (a different model), so the renderer is per episode.
    let mut observer = Observer::new(env.model(), cams, pc).context("opening the headless renderer")?;
    // With a policy driving (DAgger) the expert only labels: noise-free and seeded as
    // evaluation's shadow is.
    let mut expert = ExpertPolicy(match driver {
        Some(d) => fpvnet::eval::rollout::shadow_expert(&env, seed, Some(style.record())).with_catch_up(d.catch_up),
        None => Expert::new(&env, style.noise_rng_seed(env.seed())).with_noise(style.noise).with_gain(style.gain).with_max_action(style.max_action).with_approach(&env, style.approach),
    });
    let mut ep = Episode::new(&cams.names, cams.height, cams.width);
    ep.model_file = env.mjcf().to_string();
    ep.lang = env.instruction().to_string();
    ep.seed = Some(seed);
    let mut agent = match driver {
        Some(d) => Some((d, fpvnet::model::agent::Agent::new(&d.model, &d.norm, &d.text.encode(env.instruction())?, d.device)?)),
        None => None,
    };
    let mut queue = std::collections::VecDeque::new();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed ^ 0xDA66);
    // --takeover K: the step at which the expert takes the policy's place (and recording starts).
    let takeover_at = driver.and_then(|d| d.takeover).map(|k| rand::Rng::random_range(&mut rng, 1..=k));
    // --detour: the first `detour_steps` executed position commands go sideways (the expert's
    // own noise on top); the demo still records the expert's clean command.
    let (detour_steps, detour) = style.detour(seed);
    // --miss-grasp: once the hand comes within `miss.at` of a grasp, the executed commands close
    // it there and pull back (the steps of that stretch so far), while the demo records the expert.
    let miss = style.miss(seed).filter(|_| driver.is_none());
    let mut missing: Option<usize> = None;
    // Whether the expert's own grasp closed the hand after the missed one (a "miss" that caught
    // the handle and opened the drawer by itself is not the demo it means to be: not kept).
    let mut regrasped = false;
    loop {
        let obs = observer.observe(env.data_mut()).with_context(|| format!("{task} seed {seed}: rendering"))?;
        // A cloud of zeros means that no depth pixel fell inside the crop box: refuse rather
        // than store clouds that carry nothing.
        if ep.len() == 0 && obs.point_cloud.iter().all(|&x| x == 0.0) {
            bail!("{task} seed {seed}: no point of the scene lies inside the crop box {:?}; expected a box that overlaps the kitchen (the default `kitchen` is {:?})", pc.crop, KITCHEN_WORKSPACE);
        }
        let state = env.state();
        let proprio = proprio(&env);
        let policy_acts = takeover_at.is_none_or(|k| env.t() < k);
        // A policy-driven step (plain DAgger) learns the chunk the expert would execute from here,
        // looked ahead before the shadow expert takes this state's action.
        let plan = match driver {
            Some(d) if takeover_at.is_none() => expert.plan(&mut env, d.label_chunk).with_context(|| format!("{task} seed {seed}: the expert's look-ahead"))?,
            _ => Vec::new(),
        };
        if let (Some(m), None) = (miss, missing) {
            if expert.grasp_distance(&env).is_some_and(|d| d < m.at) && expert.restart_grasp(&env) {
                missing = Some(0);
            }
        }
        let a = expert.actions(&env);
        let miss_step = match (miss, missing) {
            (Some(m), Some(k)) if k < Miss::CLOSE_STEPS + m.pull => Some(k),
            _ => None,
        };
        regrasped |= missing.is_some() && miss_step.is_none() && a.clean[6] > 0.0;
        // The position command that drives instead of the expert's (its noise on top; the label
        // stays the expert's): the missed grasp closes where the hand is, then pulls towards the
        // robot (-y) and a little up at the cap; else the initial detour.
        let cap = style.max_action as f32;
        let forced = match miss_step {
            Some(k) => Some(if k < Miss::CLOSE_STEPS { [0.0; 3] } else { [0.0, -cap, 0.3 * cap] }),
            None => (env.t() < detour_steps).then_some(detour),
        };
        let (executed, action) = match (agent.as_mut().filter(|_| policy_acts), forced) {
            // Taken over from a policy: the noise-free shadow acts (the drift is the perturbation).
            (None, _) if takeover_at.is_some() => (a.clean, a.clean),
            (None, Some(cmd)) => {
                let mut ex = with_expert_noise(cmd, &a);
                if let Some(k) = miss_step {
                    ex[6] = 1.0;
                    missing = Some(k + 1);
                }
                (ex, a.clean)
            }
            (None, None) => (a.executed, if style.record_clean { a.clean } else { a.executed }),
            (Some((d, agent)), _) => {
                if queue.is_empty() {
                    queue.extend(agent.act(fpvnet::eval::rollout::raw_observation(&obs, &env), &mut rng)?.into_iter().take(d.execute));
                }
                (queue.pop_front().expect("a chunk holds at least one action"), a.clean)
            }
        };
        let r = env.step(&executed);
        let step = Step {
            frames: obs.views.into_iter().map(|v| Frame { rgb: v.rgb, depth: v.depth }).collect(),
            point_cloud: obs.point_cloud,
            proprio,
            action,
            state,
            reward: if r.success { 1.0 } else { 0.0 },
            done: r.done,
            plan,
        };
        if takeover_at.is_none() || !policy_acts {
            ep.push(&step)?;
        }
        if r.done {
            let len = ep.len();
            // A policy's episodes are all kept: their states, failed or not, are what DAgger
            // adds. Taken-over episodes are demos: kept when the expert succeeded from the
            // policy's state (not when the policy finished before the takeover).
            let keep = match takeover_at {
                Some(_) => r.success && len > 0,
                None => (r.success && (missing.is_none() || regrasped)) || driver.is_some(),
            };
            return Ok((keep.then_some(ep), len));
        }
    }
}
