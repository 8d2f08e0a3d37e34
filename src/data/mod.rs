//! Demonstration datasets: plain in-memory episodes, and (with the `sim` feature) HDF5 files in the
//! robomimic / RoboCasa layout.
//!
//! The types here hold flat `Vec` buffers and know nothing about HDF5, so that the model and the
//! trainer can use them in builds without the `sim` feature.

pub mod dataset;
#[cfg(feature = "sim")]
pub mod hdf5;

use serde::{Deserialize, Serialize};

/// The kitchen's camera set and the point and action widths (defined by the simulator, in its
/// always-compiled [`crate::sim::spec`]).
pub use crate::sim::spec::{ACTION_DIM, CAMERA_NAMES, POINT_DIM, ROBOT_BASE_POS};

/// Errors of the dataset code; messages say what was expected and what was found.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A key (group, dataset or attribute) the layout requires is absent.
    #[error("{file}: missing `{key}` ({why})")]
    Missing {
        /// The file (or "episode" for in-memory data).
        file: String,
        /// Path of the key inside the file.
        key: String,
        /// What the key is needed for.
        why: String,
    },
    /// An array has a shape other than the layout's.
    #[error("{file}: `{key}` has shape {found:?}, expected {expected}")]
    Shape {
        /// The file (or "episode" for in-memory data).
        file: String,
        /// Path of the key inside the file.
        key: String,
        /// The shape the layout needs, in words (e.g. "[T, 7]").
        expected: String,
        /// The shape found.
        found: Vec<usize>,
    },
    /// A value is out of its allowed range or inconsistent with the rest.
    #[error("{0}")]
    Invalid(String),
    /// The HDF5 library reported an error.
    #[error("{context}: {message}")]
    Hdf5 {
        /// What was being done.
        context: String,
        /// HDF5's message.
        message: String,
    },
    /// A file system operation failed.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The `env_args` attribute is not the JSON we expect.
    #[error("env_args: {0}")]
    Json(#[from] serde_json::Error),
}

/// Result type of this module.
pub type Result<T> = std::result::Result<T, DataError>;

/// The workspace box a stored cloud was cropped to (`fpv collect --crop`), kept in `env_args`
/// and in a run's metadata, so that `fpv eval` builds its clouds the way the demos were built.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointCrop {
    /// The kitchen workspace (`sim::pointcloud::KITCHEN_WORKSPACE`): collect's default, and what
    /// every file without this field was collected with.
    #[default]
    Kitchen,
    /// No crop.
    None,
    /// A box in the robot base frame: `[xmin, ymin, zmin, xmax, ymax, zmax]` (metres).
    Box([f32; 6]),
}

/// What a dataset was collected from; stored as JSON in `data.attrs["env_args"]`.
///
/// The robomimic-style `env_name` / `env_kwargs` keys are written as well, so tools that look for
/// them find the task and camera set-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvArgs {
    /// Task name, e.g. "OpenDrawer".
    pub task: String,
    /// Scene split, "train" or "eval".
    pub split: String,
    /// Seed of the first episode; episode i used `seed + i` (attempts, not kept demos).
    pub seed: u64,
    /// Camera names, in storage order.
    pub camera_names: Vec<String>,
    /// Image height in pixels.
    pub image_height: usize,
    /// Image width in pixels.
    pub image_width: usize,
    /// Points per stored point cloud.
    pub num_points: usize,
    /// Control rate in Hz.
    pub control_freq: f64,
    /// `fpv collect --noise-seed`: 0 (files before it have no such key) draws each attempt's
    /// expert noise from its scene seed; another value draws other noise in the same kitchens,
    /// so several files of one task and seed range hold differently perturbed demos of each
    /// kitchen.
    #[serde(default)]
    pub noise_seed: u64,
    /// `fpv collect --part-shift`: how far the instruction's part (drawer, burner, spout
    /// direction) was rotated from the scene seed's own choice (`sim::Env::new_shifted`). Absent
    /// when 0, so files without it read as 0.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub part_shift: usize,
    /// `fpv collect --detour K`: each demo began with a sideways detour of up to K steps whose
    /// states are labelled with the expert's command. Absent when 0.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub detour: usize,
    /// `fpv collect --miss-grasp P`: that fraction of attempts closed the hand short of the
    /// handle and pulled back before the expert recovered. Absent when 0.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub miss_grasp: f64,
    /// The crop of the stored clouds (`fpv collect --crop`; files without it used the kitchen's).
    #[serde(default)]
    pub crop: PointCrop,
    /// `fpv collect --mask-images`: every image pixel outside the crop (or hitting nothing) was
    /// stored black (`sim::pointcloud::PointCloudConfig::mask_images`). Absent when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mask_images: bool,
    /// `fpv collect --hand-points K`: the last K points of every cloud were sampled near the hand
    /// (`sim::pointcloud::PointCloudConfig::hand_points`). Absent when 0.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub hand_points: usize,
    /// How the scripted expert drove (`fpv collect --expert-*`); `None` in files older than it.
    #[serde(default)]
    pub expert: Option<ExpertRecord>,
}

fn is_zero_usize(x: &usize) -> bool {
    *x == 0
}

fn is_zero_f64(x: &f64) -> bool {
    *x == 0.0
}

/// The scripted expert's style of a demo file (`fpv collect --expert-gain`, `--expert-max-action`,
/// `--expert-approach`), so evaluation's shadow expert judges a policy by the demos' own expert.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExpertRecord {
    /// Tracking gain.
    pub gain: f64,
    /// Cap on each motion component of a command.
    pub max_action: f64,
    /// Whether the Drawer tasks approached the handle along the funnel (`--expert-approach funnel`).
    pub funnel: bool,
    /// Whether CloseDrawer pushed the drawer front instead of grasping the handle
    /// (`--expert-approach push`; absent in files written before it existed).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub push: bool,
}

impl ExpertRecord {
    /// The record of an expert with this gain, cap and approach.
    pub fn new(gain: f64, max_action: f64, approach: crate::sim::spec::Approach) -> ExpertRecord {
        use crate::sim::spec::Approach;
        ExpertRecord { gain, max_action, funnel: approach == Approach::Funnel, push: approach == Approach::Push }
    }

    /// The approach the record names.
    pub fn approach(&self) -> crate::sim::spec::Approach {
        use crate::sim::spec::Approach;
        match (self.push, self.funnel) {
            (true, _) => Approach::Push,
            (false, true) => Approach::Funnel,
            (false, false) => Approach::Waypoints,
        }
    }
}

/// Component order of a stored quaternion.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum QuatOrder {
    /// w, x, y, z: MuJoCo's order, which `fpv collect` stores.
    #[default]
    Wxyz,
    /// x, y, z, w: robosuite's order (robomimic and RoboCasa datasets).
    Xyzw,
}

/// Where a demo's arrays are found (the `[data.keys]` section of a config). Observation keys are
/// relative to `data/demo_<i>/obs/`, action keys to `data/demo_<i>/`. The defaults are the names
/// `fpv collect` writes; [`KeyMap::robocasa`] gives RoboCasa's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KeyMap {
    /// RGB image keys `[T, H, W, 3]` u8, one per policy view, in the order the model sees them.
    /// A depth map is read from the same key with `_image` replaced by `_depth` when it exists.
    pub images: Vec<String>,
    /// The fused point cloud `[T, N, 6]`; optional (RoboCasa's datasets have none).
    pub point_cloud: String,
    /// End-effector position `[T, 3]`.
    pub eef_pos: String,
    /// End-effector quaternion `[T, 4]`.
    pub eef_quat: String,
    /// Component order of `eef_quat` in the file; converted to w-x-y-z (ours) on reading.
    pub eef_quat_order: QuatOrder,
    /// Gripper finger positions `[T, 2]`.
    pub gripper_qpos: String,
    /// Arm joint positions `[T, J]`; optional for training.
    pub joint_pos: String,
    /// Action datasets `[T, k]`, concatenated along the last axis into the 7 action columns
    /// (delta position 3, delta axis-angle 3, gripper 1).
    pub actions: Vec<String>,
}

impl Default for KeyMap {
    fn default() -> Self {
        KeyMap {
            images: CAMERA_NAMES.iter().map(|c| format!("{c}_image")).collect(),
            point_cloud: "point_cloud".into(),
            eef_pos: "robot0_eef_pos".into(),
            eef_quat: "robot0_eef_quat".into(),
            eef_quat_order: QuatOrder::Wxyz,
            gripper_qpos: "robot0_gripper_qpos".into(),
            joint_pos: "robot0_joint_pos".into(),
            actions: vec!["actions".into()],
        }
    }
}

impl KeyMap {
    /// RoboCasa's naming (its v0.1 datasets, PandaOmron): the left, right and wrist cameras, the
    /// arm's relative actions from `action_dict/` (its 12-wide `actions` also holds the mobile
    /// base), and robosuite's x-y-z-w quaternion.
    pub fn robocasa() -> KeyMap {
        KeyMap {
            images: ["robot0_agentview_left_image", "robot0_agentview_right_image", "robot0_eye_in_hand_image"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            eef_quat_order: QuatOrder::Xyzw,
            actions: ["action_dict/rel_pos", "action_dict/rel_rot_axis_angle", "action_dict/gripper"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            ..KeyMap::default()
        }
    }
}

/// How `fpv train` reads demo files (the `[data]` section of a config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Train on the demos listed in `mask/<filter_key>` of each file that has that mask (every
    /// demo of a file without it); `""` trains on every demo.
    pub filter_key: String,
    /// Where the arrays are.
    pub keys: KeyMap,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig { filter_key: "train".into(), keys: KeyMap::default() }
    }
}

/// Proprioception at one step as the simulator reports it (world frame; MuJoCo's w-x-y-z quaternion).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Proprio {
    /// End-effector position (metres).
    pub eef_pos: [f32; 3],
    /// End-effector orientation quaternion, in the order the simulator gives it.
    pub eef_quat: [f32; 4],
    /// Finger joint positions of the parallel gripper.
    pub gripper_qpos: [f32; 2],
    /// Arm joint positions (J of them).
    pub joint_pos: Vec<f32>,
}

/// One camera's frame: RGB `[H, W, 3]` u8 row-major (row 0 at the top) and depth `[H, W]` metres.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// RGB bytes, `H * W * 3`.
    pub rgb: Vec<u8>,
    /// Depth in metres along the optical axis, `H * W`.
    pub depth: Vec<f32>,
}

/// Everything recorded at one control step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Step {
    /// One frame per camera, in the episode's camera order.
    pub frames: Vec<Frame>,
    /// Fused point cloud, `N * 6` (xyz, rgb).
    pub point_cloud: Vec<f32>,
    /// Proprioception.
    pub proprio: Proprio,
    /// The action taken at this step.
    pub action: [f32; ACTION_DIM],
    /// Full MuJoCo state before the action (for replay).
    pub state: Vec<f64>,
    /// Reward after the action (1 on success, else 0).
    pub reward: f32,
    /// Whether the episode ended after this step.
    pub done: bool,
    /// The chunk of actions that labels this step as a training target, when it is not simply the
    /// next actions of the episode (`fpv collect --policy`: the expert's own plan from this state,
    /// [`Episode::action_chunks`]); empty otherwise. Every step of an episode has one or none.
    pub plan: Vec<[f32; ACTION_DIM]>,
}

/// [`Episode::stalls`]: the hand's displacement (m) over [`STALL_LOOKAHEAD`] steps below which a
/// step stands still.
pub const STALL_MOVE: f32 = 0.005;
/// [`Episode::stalls`]: how many steps ahead the displacement is measured.
pub const STALL_LOOKAHEAD: usize = 5;
/// [`Episode::stalls`]: the label (action units, 0.2 = 1 cm per step) a standing step must
/// command on some position axis to be a stall.
pub const STALL_LABEL: f32 = 0.2;

/// A whole demonstration as flat, time-major buffers (the shapes of the HDF5 datasets).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    /// Camera names, in storage order.
    pub cameras: Vec<String>,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// Points per step in `point_cloud` (0 when the file had none).
    pub num_points: usize,
    /// Points per cloud in the file it was read from when its clouds were sampled down for a
    /// model since ([`dataset::sample_points`]); 0 when they were not. See [`Episode::file_points`].
    pub stored_points: usize,
    /// The crop its clouds were built with (from the file's `env_args`).
    pub crop: PointCrop,
    /// Whether its images were masked to that crop (from the file's `env_args`).
    pub mask_images: bool,
    /// How many of its points per cloud were sampled near the hand (from the file's `env_args`).
    pub hand_points: usize,
    /// The expert that recorded it (from the file's `env_args`; `None` when they do not say).
    pub expert: Option<ExpertRecord>,
    /// Arm joints per step in `joint_pos`.
    pub joint_dim: usize,
    /// State width per step in `states`.
    pub state_dim: usize,
    /// `[T, 7]`.
    pub actions: Vec<f32>,
    /// Per camera `[T, H, W, 3]`.
    pub images: Vec<Vec<u8>>,
    /// Per camera `[T, H, W]` (stored as `[T, H, W, 1]`); empty per camera when the file had none.
    pub depths: Vec<Vec<f32>>,
    /// `[T, N, 6]`.
    pub point_cloud: Vec<f32>,
    /// `[T, 3]`.
    pub eef_pos: Vec<f32>,
    /// `[T, 4]`.
    pub eef_quat: Vec<f32>,
    /// `[T, 2]`.
    pub gripper_qpos: Vec<f32>,
    /// `[T, J]`.
    pub joint_pos: Vec<f32>,
    /// `[T, S]`.
    pub states: Vec<f64>,
    /// `[T]`.
    pub rewards: Vec<f32>,
    /// `[T]`.
    pub dones: Vec<bool>,
    /// `[T, C, 7]`: per step, the action chunk to learn from that step (C = `chunk_len`), when the
    /// episode's own next actions are not it (DAgger: the actions are another policy's, the
    /// chunk the expert's plan from each visited state). Empty, with `chunk_len` 0, otherwise.
    pub action_chunks: Vec<f32>,
    /// Steps per chunk of `action_chunks` (0: none).
    pub chunk_len: usize,
    /// The MJCF of the scene, for replay.
    pub model_file: String,
    /// The language instruction.
    pub lang: String,
    /// Scene seed of this episode, when known (stored as the demo attribute `seed`).
    pub seed: Option<u64>,
}

impl Episode {
    /// An empty episode for the given camera set-up; the other widths are fixed by the first step.
    pub fn new(cameras: &[String], height: usize, width: usize) -> Self {
        Episode {
            cameras: cameras.to_vec(),
            height,
            width,
            images: vec![Vec::new(); cameras.len()],
            depths: vec![Vec::new(); cameras.len()],
            ..Default::default()
        }
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.actions.len() / ACTION_DIM
    }

    /// Points per cloud as collected (what a rollout must render for a policy trained on this
    /// episode), also after its clouds were sampled down for a model.
    pub fn file_points(&self) -> usize {
        if self.stored_points > 0 {
            self.stored_points
        } else {
            self.num_points
        }
    }

    /// Whether no step was recorded.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Appends a step, checking its sizes against the episode's (the first step fixes N, J and S).
    pub fn push(&mut self, step: &Step) -> Result<()> {
        let t = self.len();
        let bad = |what: &str, expected: usize, found: usize| {
            DataError::Invalid(format!("step {t}: {what} has {found} values, expected {expected}"))
        };
        if step.frames.len() != self.cameras.len() {
            return Err(bad("frames", self.cameras.len(), step.frames.len()));
        }
        let px = self.height * self.width;
        for (c, f) in step.frames.iter().enumerate() {
            if f.rgb.len() != px * 3 {
                return Err(bad(&format!("{} rgb", self.cameras[c]), px * 3, f.rgb.len()));
            }
            if f.depth.len() != px {
                return Err(bad(&format!("{} depth", self.cameras[c]), px, f.depth.len()));
            }
        }
        if !step.point_cloud.len().is_multiple_of(POINT_DIM) {
            return Err(DataError::Invalid(format!(
                "step {}: point cloud has {} values, not a multiple of {POINT_DIM}",
                self.len(),
                step.point_cloud.len()
            )));
        }
        if self.is_empty() {
            self.num_points = step.point_cloud.len() / POINT_DIM;
            self.joint_dim = step.proprio.joint_pos.len();
            self.state_dim = step.state.len();
            self.chunk_len = step.plan.len();
        }
        if step.plan.len() != self.chunk_len {
            return Err(bad("plan (actions)", self.chunk_len, step.plan.len()));
        }
        if step.point_cloud.len() != self.num_points * POINT_DIM {
            return Err(bad("point cloud", self.num_points * POINT_DIM, step.point_cloud.len()));
        }
        if step.proprio.joint_pos.len() != self.joint_dim {
            return Err(bad("joint_pos", self.joint_dim, step.proprio.joint_pos.len()));
        }
        if step.state.len() != self.state_dim {
            return Err(bad("state", self.state_dim, step.state.len()));
        }
        for (c, f) in step.frames.iter().enumerate() {
            self.images[c].extend_from_slice(&f.rgb);
            self.depths[c].extend_from_slice(&f.depth);
        }
        self.actions.extend_from_slice(&step.action);
        self.point_cloud.extend_from_slice(&step.point_cloud);
        self.eef_pos.extend_from_slice(&step.proprio.eef_pos);
        self.eef_quat.extend_from_slice(&step.proprio.eef_quat);
        self.gripper_qpos.extend_from_slice(&step.proprio.gripper_qpos);
        self.joint_pos.extend_from_slice(&step.proprio.joint_pos);
        self.states.extend_from_slice(&step.state);
        self.rewards.push(step.reward);
        self.dones.push(step.done);
        self.action_chunks.extend(step.plan.iter().flatten());
        Ok(())
    }

    /// Checks that every buffer has the length its shape implies (used before writing and after
    /// reading, so a bad episode is reported by name instead of producing a bad file).
    pub fn validate(&self) -> Result<()> {
        let t = self.len();
        if t == 0 {
            return Err(DataError::Invalid("episode has no steps".into()));
        }
        if self.actions.len() != t * ACTION_DIM {
            return Err(DataError::Invalid(format!(
                "actions has {} values, not a multiple of {ACTION_DIM}",
                self.actions.len()
            )));
        }
        let px = self.height * self.width;
        let checks: Vec<(String, usize, usize)> = self
            .cameras
            .iter()
            .enumerate()
            .flat_map(|(c, name)| {
                let mut v = vec![(
                    format!("{name}_image"),
                    self.images.get(c).map_or(0, |b| b.len()),
                    t * px * 3,
                )];
                let d = self.depths.get(c).map_or(0, |b| b.len());
                // Depth is optional (robomimic files often have none), but never partial.
                if d != 0 {
                    v.push((format!("{name}_depth"), d, t * px));
                }
                v
            })
            .chain([
                ("point_cloud".to_string(), self.point_cloud.len(), t * self.num_points * POINT_DIM),
                ("robot0_eef_pos".to_string(), self.eef_pos.len(), t * 3),
                ("robot0_eef_quat".to_string(), self.eef_quat.len(), t * 4),
                ("robot0_gripper_qpos".to_string(), self.gripper_qpos.len(), t * 2),
                ("robot0_joint_pos".to_string(), self.joint_pos.len(), t * self.joint_dim),
                ("states".to_string(), self.states.len(), t * self.state_dim),
                ("rewards".to_string(), self.rewards.len(), t),
                ("dones".to_string(), self.dones.len(), t),
                ("action_chunks".to_string(), self.action_chunks.len(), t * self.chunk_len * ACTION_DIM),
            ])
            .collect();
        if self.images.len() != self.cameras.len() {
            return Err(DataError::Invalid(format!(
                "{} image buffers for {} cameras",
                self.images.len(),
                self.cameras.len()
            )));
        }
        for (key, found, expected) in checks {
            if found != expected {
                return Err(DataError::Invalid(format!(
                    "episode `{key}` has {found} values, expected {expected} for T = {t}"
                )));
            }
        }
        // A NaN or infinity in what the model reads would surface much later as a NaN loss.
        let floats: [(&str, &[f32]); 7] = [
            ("actions", &self.actions),
            ("action_chunks", &self.action_chunks),
            ("point_cloud", &self.point_cloud),
            ("robot0_eef_pos", &self.eef_pos),
            ("robot0_eef_quat", &self.eef_quat),
            ("robot0_gripper_qpos", &self.gripper_qpos),
            ("robot0_joint_pos", &self.joint_pos),
        ];
        for (key, v) in floats {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(DataError::Invalid(format!(
                    "episode `{key}` holds {} at value {i} (step {}); expected finite numbers",
                    v[i],
                    i / (v.len() / t).max(1)
                )));
            }
        }
        Ok(())
    }

    /// The steps of a DAgger episode (one with [`Episode::action_chunks`]) where the policy
    /// stalled: the hand moves less than [`STALL_MOVE`] m over the next [`STALL_LOOKAHEAD`]
    /// steps while the step's label commands at least [`STALL_LABEL`] on a position axis. The
    /// policy, not the label, acted, so such a stretch repeats one state with one label for tens
    /// to hundreds of steps (EXPERIMENTS.md session 26). All `false` for a plain demo.
    pub fn stalls(&self) -> Vec<bool> {
        let t = self.len();
        if self.chunk_len == 0 || self.eef_pos.len() != t * 3 {
            return vec![false; t];
        }
        (0..t)
            .map(|i| {
                // The last steps have no full look-ahead: never stalls.
                let j = i + STALL_LOOKAHEAD;
                if j >= t {
                    return false;
                }
                let moved = (0..3).map(|k| (self.eef_pos[3 * j + k] - self.eef_pos[3 * i + k]).powi(2)).sum::<f32>().sqrt();
                let label = &self.action_chunks[i * self.chunk_len * ACTION_DIM..][..3];
                moved < STALL_MOVE && label.iter().any(|a| a.abs() >= STALL_LABEL)
            })
            .collect()
    }

    /// Keeps only the steps `t` with `keep[t]` (every per-step buffer; the widths stay), e.g. to
    /// drop a DAgger episode's stalls. Each step of a DAgger episode is its own training sample
    /// (its label is its own chunk), so removing steps changes no other step's target; a plain
    /// demo learns from its next actions, so this is for DAgger episodes only. An error when
    /// `keep` is not one flag per step or would keep nothing.
    pub fn retain_steps(&mut self, keep: &[bool]) -> Result<()> {
        let t = self.len();
        if keep.len() != t {
            return Err(DataError::Invalid(format!("retain_steps: expected {t} flags (one per step), found {}", keep.len())));
        }
        if !keep.iter().any(|&k| k) {
            return Err(DataError::Invalid("retain_steps: every step would be dropped".into()));
        }
        fn filter<T: Copy>(v: &mut Vec<T>, t: usize, keep: &[bool]) {
            if v.is_empty() {
                return;
            }
            let w = v.len() / t;
            *v = keep.iter().enumerate().filter(|(_, &k)| k).flat_map(|(i, _)| v[i * w..(i + 1) * w].iter().copied()).collect();
        }
        for b in &mut self.images {
            filter(b, t, keep);
        }
        for b in &mut self.depths {
            filter(b, t, keep);
        }
        filter(&mut self.actions, t, keep);
        filter(&mut self.point_cloud, t, keep);
        filter(&mut self.eef_pos, t, keep);
        filter(&mut self.eef_quat, t, keep);
        filter(&mut self.gripper_qpos, t, keep);
        filter(&mut self.joint_pos, t, keep);
        filter(&mut self.states, t, keep);
        filter(&mut self.rewards, t, keep);
        filter(&mut self.dones, t, keep);
        filter(&mut self.action_chunks, t, keep);
        self.validate()
    }

    /// The state at step `t` (a slice of width `state_dim`), or `None` past the end.
    pub fn state(&self, t: usize) -> Option<&[f64]> {
        let s = self.state_dim;
        self.states.get(t * s..(t + 1) * s)
    }

    /// The RGB image of camera `c` at step `t`, `[H, W, 3]`.
    pub fn image(&self, c: usize, t: usize) -> Option<&[u8]> {
        let n = self.height * self.width * 3;
        self.images.get(c)?.get(t * n..(t + 1) * n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(n: usize, j: usize) -> Step {
        Step {
            frames: vec![Frame { rgb: vec![7; 2 * 3 * 3], depth: vec![1.0; 2 * 3] }],
            point_cloud: vec![0.5; n * POINT_DIM],
            proprio: Proprio { joint_pos: vec![0.1; j], ..Default::default() },
            action: [0.0; ACTION_DIM],
            state: vec![0.0; 4],
            reward: 0.0,
            done: false,
            plan: Vec::new(),
        }
    }

    #[test]
    fn push_fixes_widths_and_rejects_mismatch() {
        let mut ep = Episode::new(&["cam".to_string()], 2, 3);
        ep.push(&step(5, 7)).unwrap();
        ep.push(&step(5, 7)).unwrap();
        assert_eq!(ep.len(), 2);
        assert_eq!(ep.num_points, 5);
        assert_eq!(ep.joint_dim, 7);
        ep.validate().unwrap();
        let err = ep.push(&step(4, 7)).unwrap_err().to_string();
        assert!(err.contains("point cloud has 24 values, expected 30"), "{err}");
        assert_eq!(ep.len(), 2, "a rejected step must not be half-appended");
        let mut bad = step(5, 7);
        bad.frames[0].rgb.pop();
        assert!(ep.push(&bad).is_err());
        // Chunk labels: every step has one of the first step's length, or none.
        let mut planned = step(5, 7);
        planned.plan = vec![[0.5; ACTION_DIM]; 3];
        let err = ep.push(&planned).unwrap_err().to_string();
        assert!(err.contains("plan (actions) has 3 values, expected 0"), "{err}");
        let mut ep = Episode::new(&["cam".to_string()], 2, 3);
        ep.push(&planned).unwrap();
        assert_eq!((ep.chunk_len, ep.action_chunks.len()), (3, 21));
        ep.validate().unwrap();
    }

    #[test]
    fn a_dagger_episodes_stalls_are_found_and_dropped() {
        // Hand at x = 0, 0.01, ... for steps 0-3, then standing at 0.03 for steps 4-11 while the
        // label says +0.4 (x); the last 3 steps move again. Each step's label carries its own
        // index as its z rotation so the kept steps can be told apart.
        let mut ep = Episode::new(&["cam".to_string()], 2, 3);
        let xs = [0.0, 0.01, 0.02, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.05, 0.07, 0.09];
        for (i, &x) in xs.iter().enumerate() {
            let mut s = step(5, 2);
            s.proprio.eef_pos = [x, 0.0, 0.0];
            s.action = [0.4, 0.0, 0.0, 0.0, 0.0, i as f32, -1.0];
            s.plan = vec![s.action; 2];
            s.frames[0].rgb = vec![i as u8; 18];
            ep.push(&s).unwrap();
        }
        let stalls = ep.stalls();
        // Step t stalls when |x(t + 5) - x(t)| < 5 mm: steps 3-6 (0.03 -> 0.03); step 7 sees 0.05;
        // steps 10-14 have no full look-ahead.
        let want: Vec<bool> = (0..15).map(|t| (3..=6).contains(&t)).collect();
        assert_eq!(stalls, want);
        // A small label is not a stall; a plain demo has none.
        let mut quiet = ep.clone();
        quiet.action_chunks.iter_mut().step_by(ACTION_DIM).for_each(|a| *a = 0.1);
        assert!(quiet.stalls().iter().all(|&s| !s));
        let mut plain = ep.clone();
        plain.action_chunks.clear();
        plain.chunk_len = 0;
        assert!(plain.stalls().iter().all(|&s| !s));
        // Dropping steps 4-6 keeps every buffer aligned.
        let keep: Vec<bool> = (0..15).map(|t| !(4..=6).contains(&t)).collect();
        ep.retain_steps(&keep).unwrap();
        assert_eq!(ep.len(), 12);
        let ids: Vec<u8> = (0..12).map(|t| ep.image(0, t).unwrap()[0]).collect();
        assert_eq!(ids, [0, 1, 2, 3, 7, 8, 9, 10, 11, 12, 13, 14]);
        let label_ids: Vec<f32> = (0..12).map(|t| ep.action_chunks[t * 2 * ACTION_DIM + 5]).collect();
        assert_eq!(label_ids, ids.iter().map(|&i| i as f32).collect::<Vec<_>>());
        assert_eq!(ep.eef_pos[3 * 4], 0.03);
        assert!(ep.retain_steps(&[true; 3]).unwrap_err().to_string().contains("expected 12 flags"));
        assert!(ep.retain_steps(&[false; 12]).unwrap_err().to_string().contains("every step"));
    }

    #[test]
    fn validate_rejects_empty_and_truncated() {
        let ep = Episode::new(&["cam".to_string()], 2, 3);
        assert!(ep.validate().is_err());
        let mut ep = Episode::new(&["cam".to_string()], 2, 3);
        ep.push(&step(1, 2)).unwrap();
        ep.rewards.clear();
        let err = ep.validate().unwrap_err().to_string();
        assert!(err.contains("rewards"), "{err}");
    }
}
