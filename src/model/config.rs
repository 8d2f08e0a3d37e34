//! Model, diffusion and training hyperparameters. Every field defaults to the paper's value
//! (DESIGN.md §4, the paper's hyperparameter table); `configs/*.toml` override only what differs.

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
    /// FPV-Net and its fusion variants (`model.variant`): [`crate::model::FpvNet`].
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

/// The network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Which network: `"fpvnet"` (default), `"dp3"` (the DP3 baseline, sized by `[dp3]`) or
    /// `"bc_transformer"` (the BC-Transformer baseline, sized by `[bct]`).
    pub architecture: Architecture,
    /// Fusion variant.
    pub variant: Variant,
    /// Image tokens (global only, 4x4 from stage 4, 8x8 from stage 3).
    pub image_tokens: ImageTokens,
    /// Condition vector from CLS transformer or max-pool.
    pub cond_vector: CondVector,
    /// Point-patch encoder.
    pub point_encoder: PointEncoder,
    /// Points kept from the fused cloud by FPS.
    pub num_points: usize,
    /// Patch centres chosen by FPS.
    pub num_groups: usize,
    /// Neighbours per centre (KNN).
    pub group_size: usize,
    /// Channels per point: 3 (xyz) or 6 (xyz + rgb).
    pub point_channels: usize,
    /// Hidden widths of the MLP point encoder.
    pub point_mlp: Vec<usize>,
    /// Fourier frequencies of the point-patch position embedding (`point_encoder = "mlp"`): 0
    /// (the paper) feeds the centre's raw xyz to the position MLP; L > 0 feeds
    /// `[xyz, sin(2^k pi xyz), cos(2^k pi xyz)]` for k < L (periods 2 m down to 2^(1-L) m), so
    /// the MLP can resolve centimetres without learning large first-layer weights (NeRF's
    /// positional encoding). See EXPERIMENTS.md R0e.
    pub point_pos_frequencies: usize,
    /// Origin of the point coordinates every point encoder sees: `"base"` (the robot base, the
    /// paper) or `"eef"` (the hand: each point minus the end effector's position, so point
    /// tokens say where surfaces are relative to the hand). Applied to the stored clouds by the
    /// dataset and to live ones by the rollout ([`crate::data::dataset::to_point_frame`]).
    pub point_frame: PointFrame,
    /// Token width of the policy transformer.
    pub embed_dim: usize,
    /// DiT blocks.
    pub blocks: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width / embed_dim.
    pub mlp_ratio: usize,
    /// Camera views (left, right agent view; eye in hand).
    pub cameras: usize,
    /// Square image side in pixels.
    pub image_size: usize,
    /// Base width of the FiLM-ResNet-18 (64 in the paper; stages are 1x, 2x, 4x, 8x).
    pub resnet_width: usize,
    /// Layers of the small transformer that makes the image (or point) CLS vector.
    pub cond_layers: usize,
    /// Width of the frozen text embedding (384 for all-MiniLM-L6-v2, 512 for CLIP).
    pub text_dim: usize,
    /// Proprioception width (eef pos 3 + quat 4 + gripper 2).
    pub proprio_dim: usize,
    /// Action width: delta position, delta axis-angle, gripper.
    pub action_dim: usize,
    /// Action chunk length H (all executed).
    pub horizon: usize,
    /// Observation horizon: 1 (FPV-Net and DP3 see the current frame; the BC-Transformer's frame
    /// history is `bct.context`). Kept so that older config files still read.
    pub obs_horizon: usize,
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
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            architecture: Architecture::FpvNet,
            variant: Variant::CondOnRgb,
            image_tokens: ImageTokens::Local8x8,
            cond_vector: CondVector::Cls,
            point_encoder: PointEncoder::Mlp,
            num_points: 4096,
            num_groups: 256,
            group_size: 32,
            point_channels: 3,
            point_mlp: vec![64, 128, 256],
            point_pos_frequencies: 0,
            point_frame: PointFrame::Base,
            embed_dim: 128,
            blocks: 6,
            heads: 4,
            mlp_ratio: 4,
            cameras: 3,
            image_size: 128,
            resnet_width: 64,
            cond_layers: 2,
            text_dim: 384,
            proprio_dim: 9,
            action_dim: 7,
            horizon: 10,
            obs_horizon: 1,
            sugar_layers: 12,
            sugar_width: 384,
            sugar_heads: 6,
            sugar_frozen_layers: 0,
            sugar_weights: None,
        }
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
    /// Linear warm-up steps before the constant / cosine schedule.
    pub warmup_steps: usize,
    /// Seed of initialisation, batching and noise.
    pub seed: u64,
    /// Training-time image and point-cloud augmentation (`[train.augment]`; off by default).
    pub augment: crate::data::dataset::Augment,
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
        }
    }
}

/// Sizes of the DP3 baseline (`[dp3]`, used when `model.architecture = "dp3"`); defaults are the
/// DP3 paper's (Ze et al. 2024, its `dp3.yaml`). Points kept by FPS, horizon, action, proprio and
/// text widths come from `[model]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Dp3Config {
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
        Dp3Config { down_dims: vec![512, 1024, 2048], kernel: 5, groups: 8, encoder_dim: 64, state_dim: 64, lang_dim: 64, step_embed_dim: 128 }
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
/// "bc_transformer"`); defaults are robomimic's BC-Transformer-GMM (DESIGN.md §4, Baselines).
/// Views, image size, ResNet width, proprio, text and action widths come from `[model]`;
/// `model.horizon` is not used (the BC-Transformer predicts one action per call).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BctConfig {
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
        BctConfig { context: 10, layers: 6, width: 512, heads: 8, modes: 5, keypoints: 32, feature_dim: 64, min_std: 1e-4 }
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
    /// The network.
    pub model: ModelConfig,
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

impl Config {
    /// Parses TOML text; `path` is only used in messages.
    pub fn from_toml(text: &str, path: &str) -> Result<Config, ConfigError> {
        // Every field has a default, so an empty (e.g. zero-byte) file would silently be the
        // paper-size model: refuse it.
        if text.trim().is_empty() {
            return Err(ConfigError::Parse { path: path.into(), message: "the file is empty; expected a TOML config with at least `name` (see configs/)".into() });
        }
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse { path: path.into(), message: e.to_string() })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: p.clone(), source })?;
        Config::from_toml(&text, &p)
    }

    /// The TOML text of this config (stored next to checkpoints): one config per architecture,
    /// so the `[dp3]` and `[bct]` sections appear only for their architecture and the SUGAR
    /// fields only with `point_encoder = "sugar"` (what is left out reads back as its default).
    pub fn to_toml(&self) -> String {
        let mut v = toml::Table::try_from(self).expect("a Config always serialises");
        if self.model.architecture != Architecture::Dp3 {
            v.remove("dp3");
        }
        if self.model.architecture != Architecture::BcTransformer {
            v.remove("bct");
        }
        if self.model.point_encoder != PointEncoder::Sugar {
            if let Some(toml::Value::Table(m)) = v.get_mut("model") {
                m.retain(|k, _| !k.starts_with("sugar_"));
            }
        }
        toml::to_string(&v).expect("a Config always serialises")
    }

    /// Checks that the sizes fit together.
    pub fn validate(&self, path: &str) -> Result<(), ConfigError> {
        let m = &self.model;
        let bad = |message: String| Err(ConfigError::Invalid { path: path.into(), message });
        if m.embed_dim == 0 || m.heads == 0 || m.embed_dim % m.heads != 0 {
            return bad(format!("model.embed_dim ({}) must be a positive multiple of model.heads ({})", m.embed_dim, m.heads));
        }
        if m.num_groups == 0 || m.num_groups > m.num_points {
            return bad(format!("model.num_groups ({}) must be in 1..=num_points ({})", m.num_groups, m.num_points));
        }
        if m.group_size == 0 || m.group_size > m.num_points {
            return bad(format!("model.group_size ({}) must be in 1..=num_points ({})", m.group_size, m.num_points));
        }
        if m.point_channels != 3 && m.point_channels != 6 {
            return bad(format!("model.point_channels must be 3 (xyz) or 6 (xyz+rgb), found {}", m.point_channels));
        }
        if m.point_pos_frequencies > 16 {
            return bad(format!("model.point_pos_frequencies must be at most 16 (periods down to 2^-15 m), found {}", m.point_pos_frequencies));
        }
        if m.point_pos_frequencies > 0 && m.point_encoder != PointEncoder::Mlp {
            return bad(format!("model.point_pos_frequencies applies to point_encoder = \"mlp\" only; found {} with point_encoder = {:?}", m.point_pos_frequencies, m.point_encoder));
        }
        if m.point_encoder == PointEncoder::Sugar {
            if m.sugar_width == 0 || m.sugar_heads == 0 || m.sugar_width % m.sugar_heads != 0 {
                return bad(format!("model.sugar_width ({}) must be a positive multiple of model.sugar_heads ({})", m.sugar_width, m.sugar_heads));
            }
            if m.sugar_frozen_layers > m.sugar_layers {
                return bad(format!(
                    "model.sugar_frozen_layers ({}) must be at most model.sugar_layers ({})",
                    m.sugar_frozen_layers, m.sugar_layers
                ));
            }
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

    #[test]
    fn defaults_are_the_papers() {
        let c = Config::default();
        assert_eq!((c.model.num_points, c.model.num_groups, c.model.group_size), (4096, 256, 32));
        assert_eq!((c.model.embed_dim, c.model.horizon, c.model.action_dim), (128, 10, 7));
        assert_eq!((c.train.lr, c.train.weight_decay, c.train.batch_size, c.train.ema_decay), (1e-4, 0.05, 256, 0.995));
        assert_eq!(c.diffusion.sampling_steps, 4);
        c.validate("<default>").unwrap();
    }

    #[test]
    fn partial_toml_overrides_and_round_trips() {
        let c = Config::from_toml("name = \"t\"\n[model]\nembed_dim = 64\nvariant = \"pc_only\"\n", "<t>").unwrap();
        assert_eq!((c.model.embed_dim, c.model.variant, c.model.blocks), (64, Variant::PcOnly, 6));
        assert_eq!(Config::from_toml(&c.to_toml(), "<rt>").unwrap(), c);
        // One config per architecture: the other architectures' sections are not written.
        let text = c.to_toml();
        assert!(!text.contains("[dp3]") && !text.contains("[bct]") && !text.contains("sugar_"), "{text}");
        let d = Config::from_toml("name = \"d\"\n[model]\narchitecture = \"dp3\"\n[dp3]\nkernel = 3\n", "<d>").unwrap();
        let text = d.to_toml();
        assert!(text.contains("[dp3]") && !text.contains("[bct]"), "{text}");
        assert_eq!(Config::from_toml(&text, "<rt>").unwrap(), d);
        let e = Config::from_toml("[model]\nobs_horizon = 2\n", "h.toml").unwrap_err().to_string();
        assert!(e.contains("obs_horizon must be 1") && e.contains("found 2"), "{e}");
    }

    #[test]
    fn bad_configs_name_the_problem() {
        let e = Config::from_toml("[model]\nembed_dim = 65\n", "x.toml").unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("embed_dim (65)") && e.contains("heads (4)"), "{e}");
        let e = Config::from_toml("[model]\nembed_dims = 64\n", "y.toml").unwrap_err().to_string();
        assert!(e.contains("y.toml") && e.contains("embed_dims"), "{e}");
        let e = Config::from_toml("[model]\nnum_groups = 5000\n", "z.toml").unwrap_err().to_string();
        assert!(e.contains("num_groups (5000)"), "{e}");
    }

    #[test]
    fn every_shipped_config_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().and_then(|x| x.to_str()) == Some("toml") {
                Config::load(&p).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 6, "expected at least 6 configs in {}, found {n}", dir.display());
    }
}
