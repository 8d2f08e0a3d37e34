//! Model, diffusion and training hyperparameters. Every field defaults to the paper's value
//! (docs/DESIGN.md §4, the paper's hyperparameter table); `configs/*.toml` override only what differs.
//! One config per architecture (LeRobot's one configuration per policy): `[model]` holds what
//! every architecture shares, `[fpvnet]`, `[dp3]` and `[bct]` each architecture's own sizes, of
//! which only the config's own architecture's section is read, checked and saved.

pub use crate::data::dataset::PointFrame;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which modalities go where (the paper's fusion study).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// Point + language tokens; the condition is the noise level only.
    PcOnly,
    /// Image + language tokens; the condition is the noise level only.
    RgbOnly,
    /// Point + image + language tokens; the condition is the noise level only.
    Concat,
    /// Image + language tokens; the condition is the point CLS vector.
    CondOnPc,
    /// FPV-Net: point + language tokens; the condition is the image CLS vector.
    CondOnRgb,
}

/// Which image features become tokens.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageTokens {
    /// One global-average-pooled token per view.
    Global,
    /// Global token + the flattened ResNet stage-4 map: 4x4 at 128 px (17 tokens per view).
    Local4x4,
    /// Global token + the flattened ResNet stage-3 map: 8x8 at 128 px (65 tokens per view;
    /// 4x4 at the tiny preset's 64 px).
    Local8x8,
}

/// How the condition vector is obtained from the conditioning modality's tokens.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CondVector {
    /// A learnable CLS token through a small transformer; its output is the condition.
    Cls,
    /// Max-pool over the tokens (ablation).
    Maxpool,
}

/// The point-patch encoder psi.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointEncoder {
    /// Per-point Linear 3->64->128->256 with LayerNorm + ReLU, max-pool, Linear to the width.
    Mlp,
    /// Point-BERT style mini-PointNet + a 12-layer transformer (SUGAR), weights from safetensors.
    Sugar,
}

/// Which policy network a config builds (`model.architecture`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Architecture {
    /// FPV-Net and its fusion variants (the `[fpvnet]` section, `fpvnet.variant`): [`crate::model::FpvNet`].
    #[default]
    #[serde(rename = "fpvnet")]
    FpvNet,
    /// The DP3 baseline (3D Diffusion Policy, the `[dp3]` section): [`crate::model::Dp3`].
    #[serde(rename = "dp3")]
    Dp3,
    /// The BC-Transformer baseline (robomimic's BC-Transformer-GMM, the `[bct]` section):
    /// [`crate::model::BcTransformer`].
    #[serde(rename = "bc_transformer")]
    BcTransformer,
}

/// The observation and action interface every architecture shares (`[model]`): which network,
/// what it sees and what it outputs. Each architecture's own sizes are in its section
/// (`[fpvnet]`, `[dp3]`, `[bct]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Which network: `"fpvnet"` (default, sized by `[fpvnet]`), `"dp3"` (the DP3 baseline, sized
    /// by `[dp3]`) or `"bc_transformer"` (the BC-Transformer baseline, sized by `[bct]`).
    pub architecture: Architecture,
    /// Points kept from the fused cloud by FPS (FPV-Net and DP3; the BC-Transformer sees no points).
    pub num_points: usize,
    /// Origin of the point coordinates every point encoder sees: `"base"` (the robot base, the
    /// paper) or `"eef"` (the hand: each point minus the end effector's position, so point
    /// tokens say where surfaces are relative to the hand). Applied to the stored clouds by the
    /// dataset and to live ones by the rollout ([`crate::data::dataset::to_point_frame`]).
    pub point_frame: PointFrame,
    /// Camera views (left, right agent view; eye in hand).
    pub cameras: usize,
    /// Square image side in pixels.
    pub image_size: usize,
    /// Width of the frozen text embedding (384 for all-MiniLM-L6-v2, 512 for CLIP).
    pub text_dim: usize,
    /// Proprioception width (eef pos 3 + quat 4 + gripper 2).
    pub proprio_dim: usize,
    /// Action width: delta position, delta axis-angle, gripper.
    pub action_dim: usize,
    /// Action chunk length H (all executed; the BC-Transformer predicts one action per call).
    pub horizon: usize,
    /// Observation horizon: 1 (FPV-Net and DP3 see the current frame; the BC-Transformer's frame
    /// history is `bct.context`). Kept so that older config files still read.
    pub obs_horizon: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            architecture: Architecture::FpvNet,
            num_points: 4096,
            point_frame: PointFrame::Base,
            cameras: 3,
            image_size: 128,
            text_dim: 384,
            proprio_dim: 9,
            action_dim: 7,
            horizon: 10,
            obs_horizon: 1,
        }
    }
}

/// Sizes of FPV-Net and its fusion variants (`[fpvnet]`, used when `model.architecture =
/// "fpvnet"`); defaults are the paper's (docs/DESIGN.md §4). Points kept by FPS, views, image size,
/// text, proprio and action widths and the horizon come from `[model]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FpvNetConfig {
    /// Fusion variant.
    pub variant: Variant,
    /// Image tokens (global only, 4x4 from stage 4, 8x8 from stage 3).
    pub image_tokens: ImageTokens,
    /// Condition vector from CLS transformer or max-pool.
    pub cond_vector: CondVector,
    /// Point-patch encoder.
    pub point_encoder: PointEncoder,
    /// Patch centres chosen by FPS.
    pub num_groups: usize,
    /// Neighbours per centre (KNN).
    pub group_size: usize,
    /// Channels per point the point-patch encoder reads: 3 (xyz) or 6 (xyz + rgb).
    pub point_channels: usize,
    /// Hidden widths of the MLP point encoder.
    pub point_mlp: Vec<usize>,
    /// Fourier frequencies of the point-patch position embedding (`point_encoder = "mlp"`): 0
    /// (the paper) feeds the centre's raw xyz to the position MLP; L > 0 feeds
    /// `[xyz, sin(2^k pi xyz), cos(2^k pi xyz)]` for k < L (periods 2 m down to 2^(1-L) m), so
    /// the MLP can resolve centimetres without learning large first-layer weights (NeRF's
    /// positional encoding). See EXPERIMENTS.md R0e.
    pub point_pos_frequencies: usize,
    /// Token width of the policy transformer.
    pub embed_dim: usize,
    /// DiT blocks.
    pub blocks: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width / embed_dim.
    pub mlp_ratio: usize,
    /// Base width of the FiLM-ResNet-18 (64 in the paper; stages are 1x, 2x, 4x, 8x).
    pub resnet_width: usize,
    /// Layers of the small transformer that makes the image (or point) CLS vector.
    pub cond_layers: usize,
    /// Transformer blocks of the SUGAR encoder (`point_encoder = "sugar"`; 12 in the paper).
    pub sugar_layers: usize,
    /// Width of the SUGAR transformer (384); a positive multiple of `sugar_heads`.
    pub sugar_width: usize,
    /// Attention heads of the SUGAR transformer (6).
    pub sugar_heads: usize,
    /// Leading SUGAR blocks kept frozen (at most `sugar_layers`); when at least 1, the group
    /// encoder and the position MLP that feed them are frozen too.
    pub sugar_frozen_layers: usize,
    /// Optional SUGAR weights: a safetensors file named as `model::sugar` documents, loaded when
    /// the model is built (a relative path is relative to the working directory).
    pub sugar_weights: Option<String>,
    /// FiLM the point tokens on the instruction (not in the paper): `tokens * (1 + gamma) + beta`
    /// with `[gamma, beta]` a zero-initialised linear map of the language embedding, so the side
    /// or burner an instruction names can act on every point token, as it acts on the image
    /// features through the FiLM-ResNet (EXPERIMENTS.md session 15: FPV-MLP loses the "right
    /// drawer" episodes). Off by default, and then absent from saved configs.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub point_lang_film: bool,
    /// Add the instruction to the AdaLN condition of every denoiser block (not in the paper):
    /// `c = sigma embedding (+ cond vector) + W lang`, `W` a zero-initialised linear map of the
    /// language embedding, so the instruction modulates every token of every block instead of
    /// reaching the policy as one context token (and through the image FiLM). Every variant can
    /// use it. EXPERIMENTS.md session 16: each Drawer variant's policy goes to one side, whatever
    /// the instruction says, in some cells. Off by default, and then absent from saved configs.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub lang_cond: bool,
    /// Classifier-free guidance on the instruction (not in the paper), training half: the
    /// probability that a training sample sees the null instruction (a zero embedding, which
    /// after the normaliser's centring is the training instructions' mean) instead of its own.
    /// 0 (the default, then absent from saved configs) trains as the paper.
    #[serde(skip_serializing_if = "is_zero")]
    pub lang_dropout: f32,
    /// Classifier-free guidance, sampling half: each denoiser output is
    /// `D(null) + w * (D(instruction) - D(null))`, so `w > 1` amplifies what the instruction
    /// changes (`fpv eval --lang-guidance` overrides it). 1 (the default, then absent from saved
    /// configs) samples as the paper, at the cost of one network call per step; any other value
    /// costs two and needs a model trained with `lang_dropout > 0`.
    #[serde(skip_serializing_if = "is_one", default = "one_f32")]
    pub lang_guidance: f32,
    /// An auxiliary goal head (not in the paper), training only: a 2-layer MLP reads the
    /// condition vector and the projected instruction and predicts where the demo's hand ends
    /// (its normalised position at the demo's last step), and `aux_goal` times its squared error
    /// is added to the EDM loss. It asks the scene's condition vector to show where each part is
    /// and the instruction to pick one, the two things the Drawer policies get wrong
    /// (EXPERIMENTS.md session 25). Policy-driven (DAgger) episodes carry no goal. Needs a
    /// variant with a condition vector (`cond_on_pc`, `cond_on_rgb`). 0 (the default, then absent
    /// from saved configs) trains as the paper; sampling never uses the head.
    #[serde(skip_serializing_if = "is_zero")]
    pub aux_goal: f32,
    /// The stored camera views the image encoder reads, as indices into the data's camera order
    /// (the kitchen's: 0 left agent view, 1 right agent view, 2 eye in hand), strictly
    /// increasing; each has its own FiLM-ResNet. Absent (the default, then absent from saved
    /// configs): all `model.cameras` views, as the paper. `[2]` keeps only the wrist camera, so
    /// the images no longer show the fixtures behind the counter (the agent views do: the eval
    /// split's held-out fixture orders are where Drawer policies fail, EXPERIMENTS.md session 27)
    /// and the encoder costs a third. Observations still carry every view.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_views: Option<Vec<usize>>,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

fn is_one(x: &f32) -> bool {
    *x == 1.0
}

fn one_f32() -> f32 {
    1.0
}

impl Default for FpvNetConfig {
    fn default() -> Self {
        FpvNetConfig {
            variant: Variant::CondOnRgb,
            image_tokens: ImageTokens::Local8x8,
            cond_vector: CondVector::Cls,
            point_encoder: PointEncoder::Mlp,
            num_groups: 256,
            group_size: 32,
            point_channels: 3,
            point_mlp: vec![64, 128, 256],
            point_pos_frequencies: 0,
            embed_dim: 128,
            blocks: 6,
            heads: 4,
            mlp_ratio: 4,
            resnet_width: 64,
            cond_layers: 2,
            sugar_layers: 12,
            sugar_width: 384,
            sugar_heads: 6,
            sugar_frozen_layers: 0,
            sugar_weights: None,
            point_lang_film: false,
            lang_cond: false,
            lang_dropout: 0.0,
            lang_guidance: 1.0,
            aux_goal: 0.0,
            image_views: None,
        }
    }
}

impl FpvNetConfig {
    /// The stored views the image encoder reads (`image_views`, or all `m.cameras`).
    pub fn views(&self, m: &ModelConfig) -> Vec<usize> {
        self.image_views.clone().unwrap_or_else(|| (0..m.cameras).collect())
    }

    /// Checks that the sizes build FPV-Net with the shared interface `m`: a message naming the
    /// field and the value otherwise.
    pub fn check(&self, m: &ModelConfig) -> Result<(), String> {
        if self.embed_dim == 0 || self.heads == 0 || self.embed_dim % self.heads != 0 {
            return Err(format!("fpvnet.embed_dim ({}) must be a positive multiple of fpvnet.heads ({})", self.embed_dim, self.heads));
        }
        if self.num_groups == 0 || self.num_groups > m.num_points {
            return Err(format!("fpvnet.num_groups ({}) must be in 1..=model.num_points ({})", self.num_groups, m.num_points));
        }
        if self.group_size == 0 || self.group_size > m.num_points {
            return Err(format!("fpvnet.group_size ({}) must be in 1..=model.num_points ({})", self.group_size, m.num_points));
        }
        if self.point_channels != 3 && self.point_channels != 6 {
            return Err(format!("fpvnet.point_channels must be 3 (xyz) or 6 (xyz+rgb), found {}", self.point_channels));
        }
        if !(0.0..1.0).contains(&self.lang_dropout) {
            return Err(format!("fpvnet.lang_dropout must be in [0, 1), found {}", self.lang_dropout));
        }
        if !(self.lang_guidance.is_finite() && self.lang_guidance >= 0.0) {
            return Err(format!("fpvnet.lang_guidance must be a finite number >= 0, found {}", self.lang_guidance));
        }
        if self.lang_guidance != 1.0 && self.lang_dropout == 0.0 {
            return Err(format!(
                "fpvnet.lang_guidance = {} needs a model that has seen the null instruction: train with fpvnet.lang_dropout > 0 (found 0), or sample with lang_guidance = 1",
                self.lang_guidance
            ));
        }
        if !(self.aux_goal.is_finite() && self.aux_goal >= 0.0) {
            return Err(format!("fpvnet.aux_goal must be a finite number >= 0, found {}", self.aux_goal));
        }
        if self.aux_goal > 0.0 && !matches!(self.variant, Variant::CondOnPc | Variant::CondOnRgb) {
            return Err(format!("fpvnet.aux_goal reads the condition vector: it needs variant \"cond_on_pc\" or \"cond_on_rgb\", found {:?}", self.variant));
        }
        if let Some(v) = &self.image_views {
            if v.is_empty() || v.windows(2).any(|w| w[0] >= w[1]) || v.iter().any(|&i| i >= m.cameras) {
                return Err(format!(
                    "fpvnet.image_views must be strictly increasing view indices below model.cameras ({}), at least one; found {v:?}",
                    m.cameras
                ));
            }
        }
        if self.point_lang_film && self.variant == Variant::RgbOnly {
            return Err("fpvnet.point_lang_film needs point tokens: found variant = \"rgb_only\"".into());
        }
        if self.point_pos_frequencies > 16 {
            return Err(format!("fpvnet.point_pos_frequencies must be at most 16 (periods down to 2^-15 m), found {}", self.point_pos_frequencies));
        }
        if self.point_pos_frequencies > 0 && self.point_encoder != PointEncoder::Mlp {
            return Err(format!(
                "fpvnet.point_pos_frequencies applies to point_encoder = \"mlp\" only; found {} with point_encoder = {:?}",
                self.point_pos_frequencies, self.point_encoder
            ));
        }
        if self.point_encoder == PointEncoder::Sugar {
            if self.sugar_width == 0 || self.sugar_heads == 0 || self.sugar_width % self.sugar_heads != 0 {
                return Err(format!("fpvnet.sugar_width ({}) must be a positive multiple of fpvnet.sugar_heads ({})", self.sugar_width, self.sugar_heads));
            }
            if self.sugar_frozen_layers > self.sugar_layers {
                return Err(format!("fpvnet.sugar_frozen_layers ({}) must be at most fpvnet.sugar_layers ({})", self.sugar_frozen_layers, self.sugar_layers));
            }
        }
        Ok(())
    }
}

/// EDM diffusion and DDIM sampling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiffusionConfig {
    /// sigma_data.
    pub sigma_data: f32,
    /// Smallest noise level.
    pub sigma_min: f32,
    /// Largest noise level (sampling starts from N(0, sigma_max^2)).
    pub sigma_max: f32,
    /// Location of the log-logistic training sigma distribution (ln 0.5).
    pub sigma_loc: f32,
    /// Scale of the log-logistic training sigma distribution.
    pub sigma_scale: f32,
    /// DDIM steps per action chunk.
    pub sampling_steps: usize,
}

impl Default for DiffusionConfig {
    fn default() -> Self {
        DiffusionConfig {
            sigma_data: 0.5,
            sigma_min: 0.001,
            sigma_max: 80.0,
            sigma_loc: 0.5f32.ln(),
            sigma_scale: 0.5,
            sampling_steps: 4,
        }
    }
}

/// Optimisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// AdamW learning rate.
    pub lr: f32,
    /// AdamW decoupled weight decay.
    pub weight_decay: f32,
    /// Samples per step.
    pub batch_size: usize,
    /// Passes over the data.
    pub epochs: usize,
    /// EMA decay of the weights used for evaluation.
    pub ema_decay: f32,
    /// Global-norm gradient clipping (none in the paper).
    pub grad_clip: Option<f32>,
    /// Linear warm-up steps before a cosine decay to 0.1 `lr`; 0 (the default) turns both off: a
    /// constant rate.
    pub warmup_steps: usize,
    /// Seed of initialisation, batching and noise.
    pub seed: u64,
    /// Training-time image and point-cloud augmentation (`[train.augment]`; off by default).
    pub augment: crate::data::dataset::Augment,
    /// The first `start_steps` steps of every demo appear `start_repeat` times in an epoch
    /// (0 / 1, the defaults: every step once). Before the hand has moved, the instruction alone
    /// says which fixture to go for (which drawer, which burner); later the hand's position says
    /// it too. Those start states are a few percent of the samples, so a run may never learn to
    /// read the instruction (EXPERIMENTS.md, session 20).
    pub start_steps: usize,
    /// How many times each of the first `start_steps` steps is sampled per epoch (at least 1).
    pub start_repeat: usize,
    /// Clip every normalised action target to `[-action_clip, action_clip]` (in standard
    /// deviations of the normaliser; 0, the default and then absent from saved configs: no
    /// clipping). DAgger labels can hold rotation corrections 15-25 std out, where the demos
    /// hold the hand's orientation, and those few per cent of the labels dominate a squared-error
    /// loss (EXPERIMENTS.md session 25).
    #[serde(skip_serializing_if = "is_zero")]
    pub action_clip: f32,
    /// DAgger episodes only (`fpv collect --policy`): keep one sample of each stretch of stalled
    /// steps (the hand stands still while the label commands motion, [`crate::data::Episode::stalls`])
    /// and drop the rest. A round's OpenDrawer files hold 22-27% such samples, the same state and
    /// label repeated while the policy hovers (EXPERIMENTS.md session 26). Default off, and then
    /// absent from saved configs.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub drop_stalls: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            lr: 1e-4,
            weight_decay: 0.05,
            batch_size: 256,
            epochs: 100,
            ema_decay: 0.995,
            grad_clip: None,
            warmup_steps: 0,
            seed: 0,
            augment: Default::default(),
            start_steps: 0,
            start_repeat: 1,
            action_clip: 0.0,
            drop_stalls: false,
        }
    }
}

/// Sizes of the DP3 baseline (`[dp3]`, used when `model.architecture = "dp3"`); defaults are the
/// DP3 paper's (Ze et al. 2024, its `dp3.yaml`). Points kept by FPS, horizon, action, proprio and
/// text widths come from `[model]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Dp3Config {
    /// Hidden widths of the PointNet's per-point Linear -> LayerNorm -> ReLU stages (xyz in).
    pub point_mlp: Vec<usize>,
    /// Channel widths of the UNet's down levels (the up path mirrors them).
    pub down_dims: Vec<usize>,
    /// Kernel size of the UNet's convolutions (odd, so "same" padding keeps the length).
    pub kernel: usize,
    /// GroupNorm groups in every conv block (must divide every down_dim).
    pub groups: usize,
    /// Width of the point-cloud feature (the PointNet's final Linear).
    pub encoder_dim: usize,
    /// Width of the proprioception projection in the condition.
    pub state_dim: usize,
    /// Width of the language-embedding projection in the condition.
    pub lang_dim: usize,
    /// Width of the diffusion-step embedding (Diffusion Policy's `diffusion_step_embed_dim`).
    pub step_embed_dim: usize,
}

impl Default for Dp3Config {
    fn default() -> Self {
        Dp3Config {
            point_mlp: vec![64, 128, 256],
            down_dims: vec![512, 1024, 2048],
            kernel: 5,
            groups: 8,
            encoder_dim: 64,
            state_dim: 64,
            lang_dim: 64,
            step_embed_dim: 128,
        }
    }
}

impl Dp3Config {
    /// Checks that the sizes build a UNet: a message naming the field and the value otherwise.
    pub fn check(&self) -> Result<(), String> {
        if self.down_dims.is_empty() {
            return Err("dp3.down_dims must name at least one level, found []".into());
        }
        if self.groups == 0 {
            return Err("dp3.groups must be positive, found 0".into());
        }
        if let Some(d) = self.down_dims.iter().find(|&&d| d == 0 || d % self.groups != 0) {
            return Err(format!("every dp3.down_dims entry must be a positive multiple of dp3.groups ({}), found {d} in {:?}", self.groups, self.down_dims));
        }
        if self.kernel % 2 == 0 {
            return Err(format!("dp3.kernel must be odd (same-length padding k/2), found {}", self.kernel));
        }
        for (name, v) in [("encoder_dim", self.encoder_dim), ("state_dim", self.state_dim), ("lang_dim", self.lang_dim), ("step_embed_dim", self.step_embed_dim)] {
            if v == 0 {
                return Err(format!("dp3.{name} must be positive, found 0"));
            }
        }
        Ok(())
    }
}

/// Sizes of the BC-Transformer baseline (`[bct]`, used when `model.architecture =
/// "bc_transformer"`); defaults are robomimic's BC-Transformer-GMM (docs/DESIGN.md §4, Baselines).
/// Views, image size, proprio, text and action widths come from `[model]`; `model.horizon` is
/// not used (the BC-Transformer predicts one action per call).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BctConfig {
    /// Base width of each view's FiLM-ResNet-18 (64; stages are 1x, 2x, 4x, 8x).
    pub resnet_width: usize,
    /// Frames of history the causal transformer sees (robomimic's `context_length`).
    pub context: usize,
    /// Transformer blocks.
    pub layers: usize,
    /// Transformer width (a positive multiple of `heads`).
    pub width: usize,
    /// Attention heads.
    pub heads: usize,
    /// Gaussian-mixture components of the action head.
    pub modes: usize,
    /// Spatial-softmax keypoints per view.
    pub keypoints: usize,
    /// Width of each view's feature after the spatial softmax.
    pub feature_dim: usize,
    /// Floor added to every mixture component's standard deviation (after the softplus).
    pub min_std: f32,
}

impl Default for BctConfig {
    fn default() -> Self {
        BctConfig { resnet_width: 64, context: 10, layers: 6, width: 512, heads: 8, modes: 5, keypoints: 32, feature_dim: 64, min_std: 1e-4 }
    }
}

impl BctConfig {
    /// Checks that the sizes build the network: a message naming the field and the value otherwise.
    pub fn check(&self) -> Result<(), String> {
        for (name, v) in [
            ("context", self.context),
            ("layers", self.layers),
            ("modes", self.modes),
            ("keypoints", self.keypoints),
            ("feature_dim", self.feature_dim),
        ] {
            if v == 0 {
                return Err(format!("bct.{name} must be positive, found 0"));
            }
        }
        if self.width == 0 || self.heads == 0 || self.width % self.heads != 0 {
            return Err(format!("bct.width ({}) must be a positive multiple of bct.heads ({})", self.width, self.heads));
        }
        if !(self.min_std > 0.0 && self.min_std.is_finite()) {
            return Err(format!("bct.min_std must be a positive finite number, found {}", self.min_std));
        }
        Ok(())
    }
}

/// A whole run's configuration (`configs/*.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// A name for tables and plots.
    pub name: String,
    /// The interface every architecture shares, and which architecture this is.
    pub model: ModelConfig,
    /// Sizes of FPV-Net (read when `model.architecture = "fpvnet"`).
    pub fpvnet: FpvNetConfig,
    /// Diffusion.
    pub diffusion: DiffusionConfig,
    /// Optimisation.
    pub train: TrainConfig,
    /// Sizes of the DP3 baseline (read when `model.architecture = "dp3"`).
    pub dp3: Dp3Config,
    /// Sizes of the BC-Transformer baseline (read when `model.architecture = "bc_transformer"`).
    pub bct: BctConfig,
    /// How demo files are read: the `mask/` filter key and the key map (`[data]`, `[data.keys]`).
    pub data: crate::data::DataConfig,
}

/// A config that cannot be read or does not describe a buildable model.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("config {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML does not parse or names unknown fields.
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message (with the line).
        message: String,
    },
    /// Values that do not fit together.
    #[error("config {path}: {message}")]
    Invalid {
        /// The file (or "<inline>").
        path: String,
        /// What was expected and what was found.
        message: String,
    },
}

/// The keys of the flat `[model]` table that config files (and every run's `config.toml`)
/// had before `[fpvnet]` existed, and that are FPV-Net's own now (all of `FpvNetConfig`).
const LEGACY_FPVNET_KEYS: [&str; 20] = [
    "variant",
    "image_tokens",
    "cond_vector",
    "point_encoder",
    "num_groups",
    "group_size",
    "point_channels",
    "point_mlp",
    "point_pos_frequencies",
    "embed_dim",
    "blocks",
    "heads",
    "mlp_ratio",
    "resnet_width",
    "cond_layers",
    "sugar_layers",
    "sugar_width",
    "sugar_heads",
    "sugar_frozen_layers",
    "sugar_weights",
];

/// Rewrites the old flat layout (every size in `[model]`) into the current one, in place:
/// for `architecture = "fpvnet"` (or none) every key of `LEGACY_FPVNET_KEYS` moves to
/// `[fpvnet]`; for `"dp3"` `point_mlp` moves to `[dp3]` (DP3's PointNet read `model.point_mlp`);
/// for `"bc_transformer"` `resnet_width` moves to `[bct]` (its ResNets read
/// `model.resnet_width`). A key in both `[model]` and the section it moves to is an error.
/// Returns whether anything changed; `path` is only used in messages.
pub fn upgrade_legacy_layout(table: &mut toml::Table, path: &str) -> Result<bool, ConfigError> {
    let parse = |message: String| ConfigError::Parse { path: path.into(), message };
    let Some(toml::Value::Table(model)) = table.get_mut("model") else { return Ok(false) };
    let architecture = match model.get("architecture") {
        None => Architecture::default(),
        Some(v) => v.clone().try_into::<Architecture>().map_err(|_| {
            parse(format!("model.architecture: expected \"fpvnet\", \"dp3\" or \"bc_transformer\", found {v}"))
        })?,
    };
    let legacy: Vec<(&str, toml::Value)> = LEGACY_FPVNET_KEYS.iter().filter_map(|&k| model.remove(k).map(|v| (k, v))).collect();
    if legacy.is_empty() {
        return Ok(false);
    }
    for (key, value) in legacy {
        let dest = match (architecture, key) {
            (Architecture::FpvNet, _) => Some("fpvnet"),
            (Architecture::Dp3, "point_mlp") => Some("dp3"),
            (Architecture::BcTransformer, "resnet_width") => Some("bct"),
            // DP3 and the BC-Transformer never read the other FPV-Net fields, and old saved
            // configs of theirs hold all of them (at FPV-Net's defaults or whatever the file
            // set): they are dropped, so that the config is the one the model was built from
            // (`to_toml` writes no `[fpvnet]` for these architectures either).
            _ => None,
        };
        let home = dest.unwrap_or("fpvnet");
        match table.get(home) {
            Some(toml::Value::Table(t)) if t.contains_key(key) => {
                return Err(parse(format!(
                    "{key} is given both in [model] (the layout before [fpvnet] existed) and in [{home}]; expected it once, as {home}.{key}"
                )))
            }
            Some(toml::Value::Table(_)) | None => {}
            Some(other) => return Err(parse(format!("{home}: expected a table ([{home}]), found {other}"))),
        }
        if let Some(d) = dest {
            let section = table.entry(d).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let toml::Value::Table(t) = section {
                t.insert(key.to_string(), value);
            }
        }
    }
    Ok(true)
}

impl Config {
    /// Parses TOML text; `path` is only used in messages. Files in the old flat layout (every
    /// size in `[model]`, as every run before `[fpvnet]` existed saved it) read as the same
    /// config: see [`upgrade_legacy_layout`].
    pub fn from_toml(text: &str, path: &str) -> Result<Config, ConfigError> {
        // Every field has a default, so an empty (e.g. zero-byte) file would silently be the
        // paper-size model: refuse it.
        if text.trim().is_empty() {
            return Err(ConfigError::Parse { path: path.into(), message: "the file is empty; expected a TOML config with at least `name` (see configs/)".into() });
        }
        let parse = |e: toml::de::Error| ConfigError::Parse { path: path.into(), message: e.to_string() };
        let mut table: toml::Table = toml::from_str(text).map_err(parse)?;
        // A file already in the current layout is deserialised from its text, so that messages
        // keep their line numbers.
        let cfg: Config = if upgrade_legacy_layout(&mut table, path)? { table.try_into().map_err(parse)? } else { toml::from_str(text).map_err(parse)? };
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: p.clone(), source })?;
        Config::from_toml(&text, &p)
    }

    /// The TOML text of this config (stored next to checkpoints), in the current layout: one
    /// config per architecture, so only the architecture's own section (`[fpvnet]`, `[dp3]` or
    /// `[bct]`) is written, and the SUGAR fields only with `point_encoder = "sugar"` (what is left
    /// out reads back as its default).
    pub fn to_toml(&self) -> String {
        let mut v = toml::Table::try_from(self).expect("a Config always serialises");
        let arch = self.model.architecture;
        for (section, owner) in [("fpvnet", Architecture::FpvNet), ("dp3", Architecture::Dp3), ("bct", Architecture::BcTransformer)] {
            if arch != owner {
                v.remove(section);
            }
        }
        if self.fpvnet.point_encoder != PointEncoder::Sugar {
            if let Some(toml::Value::Table(f)) = v.get_mut("fpvnet") {
                f.retain(|k, _| !k.starts_with("sugar_"));
            }
        }
        toml::to_string(&v).expect("a Config always serialises")
    }

    /// Checks that the sizes fit together: the shared `[model]` interface, the section of the
    /// config's architecture, diffusion and optimisation (the other architectures' sections are
    /// not read, so not checked).
    pub fn validate(&self, path: &str) -> Result<(), ConfigError> {
        let m = &self.model;
        let bad = |message: String| Err(ConfigError::Invalid { path: path.into(), message });
        if m.num_points == 0 {
            return bad("model.num_points must be positive, found 0".into());
        }
        if m.architecture == Architecture::FpvNet {
            self.fpvnet.check(m).or_else(bad)?;
        }
        // ResNet-18 halves the resolution 5 times (stem conv, max-pool, stages 2-4).
        if m.image_size % 32 != 0 || m.image_size == 0 {
            return bad(format!("model.image_size must be a multiple of 32 (ResNet-18 downsamples by 32), found {}", m.image_size));
        }
        if m.obs_horizon != 1 {
            return bad(format!("model.obs_horizon must be 1 (the policies see the current frame; the BC-Transformer's history is bct.context), found {}", m.obs_horizon));
        }
        if m.horizon == 0 || m.action_dim == 0 {
            return bad(format!("model.horizon ({}) and model.action_dim ({}) must be positive", m.horizon, m.action_dim));
        }
        let d = &self.diffusion;
        if !(d.sigma_min > 0.0 && d.sigma_min < d.sigma_max) || d.sampling_steps == 0 {
            return bad(format!(
                "diffusion needs 0 < sigma_min ({}) < sigma_max ({}) and sampling_steps > 0 (found {})",
                d.sigma_min, d.sigma_max, d.sampling_steps
            ));
        }
        if self.train.batch_size == 0 || !(self.train.lr > 0.0) {
            return bad(format!("train.batch_size ({}) and train.lr ({}) must be positive", self.train.batch_size, self.train.lr));
        }
        if !(self.train.action_clip.is_finite() && self.train.action_clip >= 0.0) {
            return bad(format!("train.action_clip must be a finite number >= 0 (0: no clipping), found {}", self.train.action_clip));
        }
        if self.train.start_repeat == 0 {
            return bad("train.start_repeat must be at least 1 (1: the first train.start_steps steps are sampled once, like every other step), found 0".into());
        }
        if m.architecture == Architecture::Dp3 {
            self.dp3.check().or_else(bad)?;
        }
        if m.architecture == Architecture::BcTransformer {
            self.bct.check().or_else(bad)?;
            if m.cameras == 0 {
                return bad("model.cameras must be at least 1 for bc_transformer (it sees only images and proprioception), found 0".into());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped(name: &str) -> Config {
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(format!("{name}.toml"))).unwrap()
    }

    #[test]
    fn defaults_are_the_papers() {
        let c = Config::default();
        assert_eq!((c.model.num_points, c.fpvnet.num_groups, c.fpvnet.group_size), (4096, 256, 32));
        assert_eq!((c.fpvnet.embed_dim, c.model.horizon, c.model.action_dim), (128, 10, 7));
        assert_eq!((c.train.lr, c.train.weight_decay, c.train.batch_size, c.train.ema_decay), (1e-4, 0.05, 256, 0.995));
        assert_eq!(c.diffusion.sampling_steps, 4);
        // The baselines' own copies of the widths they read from [model] before [fpvnet] existed
        // default to the same values, so their models are unchanged.
        assert_eq!((c.dp3.point_mlp.as_slice(), c.bct.resnet_width), (c.fpvnet.point_mlp.as_slice(), c.fpvnet.resnet_width));
        c.validate("<default>").unwrap();
    }

    #[test]
    fn partial_toml_overrides_and_round_trips() {
        let c = Config::from_toml("name = \"t\"\n[fpvnet]\nembed_dim = 64\nvariant = \"pc_only\"\n", "<t>").unwrap();
        assert_eq!((c.fpvnet.embed_dim, c.fpvnet.variant, c.fpvnet.blocks), (64, Variant::PcOnly, 6));
        assert_eq!(Config::from_toml(&c.to_toml(), "<rt>").unwrap(), c);
        // One config per architecture: the other architectures' sections are not written.
        let text = c.to_toml();
        assert!(text.contains("[fpvnet]") && !text.contains("[dp3]") && !text.contains("[bct]") && !text.contains("sugar_"), "{text}");
        let d = Config::from_toml("name = \"d\"\n[model]\narchitecture = \"dp3\"\n[dp3]\nkernel = 3\n", "<d>").unwrap();
        let text = d.to_toml();
        assert!(text.contains("[dp3]") && !text.contains("[bct]") && !text.contains("[fpvnet]"), "{text}");
        assert_eq!(Config::from_toml(&text, "<rt>").unwrap(), d);
        let b = Config::from_toml("name = \"b\"\n[model]\narchitecture = \"bc_transformer\"\n[bct]\nresnet_width = 8\n", "<b>").unwrap();
        let text = b.to_toml();
        assert!(text.contains("[bct]") && !text.contains("[dp3]") && !text.contains("[fpvnet]"), "{text}");
        assert_eq!(Config::from_toml(&text, "<rt>").unwrap(), b);
        let s = Config::from_toml("name = \"s\"\n[fpvnet]\npoint_encoder = \"sugar\"\nsugar_layers = 2\n", "<s>").unwrap();
        assert!(s.to_toml().contains("sugar_layers = 2"), "{}", s.to_toml());
        assert_eq!(Config::from_toml(&s.to_toml(), "<rt>").unwrap(), s);
        // Options that default off stay out of saved configs (fingerprints of old runs unchanged).
        assert!(!text.contains("drop_stalls") && !text.contains("action_clip"), "{text}");
        let ds = Config::from_toml("name = \"ds\"\n[train]\ndrop_stalls = true\naction_clip = 4.0\n", "<ds>").unwrap();
        assert!(ds.train.drop_stalls && ds.to_toml().contains("drop_stalls = true") && ds.to_toml().contains("action_clip = 4"), "{}", ds.to_toml());
        assert_eq!(Config::from_toml(&ds.to_toml(), "<rt>").unwrap(), ds);
        let e = Config::from_toml("[model]\nobs_horizon = 2\n", "h.toml").unwrap_err().to_string();
        assert!(e.contains("obs_horizon must be 1") && e.contains("found 2"), "{e}");
    }

    #[test]
    fn bad_configs_name_the_problem() {
        let e = Config::from_toml("[fpvnet]\nembed_dim = 65\n", "x.toml").unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("embed_dim (65)") && e.contains("heads (4)"), "{e}");
        let e = Config::from_toml("[fpvnet]\nembed_dims = 64\n", "y.toml").unwrap_err().to_string();
        assert!(e.contains("y.toml") && e.contains("embed_dims"), "{e}");
        let e = Config::from_toml("[fpvnet]\nnum_groups = 5000\n", "z.toml").unwrap_err().to_string();
        assert!(e.contains("num_groups (5000)"), "{e}");
        // A shared key in the FPV-Net section (and the other way round) is an unknown field.
        let e = Config::from_toml("[fpvnet]\nimage_size = 64\n", "w.toml").unwrap_err().to_string();
        assert!(e.contains("w.toml") && e.contains("image_size"), "{e}");
        let e = Config::from_toml("[model]\narchitecture = \"dp4\"\nembed_dim = 64\n", "a.toml").unwrap_err().to_string();
        assert!(e.contains("a.toml") && e.contains("model.architecture") && e.contains("dp4"), "{e}");
        // Only the architecture's own section is checked: FPV-Net's sizes do not bind DP3.
        Config::from_toml("[model]\narchitecture = \"dp3\"\nnum_points = 64\n", "d.toml").unwrap();
        let e = Config::from_toml("[model]\nnum_points = 64\n", "f.toml").unwrap_err().to_string();
        assert!(e.contains("fpvnet.num_groups (256)") && e.contains("model.num_points (64)"), "{e}");
        let e = Config::from_toml("[train]\nstart_steps = 10\nstart_repeat = 0\n", "s.toml").unwrap_err().to_string();
        assert!(e.contains("s.toml") && e.contains("train.start_repeat") && e.contains("found 0"), "{e}");
    }

    #[test]
    fn every_shipped_config_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().and_then(|x| x.to_str()) == Some("toml") {
                Config::load(&p).unwrap_or_else(|e| panic!("{e}"));
                // The shipped files are in the current layout (no FPV-Net key left in [model]).
                let t: toml::Table = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
                let model = t.get("model").and_then(|m| m.as_table()).cloned().unwrap_or_default();
                let old: Vec<&String> = model.keys().filter(|k| LEGACY_FPVNET_KEYS.contains(&k.as_str())).collect();
                assert!(old.is_empty(), "{}: {old:?} belong in their architecture's section", p.display());
                n += 1;
            }
        }
        assert!(n >= 6, "expected at least 6 configs in {}, found {n}", dir.display());
    }

    #[test]
    fn the_old_flat_layout_reads_as_the_new_one() {
        let same = |old: &str, new: &str| {
            let (a, b) = (Config::from_toml(old, "<old>").unwrap(), Config::from_toml(new, "<new>").unwrap());
            assert_eq!(a, b, "old:\n{old}\nnew:\n{new}");
            a
        };
        let c = same(
            "name = \"f\"\n[model]\nvariant = \"concat\"\nnum_points = 512\nnum_groups = 32\ngroup_size = 8\npoint_mlp = [16, 32]\npoint_channels = 6\nembed_dim = 32\n\
             blocks = 2\nheads = 2\nmlp_ratio = 2\nimage_size = 64\nresnet_width = 8\ncond_layers = 1\nimage_tokens = \"local4x4\"\ncond_vector = \"maxpool\"\n\
             point_frame = \"eef\"\ncameras = 2\ntext_dim = 512\n[train]\nseed = 3\n",
            "name = \"f\"\n[model]\nnum_points = 512\nimage_size = 64\npoint_frame = \"eef\"\ncameras = 2\ntext_dim = 512\n[fpvnet]\nvariant = \"concat\"\nnum_groups = 32\n\
             group_size = 8\npoint_mlp = [16, 32]\npoint_channels = 6\nembed_dim = 32\nblocks = 2\nheads = 2\nmlp_ratio = 2\nresnet_width = 8\ncond_layers = 1\n\
             image_tokens = \"local4x4\"\ncond_vector = \"maxpool\"\n[train]\nseed = 3\n",
        );
        assert_eq!((c.fpvnet.variant, c.fpvnet.embed_dim, c.model.num_points, c.model.point_frame), (Variant::Concat, 32, 512, PointFrame::Eef));
        // The SUGAR fields and the Fourier position frequencies move too.
        same(
            "[model]\npoint_encoder = \"sugar\"\nsugar_layers = 2\nsugar_width = 32\nsugar_heads = 2\nsugar_frozen_layers = 1\nsugar_weights = \"w.safetensors\"\n",
            "[fpvnet]\npoint_encoder = \"sugar\"\nsugar_layers = 2\nsugar_width = 32\nsugar_heads = 2\nsugar_frozen_layers = 1\nsugar_weights = \"w.safetensors\"\n",
        );
        same("[model]\npoint_pos_frequencies = 6\n", "[fpvnet]\npoint_pos_frequencies = 6\n");
        // DP3 read model.point_mlp: it moves to [dp3]; the FPV-Net keys it never read are dropped.
        let d = same(
            "[model]\narchitecture = \"dp3\"\nnum_points = 256\npoint_mlp = [32, 64, 128]\nembed_dim = 64\nvariant = \"pc_only\"\nresnet_width = 8\n[dp3]\nkernel = 3\n",
            "[model]\narchitecture = \"dp3\"\nnum_points = 256\n[dp3]\nkernel = 3\npoint_mlp = [32, 64, 128]\n",
        );
        assert_eq!((d.dp3.point_mlp.as_slice(), &d.fpvnet), ([32, 64, 128].as_slice(), &FpvNetConfig::default()));
        // The BC-Transformer read model.resnet_width: it moves to [bct]; the rest is dropped.
        let b = same(
            "[model]\narchitecture = \"bc_transformer\"\nresnet_width = 8\npoint_mlp = [16]\nnum_groups = 5000\n",
            "[model]\narchitecture = \"bc_transformer\"\n[bct]\nresnet_width = 8\n",
        );
        assert_eq!((b.bct.resnet_width, &b.fpvnet), (8, &FpvNetConfig::default()));
        // What an old file left out keeps today's defaults (the values the models were built with).
        let d = Config::from_toml("[model]\narchitecture = \"dp3\"\nembed_dim = 64\n", "<d>").unwrap();
        assert_eq!(d.dp3.point_mlp, vec![64, 128, 256]);
        let b = Config::from_toml("[model]\narchitecture = \"bc_transformer\"\nembed_dim = 64\n", "<b>").unwrap();
        assert_eq!(b.bct.resnet_width, 64);
    }

    #[test]
    fn a_key_in_both_layouts_is_refused_naming_both_places() {
        for (text, key, section) in [
            ("[model]\nembed_dim = 32\n[fpvnet]\nembed_dim = 64\n", "embed_dim", "[fpvnet]"),
            ("[model]\narchitecture = \"dp3\"\npoint_mlp = [16]\n[dp3]\npoint_mlp = [32]\n", "point_mlp", "[dp3]"),
            ("[model]\narchitecture = \"bc_transformer\"\nresnet_width = 8\n[bct]\nresnet_width = 16\n", "resnet_width", "[bct]"),
            // A key that does not apply to the architecture is still refused when given twice.
            ("[model]\narchitecture = \"dp3\"\nblocks = 2\n[fpvnet]\nblocks = 3\n", "blocks", "[fpvnet]"),
        ] {
            let e = Config::from_toml(text, "two.toml").unwrap_err().to_string();
            assert!(e.contains("two.toml") && e.contains(key) && e.contains("[model]") && e.contains(section), "{text}: {e}");
        }
        // Keys of the new layout alone, or of the old one alone, are fine.
        Config::from_toml("[model]\nembed_dim = 32\n[fpvnet]\nblocks = 2\n", "mixed.toml").unwrap();
    }

    #[test]
    fn old_run_configs_load_as_the_config_they_were_trained_with() {
        // runs/r0x/run/config.toml: FPV-Net, with point_frame (saved by `fpv train` before [fpvnet]).
        let c = Config::from_toml(OLD_RUN_FPVNET, "r0x/config.toml").unwrap();
        let mut want = shipped("tiny");
        want.name = "r0x-eef".into();
        want.train.epochs = 120;
        want.fpvnet.point_pos_frequencies = 6;
        want.model.point_frame = PointFrame::Eef;
        assert_eq!(c, want);
        let text = c.to_toml();
        assert!(text.contains("[fpvnet]") && text.contains("point_pos_frequencies = 6"), "{text}");
        assert_eq!(Config::from_toml(&text, "<rt>").unwrap(), c);
        // Saved by `fpv train` for configs/dp3_tiny.toml and configs/bct_tiny.toml before [fpvnet]
        // existed (every FPV-Net key in [model], point_mlp and resnet_width among them): they read
        // as today's files.
        assert_eq!(Config::from_toml(OLD_RUN_DP3, "dp3/config.toml").unwrap(), shipped("dp3_tiny"));
        assert_eq!(Config::from_toml(OLD_RUN_BCT, "bct/config.toml").unwrap(), shipped("bct_tiny"));
        assert_eq!(Config::from_toml(OLD_RUN_SUGAR, "sugar/config.toml").unwrap(), shipped("fpv_sugar"));
    }

    /// `runs/r0x/run/config.toml`, verbatim.
    const OLD_RUN_FPVNET: &str = r#"name = "r0x-eef"

[data]
filter_key = "train"

[data.keys]
actions = ["actions"]
eef_pos = "robot0_eef_pos"
eef_quat = "robot0_eef_quat"
eef_quat_order = "wxyz"
gripper_qpos = "robot0_gripper_qpos"
images = ["left_agentview_image", "right_agentview_image", "eye_in_hand_image"]
joint_pos = "robot0_joint_pos"
point_cloud = "point_cloud"

[diffusion]
sampling_steps = 4
sigma_data = 0.5
sigma_loc = -0.6931471824645996
sigma_max = 80.0
sigma_min = 0.0010000000474974513
sigma_scale = 0.5

[model]
action_dim = 7
architecture = "fpvnet"
blocks = 4
cameras = 3
cond_layers = 1
cond_vector = "cls"
embed_dim = 64
group_size = 16
heads = 4
horizon = 10
image_size = 64
image_tokens = "local8x8"
mlp_ratio = 4
num_groups = 64
num_points = 1024
obs_horizon = 1
point_channels = 3
point_encoder = "mlp"
point_frame = "eef"
point_mlp = [32, 64, 128]
point_pos_frequencies = 6
proprio_dim = 9
resnet_width = 16
text_dim = 384
variant = "cond_on_rgb"

[train]
batch_size = 32
ema_decay = 0.9950000047683716
epochs = 120
lr = 0.0010000000474974513
seed = 0
warmup_steps = 50
weight_decay = 0.05000000074505806

[train.augment]
color_jitter = 0.0
image_shift = 0
point_jitter = 0.0
seed = 0
"#;

    /// `Config::to_toml` of `configs/dp3_tiny.toml` before `[fpvnet]` existed (commit 935b303).
    const OLD_RUN_DP3: &str = r#"name = "dp3_tiny"

[data]
filter_key = "train"

[data.keys]
actions = ["actions"]
eef_pos = "robot0_eef_pos"
eef_quat = "robot0_eef_quat"
eef_quat_order = "wxyz"
gripper_qpos = "robot0_gripper_qpos"
images = ["left_agentview_image", "right_agentview_image", "eye_in_hand_image"]
joint_pos = "robot0_joint_pos"
point_cloud = "point_cloud"

[diffusion]
sampling_steps = 4
sigma_data = 0.5
sigma_loc = -0.6931471824645996
sigma_max = 80.0
sigma_min = 0.0010000000474974513
sigma_scale = 0.5

[dp3]
down_dims = [64, 128]
encoder_dim = 64
groups = 8
kernel = 5
lang_dim = 32
state_dim = 32
step_embed_dim = 64

[model]
action_dim = 7
architecture = "dp3"
blocks = 6
cameras = 3
cond_layers = 2
cond_vector = "cls"
embed_dim = 128
group_size = 32
heads = 4
horizon = 10
image_size = 32
image_tokens = "local8x8"
mlp_ratio = 4
num_groups = 256
num_points = 256
obs_horizon = 1
point_channels = 3
point_encoder = "mlp"
point_frame = "base"
point_mlp = [32, 64, 128]
point_pos_frequencies = 0
proprio_dim = 9
resnet_width = 64
text_dim = 384
variant = "cond_on_rgb"

[train]
batch_size = 32
ema_decay = 0.9950000047683716
epochs = 20
lr = 0.0003000000142492354
seed = 0
warmup_steps = 0
weight_decay = 0.05000000074505806

[train.augment]
color_jitter = 0.0
image_shift = 0
point_jitter = 0.0
seed = 0
"#;

    /// `Config::to_toml` of `configs/bct_tiny.toml` before `[fpvnet]` existed (commit 935b303).
    const OLD_RUN_BCT: &str = r#"name = "bct_tiny"

[bct]
context = 3
feature_dim = 32
heads = 4
keypoints = 16
layers = 2
min_std = 0.00009999999747378752
modes = 5
width = 64

[data]
filter_key = "train"

[data.keys]
actions = ["actions"]
eef_pos = "robot0_eef_pos"
eef_quat = "robot0_eef_quat"
eef_quat_order = "wxyz"
gripper_qpos = "robot0_gripper_qpos"
images = ["left_agentview_image", "right_agentview_image", "eye_in_hand_image"]
joint_pos = "robot0_joint_pos"
point_cloud = "point_cloud"

[diffusion]
sampling_steps = 4
sigma_data = 0.5
sigma_loc = -0.6931471824645996
sigma_max = 80.0
sigma_min = 0.0010000000474974513
sigma_scale = 0.5

[model]
action_dim = 7
architecture = "bc_transformer"
blocks = 6
cameras = 3
cond_layers = 2
cond_vector = "cls"
embed_dim = 128
group_size = 32
heads = 4
horizon = 10
image_size = 64
image_tokens = "local8x8"
mlp_ratio = 4
num_groups = 256
num_points = 4096
obs_horizon = 1
point_channels = 3
point_encoder = "mlp"
point_frame = "base"
point_mlp = [64, 128, 256]
point_pos_frequencies = 0
proprio_dim = 9
resnet_width = 8
text_dim = 384
variant = "cond_on_rgb"

[train]
batch_size = 32
ema_decay = 0.9950000047683716
epochs = 20
lr = 0.0003000000142492354
seed = 0
warmup_steps = 0
weight_decay = 0.05000000074505806

[train.augment]
color_jitter = 0.0
image_shift = 0
point_jitter = 0.0
seed = 0
"#;

    /// `Config::to_toml` of `configs/fpv_sugar.toml` before `[fpvnet]` existed (commit 935b303).
    const OLD_RUN_SUGAR: &str = r#"name = "fpv_sugar"

[data]
filter_key = "train"

[data.keys]
actions = ["actions"]
eef_pos = "robot0_eef_pos"
eef_quat = "robot0_eef_quat"
eef_quat_order = "wxyz"
gripper_qpos = "robot0_gripper_qpos"
images = ["left_agentview_image", "right_agentview_image", "eye_in_hand_image"]
joint_pos = "robot0_joint_pos"
point_cloud = "point_cloud"

[diffusion]
sampling_steps = 4
sigma_data = 0.5
sigma_loc = -0.6931471824645996
sigma_max = 80.0
sigma_min = 0.0010000000474974513
sigma_scale = 0.5

[model]
action_dim = 7
architecture = "fpvnet"
blocks = 6
cameras = 3
cond_layers = 2
cond_vector = "cls"
embed_dim = 128
group_size = 32
heads = 4
horizon = 10
image_size = 128
image_tokens = "local4x4"
mlp_ratio = 4
num_groups = 256
num_points = 4096
obs_horizon = 1
point_channels = 3
point_encoder = "sugar"
point_frame = "base"
point_mlp = [64, 128, 256]
point_pos_frequencies = 0
proprio_dim = 9
resnet_width = 64
sugar_frozen_layers = 0
sugar_heads = 6
sugar_layers = 12
sugar_width = 384
text_dim = 384
variant = "cond_on_rgb"

[train]
batch_size = 256
ema_decay = 0.9950000047683716
epochs = 100
lr = 0.00009999999747378752
seed = 0
warmup_steps = 0
weight_decay = 0.05000000074505806

[train.augment]
color_jitter = 0.0
image_shift = 0
point_jitter = 0.0
seed = 0
"#;
}
