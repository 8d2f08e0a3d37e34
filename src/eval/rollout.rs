//! Closed-loop rollouts of a trained policy in the kitchen: every 10-step action chunk comes from
//! 4 DDIM steps on the current observation (EMA weights), and all of it is executed (docs/DESIGN.md §4).
//! The policy acts through `model::agent::Agent`, which owns the frame history: models with frame
//! history (the BC-Transformer) see the last `Policy::context()` observations,
//! the first one repeated at the episode start, and act one step per call
//! (`Policy::actions_per_call()`). Episodes run in parallel on rayon's threads, each with its own
//! scene and renderer.
//!
//! Beside every rollout runs a *shadow* of the task's scripted expert (no noise): it never acts,
//! but advances through its stages on the states the policy reaches, so a failed episode reports
//! the stage the expert's script was in at the end, the distance from the hand to that stage's
//! target, and how far the policy's actions were from the expert's on the way
//! ([`EpisodeResult`]). The shadow drives in the training demos' style (gain, cap, approach) when
//! their files record it. With `EvalArgs::drive_expert` it acts instead of the policy, which is then
//! only asked: how close the policy comes to its expert on the expert's own path.

use super::{EpisodeResult, Report};
use crate::data::dataset::Normalizer;
use crate::model::agent::{Agent, RawObservation, View};
use crate::model::Policy;
use crate::sim::camera::CameraConfig;
use crate::sim::env::Env;
use crate::sim::Expert;
use crate::data::{ExpertRecord, PointCrop};
use crate::sim::pointcloud::{Aabb, Observation, Observer, PointCloudConfig, KITCHEN_WORKSPACE};
use crate::sim::tasks::TaskSpec;
use crate::sim::Split;
use crate::text::TextEncoder;
use crate::Device;
use anyhow::{Context, Result};
use rand::SeedableRng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalArgs {
    /// Tasks to run.
    pub tasks: Vec<&'static TaskSpec>,
    /// Episodes per task.
    pub episodes: usize,
    /// Scene split (eval: kitchens and objects never seen in training).
    pub split: Split,
    /// Whose colours and object sizes the kitchens wear: `split` itself, or (a diagnostic,
    /// `sim::kitchen::generate_with_appearance`) the other split's on `split`'s layouts.
    pub appearance: Split,
    /// Scene seed of the first episode; episode i of every task uses `seed + i`.
    pub seed: u64,
    /// Side of the rendered views (the demos' size; the model box-filters to its own).
    pub render_size: usize,
    /// Points per fused cloud before the model's own FPS.
    pub num_points: usize,
    /// The crop of those clouds: the training demos' (`LoadedRun::data_crop`).
    pub crop: PointCrop,
    /// Whether the images are masked to that crop: the training demos' (`LoadedRun::data_mask_images`).
    pub mask_images: bool,
    /// How many of those points are sampled near the hand: the training demos'
    /// (`LoadedRun::data_hand_points`; `sim::pointcloud::PointCloudConfig::hand_points`).
    pub hand_points: usize,
    /// Where GIFs go (None: no GIFs): the first episode of each task and its first failure, one
    /// frame per control step.
    pub gif_dir: Option<PathBuf>,
    /// Device the policy runs on.
    pub device: Device,
    /// Actions of each sampled chunk executed before observing again (None: all of them,
    /// `Policy::actions_per_call`); fewer closes the loop more often.
    pub execute: Option<usize>,
    /// The style of the shadow expert: the training demos' (`LoadedRun::data_expert`); `None`:
    /// the expert's defaults.
    pub expert: Option<ExpertRecord>,
    /// A diagnostic: the shadow expert acts and the policy is only asked, so the action error and
    /// gripper agreement measure the policy on the expert's own (noise-free) path, and success is
    /// the expert's.
    pub drive_expert: bool,
    /// Every policy call of an episode starts its sampler from the same noise (drawn from the
    /// episode's seed) instead of fresh noise per call, so that the policy is a deterministic
    /// function of what it sees and does not switch between the modes of its action distribution
    /// from one chunk to the next (`fpv eval --fixed-noise`).
    pub fixed_noise: bool,
}

/// A split as results name it: `eval`, or `eval (train appearance)` for `split`'s layouts in
/// another split's appearance ([`EvalArgs::appearance`]).
pub fn split_label(split: Split, appearance: Split) -> String {
    if appearance == split {
        split.to_string()
    } else {
        format!("{split} ({appearance} appearance)")
    }
}

impl EvalArgs {
    /// [`split_label`] of these arguments.
    pub fn split_label(&self) -> String {
        split_label(self.split, self.appearance)
    }
}

/// The scripted expert of `env` without noise, in the style `record` says (defaults when `None`).
pub fn shadow_expert(env: &Env, seed: u64, record: Option<ExpertRecord>) -> Expert {
    let e = Expert::new(env, seed).with_noise(0.0);
    match record {
        None => e,
        Some(r) => e.with_gain(r.gain).with_max_action(r.max_action).with_approach(env, r.approach()),
    }
}

/// What the policy sees of one rendered step: `o`'s views and cloud (copied) and `env`'s hand.
/// Rollouts and `fpv collect --policy` build the agent's input with it.
pub fn raw_observation<'a>(o: &'a Observation, env: &Env) -> RawObservation<'a> {
    let p = env.proprio();
    RawObservation {
        points: o.point_cloud.clone(),
        views: o.views.iter().map(|v| View { rgb: &v.rgb, height: v.height, width: v.width }).collect(),
        eef_pos: p.eef_pos.map(|x| x as f32),
        eef_quat: p.eef_quat.map(|x| x as f32),
        gripper_qpos: p.gripper_qpos.map(|x| x as f32),
    }
}

/// How a cloud crop box is recorded (`fpv collect --crop`; the inverse of [`crop_box`]).
pub fn crop_record(crop: Option<Aabb>) -> PointCrop {
    match crop {
        None => PointCrop::None,
        Some(b) if b == KITCHEN_WORKSPACE => PointCrop::Kitchen,
        Some(b) => PointCrop::Box([b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]]),
    }
}

/// The box of a recorded crop (`None`: no crop).
pub fn crop_box(crop: PointCrop) -> Option<Aabb> {
    match crop {
        PointCrop::Kitchen => Some(KITCHEN_WORKSPACE),
        PointCrop::None => None,
        PointCrop::Box(b) => Some(Aabb { min: [b[0], b[1], b[2]], max: [b[3], b[4], b[5]] }),
    }
}

/// The renderer and cloud builder every evaluation observes with: square views of `render_size`
/// pixels and clouds of `num_points` points inside `crop` (the last `hand_points` of them near the
/// hand), the images masked to it when `mask_images` (`fpv fit --first-frames` uses it too, so its
/// comparison is the eval's own pipeline).
pub fn observer(env: &Env, render_size: usize, num_points: usize, crop: PointCrop, mask_images: bool, hand_points: usize) -> Result<Observer> {
    let cams = CameraConfig::square(render_size);
    let pc = PointCloudConfig { num_points, crop: crop_box(crop), mask_images, hand_points, ..PointCloudConfig::default() };
    Observer::new(env.model(), &cams, &pc).context("opening the headless renderer")
}

/// Runs episode `episode` (scene seed `args.seed + episode`); `frames` collects the left agent view at every control step when given.
fn rollout(
    model: &Policy,
    norm: &Normalizer,
    text: &TextEncoder,
    spec: &TaskSpec,
    episode: usize,
    args: &EvalArgs,
    mut frames: Option<&mut Vec<Vec<u8>>>,
) -> Result<EpisodeResult> {
    let seed = args.seed + episode as u64;
    let mut env = Env::new_with_appearance(spec.name, seed, args.split, 0, args.appearance).with_context(|| format!("{} seed {seed}", spec.name))?;
    let mut observer = observer(&env, args.render_size, args.num_points, args.crop, args.mask_images, args.hand_points)?;
    let mut agent = Agent::new(model, norm, &text.encode(env.instruction())?, args.device)?;
    let noise_seed = seed ^ 0xE7A1;
    let mut rng = rand::rngs::StdRng::seed_from_u64(noise_seed);
    let chunk_len = model.actions_per_call();
    let per_call = args.execute.unwrap_or(chunk_len).clamp(1, chunk_len);
    let mut shadow = shadow_expert(&env, seed, args.expert);
    // FPV_EVAL_TRACE=1 prints every control step: hand, the policy's and the expert's command.
    let trace = std::env::var_os("FPV_EVAL_TRACE").is_some();
    let (mut sq_err, mut grip_agree, mut n_act) = (0f64, 0usize, 0usize);
    if trace && spec.group == "Drawer" {
        // Where each drawer's handle is, and which one the episode asks for
        // (scripts/drawer_diag.py reads these lines).
        for (i, d) in env.layout().drawers.iter().enumerate() {
            let h = env.site_pos(&d.handle_site);
            let asked = if i == env.episode().part { " (the task's)" } else { "" };
            eprintln!("{} seed {seed} drawer {i} {}{asked}: handle ({:.3},{:.3},{:.3}) | {}", spec.name, d.side_name, h[0], h[1], h[2], env.instruction());
        }
    }
    loop {
        let o = observer.observe(env.data_mut()).with_context(|| format!("{} seed {seed}: rendering", spec.name))?;
        if let Some(f) = frames.as_deref_mut() {
            f.push(o.views[0].rgb.clone());
        }
        let raw = raw_observation(&o, &env);
        let chunk = if args.fixed_noise { agent.act(raw, &mut rand::rngs::StdRng::seed_from_u64(noise_seed))? } else { agent.act(raw, &mut rng)? };
        for (k, &act) in chunk.iter().take(per_call).enumerate() {
            if k > 0 {
                if let Some(f) = frames.as_deref_mut() {
                    f.push(observer.cameras.render_one(env.data_mut(), 0).with_context(|| format!("{} seed {seed}: rendering", spec.name))?.rgb);
                }
            }
            let want = shadow.actions(&env).clean;
            if trace {
                let (hand, _) = env.eef_pose();
                let (i, n) = shadow.progress();
                eprintln!(
                    "{} seed {seed} t={:3} chunk[{k}] stage {i}/{n} hand ({:.3},{:.3},{:.3}) policy {:?} expert {:?}",
                    spec.name,
                    env.t(),
                    hand[0],
                    hand[1],
                    hand[2],
                    act.map(|x| (x * 100.0).round() / 100.0),
                    want.map(|x| (x * 100.0).round() / 100.0)
                );
            }
            sq_err += act[..6].iter().zip(&want[..6]).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>();
            grip_agree += ((act[6] > 0.0) == (want[6] > 0.0)) as usize;
            n_act += 1;
            let r = env.step(if args.drive_expert { &want } else { &act });
            if r.done {
                let (stage, stages) = shadow.progress();
                let (hand, _) = env.eef_pose();
                let target_dist = shadow.current_target(&env).map(|(p, _)| {
                    round6((0..3).map(|i| (p[i] - hand[i]).powi(2)).sum::<f64>().sqrt())
                });
                let (reached, reach_dist) = shadow.reached();
                return Ok(EpisodeResult {
                    reached: Some(reached),
                    reach_dist: reach_dist.map(round6),
                    task: spec.name.into(),
                    group: spec.group.into(),
                    episode,
                    seed,
                    success: r.success,
                    steps: env.t(),
                    stage: stage.min(stages),
                    stages,
                    target_dist,
                    action_rmse: round6((sq_err / (6 * n_act.max(1)) as f64).sqrt()),
                    gripper_agreement: round6(grip_agree as f64 / n_act.max(1) as f64),
                    instruction: env.instruction().to_string(),
                });
            }
        }
    }
}

/// `x` to 6 decimals: a diagnostic value that survives a JSON round trip (shard files, then the
/// merge) bit for bit, as serde_json parses a short decimal exactly but not every 17-digit one.
fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

/// Writes RGB frames (`size` x `size`) as a looping GIF at the control rate / 2.
fn write_gif(frames: &[Vec<u8>], size: usize, path: &Path) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame, RgbaImage};
    // Encoded in memory, then written atomically (crate::fsio): no torn GIF after a crash.
    let mut bytes = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(Repeat::Infinite)?;
        let delay = Delay::from_numer_denom_ms(100, 1);
        let fr: Vec<Frame> = frames
            .iter()
            .step_by(2)
            .filter_map(|rgb| {
                let rgba: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
                RgbaImage::from_raw(size as u32, size as u32, rgba).map(|img| Frame::from_parts(img, 0, 0, delay))
            })
            .collect();
        enc.encode_frames(fr)?;
    }
    crate::fsio::atomic_write(path, &bytes)?;
    Ok(())
}

/// File name of the GIF of a failed episode.
fn failure_gif(task: &str, seed: u64) -> String {
    format!("{task}-fail-seed{seed}.gif")
}

/// Every (task index, episode index) pair of `args`, task-major: the order shards split.
pub fn all_jobs(args: &EvalArgs) -> Vec<(usize, usize)> {
    (0..args.tasks.len()).flat_map(|t| (0..args.episodes).map(move |e| (t, e))).collect()
}

/// Runs every task's episodes (in parallel) and returns the report.
pub fn evaluate(model: &Policy, norm: &Normalizer, text: &TextEncoder, args: &EvalArgs, progress: bool) -> Result<Report> {
    let episodes = evaluate_jobs(model, norm, text, args, &all_jobs(args), progress)?;
    let tasks: Vec<(String, String)> = args.tasks.iter().map(|s| (s.name.to_string(), s.group.to_string())).collect();
    Ok(Report::from_episodes(&model.cfg().name, &args.split_label(), args.seed, &tasks, &episodes))
}

/// Runs the episodes `jobs` (task index into `args.tasks`, episode index; scene seed
/// `args.seed + episode` however the jobs are split) in parallel and returns one result each,
/// in the order of `jobs`.
pub fn evaluate_jobs(
    model: &Policy,
    norm: &Normalizer,
    text: &TextEncoder,
    args: &EvalArgs,
    jobs: &[(usize, usize)],
    progress: bool,
) -> Result<Vec<EpisodeResult>> {
    let bar = if progress { indicatif::ProgressBar::new(jobs.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} episodes  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    if let Some(d) = &args.gif_dir {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    if let Some(&(t, e)) = jobs.iter().find(|&&(t, e)| t >= args.tasks.len() || e >= args.episodes) {
        anyhow::bail!("episode job (task {t}, episode {e}) is outside {} tasks x {} episodes", args.tasks.len(), args.episodes);
    }
    let outcomes: Vec<Result<EpisodeResult>> = jobs
        .par_iter()
        .map(|&(t, e)| {
            let spec = args.tasks[t];
            let mut frames = args.gif_dir.is_some().then(Vec::new);
            let ep = rollout(model, norm, text, spec, e, args, frames.as_mut())?;
            // Every failure's GIF is written as it happens; all but each task's first are pruned
            // below, so no episode's frames wait in memory for the others.
            if let (Some(f), Some(d)) = (frames, &args.gif_dir) {
                if e == 0 {
                    write_gif(&f, args.render_size, &d.join(format!("{}.gif", spec.name)))?;
                }
                if !ep.success {
                    write_gif(&f, args.render_size, &d.join(failure_gif(spec.name, ep.seed)))?;
                }
            }
            bar.inc(1);
            bar.set_message(format!("{} seed {}: {}", spec.name, ep.seed, if ep.success { "success" } else { "fail" }));
            Ok(ep)
        })
        .collect();
    bar.finish_and_clear();
    let episodes: Vec<EpisodeResult> = outcomes.into_iter().collect::<Result<_>>()?;
    if let Some(d) = &args.gif_dir {
        for spec in &args.tasks {
            let fails = episodes.iter().filter(|e| e.task == spec.name && !e.success);
            let first = fails.clone().min_by_key(|e| e.episode).map(|e| e.episode);
            for e in fails.filter(|e| Some(e.episode) != first) {
                let _ = std::fs::remove_file(d.join(failure_gif(&e.task, e.seed)));
            }
        }
    }
    Ok(episodes)
}
