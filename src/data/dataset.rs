//! Training samples from demonstrations: z-score statistics, (observation, action chunk) pairs
//! with padding at episode ends, and a background loader thread that prepares batches while the
//! model trains (docs/DESIGN.md §4: chunk H = 10, observation horizon 1).
//!
//! Frame history (`context` C > 1, the BC-Transformer): the sample ending at step t holds the
//! frames t-C+1..=t, oldest first; steps before the episode start repeat frame 0 (robomimic's
//! frame-stack padding). Each frame gets its own action chunk, so the BC-Transformer (H = 1) gets
//! the per-frame actions a_{t-C+1..=t}. With C = 1 a sample is exactly the single-step one.

use super::{DataError, Episode, Result, ACTION_DIM, POINT_DIM, ROBOT_BASE_POS};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// Width of the proprioception vector: eef position (3), eef quaternion (4), gripper (2).
pub const PROPRIO_DIM: usize = 9;

/// ImageNet channel statistics: the ResNet's input convention.
const IMAGE_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGE_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Per-dimension z-score statistics of actions and proprioception (stored in checkpoints).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Action mean.
    pub action_mean: Vec<f32>,
    /// Action standard deviation (floored so constant dimensions stay finite).
    pub action_std: Vec<f32>,
    /// Proprioception mean.
    pub proprio_mean: Vec<f32>,
    /// Proprioception standard deviation (floored).
    pub proprio_std: Vec<f32>,
    /// Mean of the training instructions' text embeddings (each distinct instruction counted
    /// once); empty: embeddings are used as the text encoder gives them (runs before 2026-12-16).
    #[serde(default)]
    pub lang_mean: Vec<f32>,
    /// Scale applied after subtracting `lang_mean`: one over the root mean square norm of the
    /// centred training embeddings, so that they have unit norm on average.
    #[serde(default = "one")]
    pub lang_scale: f32,
}

fn one() -> f32 {
    1.0
}

/// Smallest standard deviation used for scaling (a gripper that never moves has std 0).
const STD_FLOOR: f32 = 1e-3;

fn mean_std(rows: impl Iterator<Item = Vec<f32>>, dim: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut s, mut s2, mut n) = (vec![0f64; dim], vec![0f64; dim], 0usize);
    for r in rows {
        for j in 0..dim {
            s[j] += r[j] as f64;
            s2[j] += (r[j] as f64).powi(2);
        }
        n += 1;
    }
    let n = n.max(1) as f64;
    let mean: Vec<f32> = s.iter().map(|v| (v / n) as f32).collect();
    let std = s2
        .iter()
        .zip(&s)
        .map(|(q, v)| (((q / n) - (v / n).powi(2)).max(0.0).sqrt() as f32).max(STD_FLOOR))
        .collect();
    (mean, std)
}

/// The proprioception vector of step `t`.
pub fn proprio_row(ep: &Episode, t: usize) -> Vec<f32> {
    proprio_vector(&ep.eef_pos[t * 3..t * 3 + 3], &ep.eef_quat[t * 4..t * 4 + 4], &ep.gripper_qpos[t * 2..t * 2 + 2])
}

/// The proprioception vector (unnormalised, [`PROPRIO_DIM`] wide) of a hand at `eef_pos` (world)
/// with orientation `eef_quat` and finger joints `gripper_qpos`: the one layout that the dataset
/// and the rollouts feed the policy.
pub fn proprio_vector(eef_pos: &[f32], eef_quat: &[f32], gripper_qpos: &[f32]) -> Vec<f32> {
    let mut v = Vec::with_capacity(PROPRIO_DIM);
    v.extend_from_slice(eef_pos);
    v.extend_from_slice(eef_quat);
    v.extend_from_slice(gripper_qpos);
    debug_assert_eq!(v.len(), PROPRIO_DIM);
    v
}

/// The origin of the point coordinates the policy sees (`model.point_frame`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointFrame {
    /// The robot base, as the cloud is stored (the paper).
    #[default]
    Base,
    /// The hand: every point minus the end effector's position, axes still the base's. A point
    /// token then says where a surface is *relative to the hand*, which is what a delta action
    /// must be computed from (EXPERIMENTS.md, session 5).
    Eef,
}

/// Moves the xyz of every point of `cloud` (stored in the base frame, [`POINT_DIM`] channels per
/// point) into `frame`, given the hand's world position `eef_pos`.
pub fn to_point_frame(cloud: &mut [f32], frame: PointFrame, eef_pos: &[f32]) {
    if frame == PointFrame::Base {
        return;
    }
    let o: [f32; 3] = std::array::from_fn(|k| eef_pos[k] - ROBOT_BASE_POS[k] as f32);
    for p in cloud.chunks_exact_mut(POINT_DIM) {
        for k in 0..3 {
            p[k] -= o[k];
        }
    }
}

impl Normalizer {
    /// Statistics over every step of `episodes`.
    pub fn fit(episodes: &[Episode]) -> Result<Normalizer> {
        if episodes.iter().all(|e| e.is_empty()) {
            return Err(DataError::Invalid("cannot compute statistics: the dataset has no steps".into()));
        }
        let acts = episodes.iter().flat_map(|e| e.actions.chunks_exact(ACTION_DIM).map(|c| c.to_vec()));
        let (action_mean, action_std) = mean_std(acts, ACTION_DIM);
        let props = episodes.iter().flat_map(|e| (0..e.len()).map(move |t| proprio_row(e, t)));
        let (proprio_mean, proprio_std) = mean_std(props, PROPRIO_DIM);
        Ok(Normalizer { action_mean, action_std, proprio_mean, proprio_std, lang_mean: Vec::new(), lang_scale: 1.0 })
    }

    /// Fits the instruction statistics to `embeddings` (instruction -> text embedding).
    /// Sentence embeddings of instructions that differ in one word ("open the left drawer",
    /// "open the right drawer") have cosine similarity near 0.96: centring them on their mean
    /// leaves mostly the part that tells them apart, which the policy then sees at unit scale.
    pub fn fit_lang(&mut self, embeddings: &HashMap<String, Vec<f32>>) -> Result<()> {
        let mut rows: Vec<&Vec<f32>> = embeddings.values().collect();
        let dim = rows.first().map_or(0, |r| r.len());
        if dim == 0 || rows.iter().any(|r| r.len() != dim || r.iter().any(|x| !x.is_finite())) {
            return Err(DataError::Invalid(format!("text embeddings must be non-empty, finite and of one width; found widths {:?}", rows.iter().map(|r| r.len()).collect::<Vec<_>>())));
        }
        rows.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal)); // order-independent sums
        let n = rows.len() as f64;
        let mean: Vec<f64> = (0..dim).map(|j| rows.iter().map(|r| r[j] as f64).sum::<f64>() / n).collect();
        let ms = rows.iter().map(|r| r.iter().zip(&mean).map(|(x, m)| (*x as f64 - m).powi(2)).sum::<f64>()).sum::<f64>() / n;
        self.lang_mean = mean.iter().map(|&m| m as f32).collect();
        // One instruction only: nothing to tell apart, keep the (zero) centred vector unscaled.
        self.lang_scale = if ms > 1e-12 { (1.0 / ms.sqrt()) as f32 } else { 1.0 };
        Ok(())
    }

    /// The model input for a text embedding: centred and scaled by the training statistics
    /// (unchanged when none were fitted); an error when its width differs from them.
    pub fn normalize_lang(&self, e: &[f32]) -> Result<Vec<f32>> {
        if self.lang_mean.is_empty() {
            return Ok(e.to_vec());
        }
        if e.len() != self.lang_mean.len() {
            return Err(DataError::Invalid(format!("text embedding of width {}; the run's statistics have width {}", e.len(), self.lang_mean.len())));
        }
        Ok(e.iter().zip(&self.lang_mean).map(|(x, m)| (x - m) * self.lang_scale).collect())
    }

    /// Normalises one action row in place.
    pub fn normalize_action(&self, a: &mut [f32]) {
        for (j, v) in a.iter_mut().enumerate() {
            *v = (*v - self.action_mean[j]) / self.action_std[j];
        }
    }

    /// Maps a normalised action row back to the environment's units.
    pub fn denormalize_action(&self, a: &mut [f32]) {
        for (j, v) in a.iter_mut().enumerate() {
            *v = *v * self.action_std[j] + self.action_mean[j];
        }
    }

    /// Normalises one proprioception row in place.
    pub fn normalize_proprio(&self, p: &mut [f32]) {
        for (j, v) in p.iter_mut().enumerate() {
            *v = (*v - self.proprio_mean[j]) / self.proprio_std[j];
        }
    }
}

/// Converts an RGB image `[H, W, 3]` u8 to `[3, S, S]` f32, ImageNet-normalised, box-filtered
/// down by the integer factor H / S (the demos are stored at 128 px; the tiny preset trains at 64).
pub fn image_to_chw(rgb: &[u8], h: usize, w: usize, size: usize) -> Result<Vec<f32>> {
    if size == 0 || h % size != 0 || w % size != 0 || h / size != w / size || rgb.len() != h * w * 3 {
        return Err(DataError::Invalid(format!(
            "image {h}x{w} ({} bytes) cannot be reduced to {size}x{size} by an integer factor",
            rgb.len()
        )));
    }
    let f = h / size;
    let inv = 1.0 / (255.0 * (f * f) as f32);
    let mut out = vec![0f32; 3 * size * size];
    for y in 0..size {
        for x in 0..size {
            for c in 0..3 {
                let mut acc = 0u32;
                for dy in 0..f {
                    for dx in 0..f {
                        acc += rgb[((y * f + dy) * w + (x * f + dx)) * 3 + c] as u32;
                    }
                }
                out[c * size * size + y * size + x] = (acc as f32 * inv - IMAGE_MEAN[c]) / IMAGE_STD[c];
            }
        }
    }
    Ok(out)
}

/// Training-time augmentation of a batch (`[train.augment]` in a config; all off by default).
/// Drawn from a generator seeded by `seed` and the batch's sample ids, so a batch is augmented
/// the same way whenever it is built (a resumed run repeats it exactly) and differently in every
/// epoch (the shuffled ids differ).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Augment {
    /// Random shift of each view by up to this many pixels (at the model's image size) along
    /// each axis, edges replicated (DrQ / Diffusion Policy's random crop after padding); 0: off.
    pub image_shift: usize,
    /// Brightness and contrast jitter: each view's are scaled by factors in [1 - c, 1 + c]; 0: off.
    pub color_jitter: f32,
    /// Standard deviation (m) of Gaussian noise on every point's xyz; 0: off.
    pub point_jitter: f32,
    /// Probability that a sample is mirrored across the robot's centre plane (world x = 0, which
    /// the base, the arm at its home pose, the two agent cameras at x = -/+0.75 and the lights
    /// are symmetric about): the left and right agent views swap and every view is flipped
    /// horizontally (the wrist camera too: it sits on the hand's axis of symmetry), point and
    /// hand x are negated, the hand's orientation and the rotation commands are reflected, and
    /// "left" and "right" swap in the instruction. A kitchen whose "right" drawer stands at
    /// x = -0.25 becomes one whose "left" drawer stands at +0.25: the places where the named
    /// fixture usually is stop being a shortcut (EXPERIMENTS.md, session 20). 0: off.
    pub mirror: f32,
    /// Probability that a sample's RGB channels are permuted (one of the five other orders, drawn
    /// uniformly; the same for every view and frame of the sample): a cream, brown or blue
    /// kitchen becomes a green, red or purple one. The eval split's colour schemes (green and red
    /// cabinets) never appear in training, and the push policies solved 76-93% of unseen
    /// train-split kitchens against 63-69% of eval ones (EXPERIMENTS.md session 26). 0: off (the
    /// default, then absent from saved configs).
    #[serde(skip_serializing_if = "is_zero_f32")]
    pub channel_shuffle: f32,
    /// Seed of the augmentation draws (mixed with the batch's sample ids).
    pub seed: u64,
}

// `data` sits below `model` (tests/layering.rs), so it cannot use `model::config::is_zero`.
fn is_zero_f32(x: &f32) -> bool {
    *x == 0.0
}

/// The channel orders [`Augment::channel_shuffle`] draws from (the identity first, never drawn).
const CHANNEL_ORDERS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];

/// The instruction of the mirrored scene: the words "left" and "right" swapped.
pub fn mirror_instruction(text: &str) -> String {
    text.split(' ').map(|w| match w {
        "left" => "right",
        "right" => "left",
        w => w,
    }).collect::<Vec<_>>().join(" ")
}

/// The index of the view that a mirror image of view `v` is taken from: the camera whose name
/// has "left" and "right" swapped, when there is one (the agent views), else `v` itself.
fn mirror_view(cameras: &[String], v: usize) -> usize {
    let partner = cameras[v].replace("left", "\0").replace("right", "left").replace('\0', "right");
    cameras.iter().position(|c| *c == partner).unwrap_or(v)
}

/// Mirrors a raw (unnormalised) proprioception row ([`proprio_vector`]): hand x negated, and the
/// hand orientation R becomes M R N, M the world's reflection of x and N the hand's own
/// reflection of y (the finger axis: palm, fingers and the wrist camera on the hand's x axis are
/// symmetric under it, so the reflected hand is this proper rotation, and a top-down hand at the
/// usual yaw keeps its orientation). As a quaternion, (w, x, y, z) becomes (z, -y, -x, w).
fn mirror_proprio(p: &mut [f32]) {
    p[0] = -p[0];
    let [w, x, y, z] = [p[3], p[4], p[5], p[6]];
    p[3..7].copy_from_slice(&[z, -y, -x, w]);
}

/// Mirrors a raw action row (delta position, delta axis-angle, gripper): dx, ry and rz negated
/// (the rotation command is applied in the world frame, `goal = dR R`, so dR becomes M dR M).
fn mirror_action(a: &mut [f32]) {
    a[0] = -a[0];
    a[4] = -a[4];
    a[5] = -a[5];
}

impl Augment {
    /// Whether sample `id` is mirrored (a draw from the seed and the id alone, so a sample is
    /// built the same way whenever it is built).
    pub fn mirrors(&self, id: usize) -> bool {
        if self.mirror <= 0.0 {
            return false;
        }
        let mut st = self.seed ^ 0x3C6E_F372_FE94_F82B ^ (id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        ((splitmix(&mut st) >> 40) as f32 / (1u64 << 24) as f32) < self.mirror
    }

    /// Whether any augmentation of [`Augment::apply`] is on (mirroring happens as a batch is built).
    pub fn active(&self) -> bool {
        self.image_shift > 0 || self.color_jitter > 0.0 || self.point_jitter > 0.0 || self.channel_shuffle > 0.0
    }

    /// Errors unless every setting is finite and in range for images of side `size`.
    pub fn validate(&self, size: usize) -> Result<()> {
        if !(self.color_jitter.is_finite() && (0.0..1.0).contains(&self.color_jitter)) {
            return Err(DataError::Invalid(format!("train.augment.color_jitter must be in [0, 1); found {}", self.color_jitter)));
        }
        if !(self.point_jitter.is_finite() && self.point_jitter >= 0.0) {
            return Err(DataError::Invalid(format!("train.augment.point_jitter must be a finite number >= 0; found {}", self.point_jitter)));
        }
        if !(self.channel_shuffle.is_finite() && (0.0..=1.0).contains(&self.channel_shuffle)) {
            return Err(DataError::Invalid(format!("train.augment.channel_shuffle must be a probability in [0, 1]; found {}", self.channel_shuffle)));
        }
        if !(self.mirror.is_finite() && (0.0..=1.0).contains(&self.mirror)) {
            return Err(DataError::Invalid(format!("train.augment.mirror must be a probability in [0, 1]; found {}", self.mirror)));
        }
        if self.image_shift >= size.max(1) {
            return Err(DataError::Invalid(format!("train.augment.image_shift must be smaller than the image size {size}; found {}", self.image_shift)));
        }
        Ok(())
    }

    /// Augments `b` in place (images: shift then colour, per sample and view, the same for every
    /// frame of a sample; points: xyz jitter).
    pub fn apply(&self, b: &mut Batch, ids: &[usize]) {
        if !self.active() {
            return;
        }
        let mut st = ids.iter().fold(self.seed ^ 0xA5A5_5A5A_0F0F_F0F0, |h, &i| splitmix(&mut (h ^ i as u64)));
        let mut uniform = move || (splitmix(&mut st) >> 40) as f32 / (1u64 << 24) as f32;
        let (s, views, frames) = (b.image_size, b.views, b.frames);
        let plane = s * s;
        let mut tmp = vec![0f32; plane];
        for sample in 0..b.size {
            // Drawn only when on, so the other augmentations' draws stay as they were.
            let order = if self.channel_shuffle > 0.0 && uniform() < self.channel_shuffle {
                Some(CHANNEL_ORDERS[1 + ((uniform() * 5.0) as usize).min(4)])
            } else {
                None
            };
            for v in 0..views {
                let p = self.image_shift as i64;
                let (dx, dy) = if p > 0 {
                    let r = |u: f32| ((u * (2 * p + 1) as f32) as i64).min(2 * p) - p;
                    (r(uniform()), r(uniform()))
                } else {
                    (0, 0)
                };
                let c = self.color_jitter;
                let (bright, contrast) = if c > 0.0 { (1.0 + c * (2.0 * uniform() - 1.0), 1.0 + c * (2.0 * uniform() - 1.0)) } else { (1.0, 1.0) };
                for f in 0..frames {
                    let img = ((sample * frames + f) * views + v) * 3 * plane;
                    for ch in 0..3 {
                        let chan = &mut b.images[img + ch * plane..img + (ch + 1) * plane];
                        if dx != 0 || dy != 0 {
                            for y in 0..s {
                                let sy = (y as i64 + dy).clamp(0, s as i64 - 1) as usize;
                                for x in 0..s {
                                    let sx = (x as i64 + dx).clamp(0, s as i64 - 1) as usize;
                                    tmp[y * s + x] = chan[sy * s + sx];
                                }
                            }
                            chan.copy_from_slice(&tmp);
                        }
                        if c > 0.0 {
                            // In [0, 1] pixel units: contrast about the view's mean, then brightness.
                            let (m, sd) = (IMAGE_MEAN[ch], IMAGE_STD[ch]);
                            let mean = chan.iter().map(|x| x * sd + m).sum::<f32>() / plane as f32;
                            for x in chan.iter_mut() {
                                let px = (((*x * sd + m) - mean) * contrast + mean) * bright;
                                *x = (px.clamp(0.0, 1.0) - m) / sd;
                            }
                        }
                    }
                    if let Some(order) = order {
                        // Channel c of the result is channel order[c] of the view, in [0, 1]
                        // pixel units (each channel has its own normalisation).
                        let view = &mut b.images[img..img + 3 * plane];
                        for i in 0..plane {
                            let px: [f32; 3] = std::array::from_fn(|c| view[c * plane + i] * IMAGE_STD[c] + IMAGE_MEAN[c]);
                            for c in 0..3 {
                                view[c * plane + i] = (px[order[c]] - IMAGE_MEAN[c]) / IMAGE_STD[c];
                            }
                        }
                    }
                }
            }
        }
        if self.point_jitter > 0.0 {
            for pt in b.points.chunks_exact_mut(POINT_DIM) {
                for x in &mut pt[..3] {
                    // Box-Muller from two uniforms in (0, 1].
                    let (u1, u2) = (1.0 - uniform(), uniform());
                    *x += self.point_jitter * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
                }
            }
        }
    }
}

/// A batch in host memory, shaped for `model::Observation` (whose doc describes the frame layout)
/// and the action chunks.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Samples in the batch.
    pub size: usize,
    /// Frames per sample (the dataset's context; 1 except for the BC-Transformer).
    pub frames: usize,
    /// `[B * frames, N, 6]` point clouds (sample-major, oldest frame first).
    pub points: Vec<f32>,
    /// Points per cloud.
    pub num_points: usize,
    /// `[B * frames, V, 3, S, S]` images.
    pub images: Vec<f32>,
    /// Views.
    pub views: usize,
    /// Image side.
    pub image_size: usize,
    /// `[B, text_dim]` instruction embeddings.
    pub lang: Vec<f32>,
    /// Embedding width.
    pub text_dim: usize,
    /// `[B * frames, 9]` normalised proprioception.
    pub proprio: Vec<f32>,
    /// `[B, frames, H, 7]` normalised action chunks, one per frame starting at that frame's step
    /// (`[B, H, 7]` for one frame; the per-frame actions `[B, frames, 7]` for H = 1).
    pub actions: Vec<f32>,
    /// Chunk length.
    pub horizon: usize,
    /// `[B, 4]`: per sample, its episode's last hand position (normalised as the proprioception's
    /// xyz, mirrored with the sample) and a weight, 1 for an expert demo, 0 for a policy-driven
    /// episode (its end is not a goal): the target of `fpvnet.aux_goal`.
    pub goal: Vec<f32>,
}

/// Demonstrations indexed by (episode, step), with the statistics and text embeddings they need.
pub struct Dataset {
    episodes: Vec<Episode>,
    index: Vec<(usize, usize)>,
    /// Action and proprio statistics.
    pub normalizer: Normalizer,
    /// Instruction -> frozen text embedding.
    pub embeddings: HashMap<String, Vec<f32>>,
    /// Chunk length.
    pub horizon: usize,
    /// Image side fed to the model.
    pub image_size: usize,
    /// Frames per sample (1: the current step only).
    pub context: usize,
    /// Training-time augmentation applied by [`Dataset::batch`] (off unless set).
    pub augment: Augment,
    /// The origin of the points in a batch ([`PointFrame::Base`] unless set).
    pub point_frame: PointFrame,
    /// Normalised action targets are clipped to `[-action_clip, action_clip]` (0: not clipped).
    pub action_clip: f32,
}

/// Samples every cloud of `e` down to `num_points` by farthest point sampling, once, instead of
/// inside the model at every training step (the point encoders FPS-sample clouds larger than
/// `model.num_points`). For clouds in the base frame the model then sees exactly the points, in
/// the same order, that its own FPS would have picked (the same kernel, from index 0, on the same
/// xyz); point jitter then moves the chosen points instead of perturbing the choice. It cuts the
/// clouds' memory by N / num_points (4x for 4096-point demos and a 1024-point model). Episodes
/// with at most `num_points` points (or `num_points` 0) are left as they are;
/// [`Episode::file_points`] still gives the collected count.
pub fn sample_points(e: &mut Episode, num_points: usize) {
    let n = e.num_points;
    if num_points == 0 || num_points >= n {
        return;
    }
    let t = e.len();
    let idx = crate::backend::cpu::fps::fps(&e.point_cloud, t, n, POINT_DIM, num_points, 0);
    let mut kept = Vec::with_capacity(t * num_points * POINT_DIM);
    for (f, frame) in idx.chunks(num_points).enumerate() {
        let cloud = &e.point_cloud[f * n * POINT_DIM..(f + 1) * n * POINT_DIM];
        for &i in frame {
            kept.extend_from_slice(&cloud[i as usize * POINT_DIM..(i as usize + 1) * POINT_DIM]);
        }
    }
    e.stored_points = e.file_points();
    e.point_cloud = kept;
    e.num_points = num_points;
}

impl Dataset {
    /// A dataset over `episodes`; `embeddings` must hold every episode's instruction. Each sample
    /// carries `context` frames (at least 1; see the module doc) and a `horizon`-step action
    /// chunk per frame.
    pub fn new(
        episodes: Vec<Episode>,
        normalizer: Normalizer,
        embeddings: HashMap<String, Vec<f32>>,
        horizon: usize,
        image_size: usize,
        context: usize,
    ) -> Result<Dataset> {
        if episodes.is_empty() {
            return Err(DataError::Invalid("the dataset has no episodes".into()));
        }
        if context == 0 || horizon == 0 {
            return Err(DataError::Invalid(format!("a sample needs at least one frame and one action; found context {context}, horizon {horizon}")));
        }
        let first = &episodes[0];
        for (i, e) in episodes.iter().enumerate() {
            e.validate()?;
            let same_points = e.num_points == first.num_points && e.file_points() == first.file_points();
            if e.cameras != first.cameras || e.height != first.height || e.width != first.width || !same_points {
                return Err(DataError::Invalid(format!(
                    "episode {i} has cameras {:?} at {}x{} with {} points; episode 0 has {:?} at {}x{} with {} points",
                    e.cameras,
                    e.height,
                    e.width,
                    e.file_points(),
                    first.cameras,
                    first.height,
                    first.width,
                    first.file_points()
                )));
            }
            if e.mask_images != first.mask_images {
                return Err(DataError::Invalid(format!(
                    "episode {i}'s images were {} to the crop, episode 0's {}; expected one kind for all training demos (collect them all with or all without --mask-images)",
                    if e.mask_images { "masked" } else { "not masked" },
                    if first.mask_images { "were" } else { "were not" }
                )));
            }
            if e.hand_points != first.hand_points {
                return Err(DataError::Invalid(format!(
                    "episode {i}'s clouds hold {} points sampled near the hand, episode 0's {}; expected one kind for all training demos (collect them all with one --hand-points)",
                    e.hand_points, first.hand_points
                )));
            }
            if e.crop != first.crop {
                return Err(DataError::Invalid(format!(
                    "episode {i}'s clouds were cropped to {:?}, episode 0's to {:?}; expected one crop for all training demos (collect them with one --crop)",
                    e.crop, first.crop
                )));
            }
            if !embeddings.contains_key(&e.lang) {
                return Err(DataError::Invalid(format!("episode {i}: no text embedding for instruction {:?}", e.lang)));
            }
            if e.chunk_len > 0 && e.chunk_len < horizon {
                return Err(DataError::Invalid(format!(
                    "episode {i} labels each step with a chunk of {} actions, but the model predicts {horizon}; expected chunks of at least {horizon} (collect them with a policy of that horizon)",
                    e.chunk_len
                )));
            }
        }
        image_to_chw(&vec![0; first.height * first.width * 3], first.height, first.width, image_size)?;
        let index = episodes.iter().enumerate().flat_map(|(i, e)| (0..e.len()).map(move |t| (i, t))).collect();
        Ok(Dataset { episodes, index, normalizer, embeddings, horizon, image_size, context, augment: Augment::default(), point_frame: PointFrame::Base, action_clip: 0.0 })
    }

    /// The same dataset with every cloud sampled down to `num_points` ([`sample_points`]).
    pub fn with_points(mut self, num_points: usize) -> Dataset {
        for e in &mut self.episodes {
            sample_points(e, num_points);
        }
        self
    }

    /// The same dataset with each of the first `steps` steps of every episode sampled `repeat`
    /// times per epoch (`train.start_steps` / `train.start_repeat`); the extra copies are
    /// distinct sample ids, so augmentation draws differ between them.
    pub fn with_start_repeat(mut self, steps: usize, repeat: usize) -> Dataset {
        let extra: Vec<(usize, usize)> =
            self.episodes.iter().enumerate().flat_map(|(i, e)| (0..e.len().min(steps)).map(move |t| (i, t))).collect();
        for _ in 1..repeat {
            self.index.extend_from_slice(&extra);
        }
        self
    }

    /// Number of samples (one per step of every episode, more with [`Dataset::with_start_repeat`]).
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The episodes.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Builds the batch of samples `ids`. Chunks that run past an episode's end repeat its last
    /// action (the robot holds still at the end of a demonstration, so this is what it did next);
    /// frames before its start repeat frame 0.
    pub fn batch(&self, ids: &[usize]) -> Result<Batch> {
        let first = &self.episodes[0];
        let (views, s, n) = (first.cameras.len(), self.image_size, first.num_points);
        let text_dim = self.embeddings.values().next().map(|v| v.len()).unwrap_or(0);
        let rows = ids.len() * self.context;
        let mut b = Batch {
            size: ids.len(),
            frames: self.context,
            points: Vec::with_capacity(rows * n * POINT_DIM),
            num_points: n,
            images: Vec::with_capacity(rows * views * 3 * s * s),
            views,
            image_size: s,
            lang: Vec::with_capacity(ids.len() * text_dim),
            text_dim,
            proprio: Vec::with_capacity(rows * PROPRIO_DIM),
            actions: Vec::with_capacity(rows * self.horizon * ACTION_DIM),
            horizon: self.horizon,
            goal: Vec::with_capacity(ids.len() * 4),
        };
        for &id in ids {
            let &(e, end) = self.index.get(id).ok_or_else(|| DataError::Invalid(format!("sample {id} out of range (len {})", self.len())))?;
            let ep = &self.episodes[e];
            let flip = self.augment.mirrors(id);
            // Allocates only for a mirrored sample (the plain path keeps no per-sample String).
            let mirrored;
            let lang = if flip {
                mirrored = mirror_instruction(&ep.lang);
                &mirrored
            } else {
                &ep.lang
            };
            let emb = self.embeddings.get(lang).ok_or_else(|| DataError::Invalid(format!("no text embedding for the mirrored instruction {lang:?}")))?;
            b.lang.extend(self.normalizer.normalize_lang(emb)?);
            let last = ep.len() - 1;
            let mut g = proprio_row(ep, last);
            if flip {
                mirror_proprio(&mut g);
            }
            self.normalizer.normalize_proprio(&mut g);
            b.goal.extend_from_slice(&g[..3]);
            b.goal.push(if ep.chunk_len == 0 { 1.0 } else { 0.0 });
            for i in 0..self.context {
                let t = (end + i + 1).saturating_sub(self.context);
                let at = b.points.len();
                b.points.extend_from_slice(&ep.point_cloud[t * n * POINT_DIM..(t + 1) * n * POINT_DIM]);
                let mut eef = [ep.eef_pos[t * 3], ep.eef_pos[t * 3 + 1], ep.eef_pos[t * 3 + 2]];
                if flip {
                    eef[0] = -eef[0];
                    for pt in b.points[at..].chunks_exact_mut(POINT_DIM) {
                        pt[0] = -pt[0];
                    }
                }
                to_point_frame(&mut b.points[at..], self.point_frame, &eef);
                for v in 0..views {
                    let src = if flip { mirror_view(&ep.cameras, v) } else { v };
                    let img = ep.image(src, t).ok_or_else(|| DataError::Invalid(format!("episode {e} step {t}: no image for view {src}")))?;
                    let mut chw = image_to_chw(img, ep.height, ep.width, s)?;
                    if flip {
                        for row in chw.chunks_exact_mut(s) {
                            row.reverse();
                        }
                    }
                    b.images.extend(chw);
                }
                let mut p = proprio_row(ep, t);
                if flip {
                    mirror_proprio(&mut p);
                }
                self.normalizer.normalize_proprio(&mut p);
                b.proprio.extend(p);
                for k in 0..self.horizon {
                    // A step with its own chunk label (a DAgger demo) learns that chunk.
                    let (src, row) = match ep.chunk_len {
                        0 => (&ep.actions, (t + k).min(ep.len() - 1)),
                        c => (&ep.action_chunks, t * c + k),
                    };
                    let mut a = src[row * ACTION_DIM..(row + 1) * ACTION_DIM].to_vec();
                    if flip {
                        mirror_action(&mut a);
                    }
                    self.normalizer.normalize_action(&mut a);
                    if self.action_clip > 0.0 {
                        a.iter_mut().for_each(|v| *v = v.clamp(-self.action_clip, self.action_clip));
                    }
                    b.actions.extend(a);
                }
            }
        }
        self.augment.apply(&mut b, ids);
        Ok(b)
    }

    /// The same dataset with its normalised action targets clipped to `[-clip, clip]` (0: off).
    pub fn with_action_clip(mut self, clip: f32) -> Dataset {
        self.action_clip = clip;
        self
    }

    /// The same dataset with `augment` applied to every batch; an error when a setting is out of
    /// range for the dataset's image size.
    pub fn with_augment(mut self, augment: Augment) -> Result<Dataset> {
        augment.validate(self.image_size)?;
        self.augment = augment;
        Ok(self)
    }

    /// The same dataset with its points moved into `frame` (see [`to_point_frame`]).
    pub fn with_point_frame(mut self, frame: PointFrame) -> Dataset {
        self.point_frame = frame;
        self
    }
}

/// A small deterministic RNG for shuffling (splitmix64), so loaders need no extra dependency.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Samples per epoch of episodes of lengths `lens` when the first `start_steps` steps of each
/// are sampled `start_repeat` times ([`Dataset::with_start_repeat`]).
pub fn samples_per_epoch(lens: impl IntoIterator<Item = usize>, start_steps: usize, start_repeat: usize) -> usize {
    lens.into_iter().map(|n| n + n.min(start_steps) * start_repeat.saturating_sub(1)).sum()
}

/// The sample order of one epoch: a seeded shuffle, cut into batches of `batch_size`; the last
/// partial batch is dropped when `drop_last` (it would give a noisier step).
pub fn epoch_batches(len: usize, batch_size: usize, seed: u64, epoch: u64, drop_last: bool) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..len).collect();
    let mut st = seed ^ epoch.wrapping_mul(0xD1B5_4A32_D192_ED03);
    for i in (1..len).rev() {
        let j = (splitmix(&mut st) % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    let mut out: Vec<Vec<usize>> = order.chunks(batch_size.max(1)).map(|c| c.to_vec()).collect();
    if drop_last && out.len() > 1 && out.last().map(|c| c.len() < batch_size).unwrap_or(false) {
        out.pop();
    }
    out
}

/// Prepares the batches of one epoch on a background thread, two ahead of the consumer, so the
/// model never waits for image conversion.
pub fn spawn_loader(data: Arc<Dataset>, batches: Vec<Vec<usize>>) -> Receiver<Result<Batch>> {
    let (tx, rx) = sync_channel(2);
    std::thread::spawn(move || {
        for ids in batches {
            if tx.send(data.batch(&ids)).is_err() {
                return; // the consumer stopped (e.g. NaN loss or Ctrl-C)
            }
        }
    });
    rx
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(t: usize, lang: &str) -> Episode {
        let cams = vec!["a".to_string()];
        let mut e = Episode::new(&cams, 4, 4);
        e.num_points = 2;
        e.joint_dim = 1;
        e.state_dim = 1;
        for i in 0..t {
            e.actions.extend([i as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
            e.images[0].extend(std::iter::repeat(i as u8).take(48));
            e.depths[0].extend(std::iter::repeat(1.0).take(16));
            e.point_cloud.extend(std::iter::repeat(i as f32).take(12));
            e.eef_pos.extend([i as f32, 0.0, 0.0]);
            e.eef_quat.extend([1.0, 0.0, 0.0, 0.0]);
            e.gripper_qpos.extend([0.0, 0.0]);
            e.joint_pos.push(0.0);
            e.states.push(0.0);
            e.rewards.push(0.0);
            e.dones.push(i + 1 == t);
        }
        e.lang = lang.into();
        e
    }

    #[test]
    fn statistics_and_chunk_padding() {
        let eps = vec![episode(3, "x")];
        let norm = Normalizer::fit(&eps).unwrap();
        assert!((norm.action_mean[0] - 1.0).abs() < 1e-6);
        let want_std = (2.0f32 / 3.0).sqrt();
        assert!((norm.action_std[0] - want_std).abs() < 1e-5, "{}", norm.action_std[0]);
        assert_eq!(norm.action_std[1], STD_FLOOR);
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps, norm.clone(), emb, 4, 2, 1).unwrap();
        assert_eq!(ds.len(), 3);
        let b = ds.batch(&[1]).unwrap();
        // Steps 1, 2, then the last action repeated twice; first action component normalised.
        let first: Vec<f32> = b.actions.chunks(7).map(|a| a[0] * want_std + 1.0).collect();
        for (g, w) in first.iter().zip([1.0, 2.0, 2.0, 2.0]) {
            assert!((g - w).abs() < 1e-5, "{first:?}");
        }
        assert_eq!(b.images.len(), 3 * 2 * 2);
        assert_eq!(b.lang, vec![0.5, 0.25]);
        assert_eq!(b.points, vec![1.0; 12]);
    }

    #[test]
    fn a_step_with_a_chunk_label_learns_that_chunk() {
        // A DAgger demo: the executed actions are 0, 1, 2; each step's label is its own plan
        // (10 t + k for k = 0..4), not the actions that followed it. A plain demo in the same
        // dataset keeps the sequential chunks.
        let mut dagger = episode(3, "x");
        dagger.chunk_len = 5;
        dagger.action_chunks = (0..3).flat_map(|t| (0..5).flat_map(move |k| [(10 * t + k) as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])).collect();
        let eps = vec![episode(3, "x"), dagger];
        let norm = Normalizer::fit(&eps).unwrap();
        let (mean, std) = (norm.action_mean[0], norm.action_std[0]);
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps.clone(), norm.clone(), emb.clone(), 4, 2, 1).unwrap();
        let first = |id: usize| -> Vec<f32> { ds.batch(&[id]).unwrap().actions.chunks(7).map(|a| (a[0] * std + mean).round()).collect() };
        assert_eq!(first(1), [1.0, 2.0, 2.0, 2.0], "plain demo: the next actions, the last repeated");
        assert_eq!(first(4), [10.0, 11.0, 12.0, 13.0], "DAgger demo step 1: its own plan");
        assert_eq!(first(5), [20.0, 21.0, 22.0, 23.0]);
        // Chunks shorter than the model's horizon are refused, naming both lengths.
        let err = Dataset::new(eps, norm, emb, 6, 2, 1).err().expect("chunks shorter than the horizon").to_string();
        assert!(err.contains("chunk of 5 actions") && err.contains("predicts 6"), "{err}");
    }

    #[test]
    fn action_clip_bounds_the_normalised_targets() {
        // Actions 0, 1, 2, 30 on the first component: 30 is ~1.7 std out of this normaliser.
        let mut e = episode(4, "x");
        e.actions[3 * 7] = 30.0;
        let norm = Normalizer::fit(std::slice::from_ref(&e)).unwrap();
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let plain = Dataset::new(vec![e.clone()], norm.clone(), emb.clone(), 4, 2, 1).unwrap();
        let clipped = Dataset::new(vec![e], norm, emb, 4, 2, 1).unwrap().with_action_clip(1.0);
        let (a, c) = (plain.batch(&[0]).unwrap().actions, clipped.batch(&[0]).unwrap().actions);
        assert!(a.iter().any(|v| v.abs() > 1.0), "{a:?}");
        for (x, y) in a.iter().zip(&c) {
            assert_eq!(*y, x.clamp(-1.0, 1.0));
        }
    }

    #[test]
    fn every_sample_carries_its_demos_last_hand_position_as_goal() {
        // Two plain demos of different lengths and a DAgger episode: a sample's goal is its own
        // episode's last hand position (normalised like proprio), weight 1; the DAgger one weight 0.
        let mut dagger = episode(3, "x");
        dagger.chunk_len = 4;
        dagger.action_chunks = vec![0.0; 3 * 4 * 7];
        let eps = vec![episode(4, "x"), episode(2, "x"), dagger];
        let norm = Normalizer::fit(&eps).unwrap();
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps, norm.clone(), emb.clone(), 4, 2, 1).unwrap();
        let b = ds.batch(&[0, 3, 4, 6]).unwrap();
        let goal = |last_x: f32, w: f32| {
            let mut p = vec![last_x, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
            norm.normalize_proprio(&mut p);
            vec![p[0], p[1], p[2], w]
        };
        let want: Vec<f32> = [goal(3.0, 1.0), goal(3.0, 1.0), goal(1.0, 1.0), goal(2.0, 0.0)].concat();
        assert_eq!(b.goal, want, "samples 0 and 3 of demo 0 (ends at x = 3), 4 of demo 1 (x = 1), 6 of the DAgger episode");
        // A mirrored sample's goal is mirrored: x negated before normalisation.
        let m = Dataset::new(vec![episode(4, "x")], norm.clone(), emb, 4, 2, 1).unwrap().with_augment(Augment { mirror: 1.0, ..Augment::default() });
        let m = m.unwrap().batch(&[1]).unwrap();
        let mut p = vec![-3.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        norm.normalize_proprio(&mut p);
        assert_eq!(&m.goal[..3], &p[..3]);
        assert_eq!(m.goal[3], 1.0);
    }

    #[test]
    fn mirroring_reflects_the_whole_sample_and_swaps_the_sides() {
        assert_eq!(mirror_instruction("open the left drawer"), "open the right drawer");
        assert_eq!(mirror_instruction("turn on the front right burner"), "turn on the front left burner");
        assert_eq!(mirror_instruction("put the leftover in the sink"), "put the leftover in the sink", "whole words only");
        // Three views (left, right agent view, wrist), 2x2 pixels, each pixel a different value.
        let cams: Vec<String> = ["left_agentview_image", "right_agentview_image", "eye_in_hand_image"].map(String::from).to_vec();
        assert_eq!((0..3).map(|v| mirror_view(&cams, v)).collect::<Vec<_>>(), [1, 0, 2]);
        let mut e = Episode::new(&cams, 2, 2);
        e.num_points = 2;
        e.joint_dim = 1;
        e.state_dim = 1;
        for i in 0..3 {
            e.actions.extend([0.1 * i as f32, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0]);
            for (v, img) in e.images.iter_mut().enumerate() {
                img.extend((0..12).map(|k| (100 * v + 10 * i + k) as u8));
            }
            e.depths.iter_mut().for_each(|d| d.extend([1.0; 4]));
            e.point_cloud.extend([0.3, 0.1, 0.9, 0.5, 0.5, 0.5, -0.2, 0.4, 1.0, 0.1, 0.2, 0.3]);
            e.eef_pos.extend([0.25 + 0.01 * i as f32, -0.1, 1.0]);
            e.eef_quat.extend([0.1, 0.7, 0.3, 0.6]);
            e.gripper_qpos.extend([0.02, 0.02]);
            e.joint_pos.push(0.0);
            e.states.push(0.0);
            e.rewards.push(0.0);
            e.dones.push(i == 2);
        }
        e.lang = "open the left drawer".into();
        let norm = Normalizer::fit(std::slice::from_ref(&e)).unwrap();
        let emb = HashMap::from([("open the left drawer".to_string(), vec![1.0, 0.0]), ("open the right drawer".to_string(), vec![0.0, 1.0])]);
        let plain = Dataset::new(vec![e.clone()], norm.clone(), emb.clone(), 2, 2, 1).unwrap();
        let every = Augment { mirror: 1.0, ..Augment::default() };
        let mirrored = Dataset::new(vec![e], norm.clone(), emb, 2, 2, 1).unwrap().with_augment(every).unwrap();
        let (a, m) = (plain.batch(&[1]).unwrap(), mirrored.batch(&[1]).unwrap());
        assert_eq!((a.lang.clone(), m.lang.clone()), (vec![1.0, 0.0], vec![0.0, 1.0]), "the instruction names the other side");
        // Points: x negated, everything else kept.
        for (p, q) in a.points.chunks(POINT_DIM).zip(m.points.chunks(POINT_DIM)) {
            assert_eq!((q[0], &q[1..]), (-p[0], &p[1..]));
        }
        // Views: the mirror of the left agent view is the right one flipped left-right; the wrist view is flipped.
        let px = |b: &Batch, v: usize, c: usize, y: usize, x: usize| b.images[((v * 3 + c) * 2 + y) * 2 + x];
        for c in 0..3 {
            for y in 0..2 {
                for x in 0..2 {
                    assert_eq!(px(&m, 0, c, y, x), px(&a, 1, c, y, 1 - x));
                    assert_eq!(px(&m, 1, c, y, x), px(&a, 0, c, y, 1 - x));
                    assert_eq!(px(&m, 2, c, y, x), px(&a, 2, c, y, 1 - x));
                }
            }
        }
        assert_ne!(a.images, m.images);
        // Proprio and actions: reflected before normalisation.
        let mut p = proprio_row(&plain.episodes[0], 1);
        mirror_proprio(&mut p);
        assert_eq!(&p[..7], &[-(0.25 + 0.01), -0.1, 1.0, 0.6, -0.3, -0.7, 0.1]);
        norm.normalize_proprio(&mut p);
        assert_eq!(m.proprio, p);
        // A hand whose x axis points along world y and z down (quaternion (0, s, s, 0)) is its own
        // mirror image: the quaternion only changes sign.
        let s2 = std::f32::consts::FRAC_1_SQRT_2;
        let mut q = vec![0.0, 0.0, 0.0, 0.0, s2, s2, 0.0, 0.0, 0.0];
        mirror_proprio(&mut q);
        assert_eq!(&q[3..7], &[0.0, -s2, -s2, 0.0]);
        let mut want = Vec::new();
        for k in 1..3 {
            let mut r = vec![-0.1 * k as f32, 0.2, 0.3, 0.4, -0.5, -0.6, 1.0];
            norm.normalize_action(&mut r);
            want.extend(r);
        }
        for (g, w) in m.actions.iter().zip(&want) {
            assert!((g - w).abs() < 1e-4, "{:?} vs {want:?}", m.actions);
        }
        // A probability of one half mirrors about half the ids, the same ones every time.
        let half = Augment { mirror: 0.5, seed: 3, ..Augment::default() };
        let n = (0..1000).filter(|&i| half.mirrors(i)).count();
        assert!((430..570).contains(&n), "{n} of 1000 mirrored");
        assert!((0..1000).all(|i| half.mirrors(i) == half.mirrors(i)) && !Augment::default().mirrors(7));
        assert!(Augment { mirror: 1.5, ..Augment::default() }.validate(64).is_err());
    }

    #[test]
    fn start_repeat_samples_the_first_steps_more_often() {
        let eps = vec![episode(5, "x"), episode(2, "x")];
        let norm = Normalizer::fit(&eps).unwrap();
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps, norm, emb, 4, 2, 1).unwrap().with_start_repeat(3, 3);
        // 7 steps once, plus two more copies of steps 0-2 of the first demo and 0-1 of the second.
        assert_eq!(ds.len(), 7 + 2 * (3 + 2));
        assert_eq!(samples_per_epoch([5, 2], 3, 3), ds.len());
        assert_eq!(samples_per_epoch([5, 2], 3, 1), 7, "repeat 1: unchanged");
        assert_eq!(samples_per_epoch([5, 2], 0, 4), 7, "no start steps: unchanged");
        let count = |e: usize, t: usize| ds.index.iter().filter(|&&p| p == (e, t)).count();
        assert_eq!((count(0, 0), count(0, 2), count(0, 3), count(0, 4), count(1, 1)), (3, 3, 1, 1, 3));
        // A repeated id builds the same sample as the original (augmentation off).
        let (a, b) = (ds.batch(&[0]).unwrap(), ds.batch(&[7]).unwrap());
        assert_eq!((a.actions, a.proprio, a.points), (b.actions, b.proprio, b.points));
    }

    #[test]
    fn eef_point_frame_subtracts_the_hand_in_the_base_frame() {
        let eps = vec![episode(3, "x")];
        let norm = Normalizer::fit(&eps).unwrap();
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps, norm, emb, 4, 2, 1).unwrap();
        let base = ds.batch(&[2]).unwrap();
        let ds = ds.with_point_frame(PointFrame::Eef);
        let eef = ds.batch(&[2]).unwrap();
        // Step 2: the hand is at world (2, 0, 0), i.e. at (2, 0, 0) - ROBOT_BASE_POS in the cloud's frame.
        for (p, q) in eef.points.chunks(POINT_DIM).zip(base.points.chunks(POINT_DIM)) {
            for k in 0..3 {
                let hand = [2.0, 0.0, 0.0][k] - ROBOT_BASE_POS[k] as f32;
                assert!((p[k] - (q[k] - hand)).abs() < 1e-6, "{p:?} vs {q:?}");
            }
            assert_eq!(p[3..], q[3..], "colours are not moved");
        }
        assert_ne!(eef.points, base.points);
        assert_eq!((eef.proprio, eef.actions), (base.proprio, base.actions));
    }

    #[test]
    fn instruction_embeddings_are_centred_and_scaled() {
        let mut norm = Normalizer::fit(&[episode(2, "x")]).unwrap();
        assert_eq!(norm.normalize_lang(&[0.3, 0.4]).unwrap(), vec![0.3, 0.4], "no statistics: unchanged");
        // Two near-parallel embeddings (cosine ~0.98) become opposite unit vectors.
        let emb = HashMap::from([("l".to_string(), vec![1.0, 0.1]), ("r".to_string(), vec![1.0, -0.1])]);
        norm.fit_lang(&emb).unwrap();
        let (l, r) = (norm.normalize_lang(&emb["l"]).unwrap(), norm.normalize_lang(&emb["r"]).unwrap());
        assert!((l[0]).abs() < 1e-6 && (l[1] - 1.0).abs() < 1e-5 && (r[1] + 1.0).abs() < 1e-5, "{l:?} {r:?}");
        assert!(norm.normalize_lang(&[1.0]).is_err());
        assert!(norm.clone().fit_lang(&HashMap::from([("a".to_string(), vec![f32::NAN])])).is_err());
        // A checkpoint written before the statistics existed reads as "unchanged".
        let old = r#"{"action_mean":[0],"action_std":[1],"proprio_mean":[0],"proprio_std":[1]}"#;
        let n: Normalizer = serde_json::from_str(old).unwrap();
        assert!(n.lang_mean.is_empty() && n.lang_scale == 1.0);
    }

    #[test]
    fn image_downsampling_averages_blocks() {
        // 2x2 image, one channel pattern: mean of all four pixels after a factor-2 reduction.
        let rgb = [0u8, 0, 0, 255, 255, 255, 255, 255, 255, 0, 0, 0];
        let out = image_to_chw(&rgb, 2, 2, 1).unwrap();
        assert!((out[0] - (0.5 - 0.485) / 0.229).abs() < 1e-5, "{out:?}");
        assert!(image_to_chw(&rgb, 2, 2, 3).is_err());
    }

    #[test]
    fn shuffles_are_seeded_permutations() {
        let a = epoch_batches(10, 3, 7, 0, false);
        assert_eq!(a, epoch_batches(10, 3, 7, 0, false));
        assert_ne!(a, epoch_batches(10, 3, 7, 1, false));
        let mut all: Vec<usize> = a.concat();
        all.sort();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
        assert_eq!(epoch_batches(10, 3, 7, 0, true).len(), 3);
    }

    #[test]
    fn channel_shuffle_permutes_a_samples_colours_alike_in_every_view() {
        // Two views whose channels differ (R, G, B are distinct ramps), eight samples.
        let mut e = episode(8, "x");
        e.cameras = vec!["a".into(), "b".into()];
        let ramp: Vec<u8> = (0..8 * 16).flat_map(|i| [(i % 97) as u8, (50 + i % 89) as u8, (200 - i % 83) as u8]).collect();
        e.images = vec![ramp.clone(), ramp.iter().map(|v| v / 2).collect()];
        e.depths = vec![Vec::new(), Vec::new()];
        let eps = vec![e];
        let norm = Normalizer::fit(&eps).unwrap();
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps.clone(), norm.clone(), emb.clone(), 4, 4, 1).unwrap();
        let ids: Vec<usize> = (0..8).collect();
        let plain = ds.batch(&ids).unwrap();
        let off = Dataset::new(eps, norm, emb, 4, 4, 1).unwrap().with_augment(Augment { seed: 5, ..Augment::default() }).unwrap();
        assert_eq!(off.batch(&ids).unwrap().images, plain.images, "off: unchanged");
        let on = ds.with_augment(Augment { channel_shuffle: 1.0, seed: 5, ..Augment::default() }).unwrap();
        let b = on.batch(&ids).unwrap();
        let plane = 16;
        let px = |imgs: &[f32], sample: usize, view: usize, c: usize, i: usize| imgs[((sample * 2 + view) * 3 + c) * plane + i] * IMAGE_STD[c] + IMAGE_MEAN[c];
        let mut seen = std::collections::HashSet::new();
        for sample in 0..8 {
            // The one order that maps the plain view onto the augmented one, for both views.
            let order = CHANNEL_ORDERS.iter().find(|o| {
                (0..2).all(|v| (0..3).all(|c| (0..plane).all(|i| (px(&b.images, sample, v, c, i) - px(&plain.images, sample, v, o[c], i)).abs() < 1e-5)))
            });
            let order = order.unwrap_or_else(|| panic!("sample {sample}: not a channel permutation of the plain views"));
            assert_ne!(*order, CHANNEL_ORDERS[0], "sample {sample}: probability 1 must permute");
            seen.insert(*order);
        }
        assert!(seen.len() >= 2, "eight samples drew a single order: {seen:?}");
        assert!(Augment { channel_shuffle: 1.5, ..Augment::default() }.validate(4).is_err());
        // Off is absent from a saved config; on, it round-trips.
        assert!(!toml::to_string(&Augment::default()).unwrap().contains("channel_shuffle"));
        let a = Augment { channel_shuffle: 0.5, ..Augment::default() };
        assert_eq!(toml::from_str::<Augment>(&toml::to_string(&a).unwrap()).unwrap(), a);
    }

    #[test]
    fn augmentation_keeps_shapes_and_ranges_and_is_seeded_by_the_ids() {
        let mut eps = vec![episode(6, "x")];
        // A gradient image so that a shift changes pixel values.
        eps[0].images[0] = (0..6 * 48).map(|i| ((i * 37) % 256) as u8).collect();
        let norm = Normalizer::fit(&eps).unwrap();
        let emb = HashMap::from([("x".to_string(), vec![0.5, 0.25])]);
        let ds = Dataset::new(eps, norm, emb, 4, 4, 1).unwrap();
        let plain = ds.batch(&[0, 3]).unwrap();
        let aug = Augment { image_shift: 2, color_jitter: 0.2, point_jitter: 0.01, seed: 9, mirror: 0.0, channel_shuffle: 0.0 };
        let ds = ds.with_augment(aug).unwrap();
        let a = ds.batch(&[0, 3]).unwrap();
        assert_eq!(a.images.len(), plain.images.len());
        assert_eq!(a.points.len(), plain.points.len());
        assert_eq!(a.actions, plain.actions, "actions are never augmented");
        assert_eq!(a.proprio, plain.proprio);
        assert_ne!(a.images, plain.images);
        // Pixels stay inside the normalised image of [0, 1] pixel values.
        for (i, x) in a.images.iter().enumerate() {
            let ch = (i / 16) % 3;
            let px = x * IMAGE_STD[ch] + IMAGE_MEAN[ch];
            assert!((-1e-5..=1.0 + 1e-5).contains(&px), "pixel {i}: {px}");
        }
        // Points move by centimetres at most, rgb channels not at all.
        for (p, q) in a.points.chunks(POINT_DIM).zip(plain.points.chunks(POINT_DIM)) {
            assert!(p[..3].iter().zip(&q[..3]).all(|(x, y)| (x - y).abs() < 0.08));
            assert_eq!(&p[3..], &q[3..]);
        }
        // Same ids, same draws; other ids, other draws.
        assert_eq!(ds.batch(&[0, 3]).unwrap().images, a.images);
        assert_ne!(ds.batch(&[3, 0]).unwrap().images, a.images);
        assert!(Augment { image_shift: 4, ..aug }.validate(4).is_err());
        assert!(Augment { color_jitter: f32::NAN, ..aug }.validate(4).is_err());
    }

    #[test]
    fn mismatched_episodes_and_missing_text_are_errors() {
        let eps = vec![episode(2, "x")];
        let norm = Normalizer::fit(&eps).unwrap();
        let e = Dataset::new(eps.clone(), norm.clone(), HashMap::new(), 4, 2, 1).err().unwrap().to_string();
        assert!(e.contains("no text embedding") && e.contains("\"x\""), "{e}");
        // Demos of another crop or another image masking do not mix.
        let emb: HashMap<String, Vec<f32>> = [("x".to_string(), vec![0.5; 4])].into();
        let mut masked = eps[0].clone();
        masked.mask_images = true;
        let e = Dataset::new(vec![eps[0].clone(), masked], norm.clone(), emb.clone(), 4, 2, 1).err().unwrap().to_string();
        assert!(e.contains("episode 1's images were masked") && e.contains("--mask-images"), "{e}");
        let mut hand = eps[0].clone();
        hand.hand_points = 2;
        let e = Dataset::new(vec![eps[0].clone(), hand], norm.clone(), emb.clone(), 4, 2, 1).err().unwrap().to_string();
        assert!(e.contains("episode 1's clouds hold 2 points sampled near the hand, episode 0's 0") && e.contains("--hand-points"), "{e}");
        let mut other = eps[0].clone();
        other.crop = crate::data::PointCrop::None;
        let e = Dataset::new(vec![eps[0].clone(), other], norm, emb, 4, 2, 1).err().unwrap().to_string();
        assert!(e.contains("episode 1's clouds were cropped to None"), "{e}");
    }
}
