//! CLIP's text tower (Hugging Face `CLIPTextModel` / `CLIPTextModelWithProjection` names):
//! token + position embeddings, pre-LN causal transformer, final LayerNorm, the end-of-text
//! token's state, then `text_projection` when the checkpoint has it. No CLIP weights ship with
//! the project; a user supplies them (docs/DESIGN.md §4).

use super::blocks::{Activation, LayerNorm, Linear, SelfAttention};
use super::weights::WeightFile;
use super::TextError;
use crate::ops::elementwise::add;
use crate::ops::matmul::matmul;
use crate::{Device, Tensor};
use serde::Deserialize;
use std::path::Path;

/// The fields of a CLIP text config (flat `clip_text_model`, or `text_config` inside `clip`).
#[derive(Clone, Debug, Deserialize)]
pub struct ClipTextConfig {
    /// Vocabulary size.
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    /// Model width.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// Feed-forward width.
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    /// Width after `text_projection` (ignored when the checkpoint has none).
    #[serde(default = "d_hidden")]
    pub projection_dim: usize,
    /// Number of layers.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// Context length (77 for OpenAI CLIP).
    #[serde(default = "d_ctx")]
    pub max_position_embeddings: usize,
    /// Activation (`quick_gelu` for OpenAI CLIP).
    #[serde(default = "d_act")]
    pub hidden_act: String,
    /// LayerNorm epsilon.
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// The end-of-text id; 2 (old configs' value) means "the largest id in the sequence", as
    /// Hugging Face pools for those checkpoints.
    #[serde(default = "d_eos")]
    pub eos_token_id: u32,
}

fn d_vocab() -> usize {
    49408
}
fn d_hidden() -> usize {
    512
}
fn d_inter() -> usize {
    2048
}
fn d_layers() -> usize {
    12
}
fn d_heads() -> usize {
    8
}
fn d_ctx() -> usize {
    77
}
fn d_act() -> String {
    "quick_gelu".into()
}
fn d_eps() -> f64 {
    1e-5
}
fn d_eos() -> u32 {
    2
}

impl ClipTextConfig {
    /// Reads `config.json` (a text config, or a full CLIP config's `text_config`).
    pub fn from_file(path: &Path) -> Result<ClipTextConfig, TextError> {
        let text = std::fs::read_to_string(path).map_err(|source| TextError::Io { path: path.to_path_buf(), source })?;
        let fmt = |detail: String| TextError::Format { file: path.to_path_buf(), detail };
        let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| fmt(format!("not JSON: {e}")))?;
        if let Some(tc) = v.get("text_config").cloned() {
            let proj = v.get("projection_dim").cloned();
            v = tc;
            if let (Some(p), Some(obj)) = (proj, v.as_object_mut()) {
                obj.entry("projection_dim").or_insert(p);
            }
        }
        let cfg: ClipTextConfig = serde_json::from_value(v).map_err(|e| fmt(format!("not a CLIP text config: {e}")))?;
        if cfg.num_attention_heads == 0 || cfg.hidden_size % cfg.num_attention_heads != 0 {
            return Err(fmt(format!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                cfg.hidden_size, cfg.num_attention_heads
            )));
        }
        if Activation::from_name(&cfg.hidden_act).is_none() {
            return Err(fmt(format!("hidden_act {:?} is not supported", cfg.hidden_act)));
        }
        Ok(cfg)
    }
}

struct Layer {
    ln1: LayerNorm,
    attn: SelfAttention,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// A loaded CLIP text tower.
pub struct Clip {
    cfg: ClipTextConfig,
    act: Activation,
    token: Vec<f32>,
    position: Vec<f32>,
    layers: Vec<Layer>,
    final_ln: LayerNorm,
    projection: Option<Linear>,
    dim: usize,
    device: Device,
}

impl Clip {
    /// Loads the weights of `cfg` from `f` onto `device`.
    pub fn load(cfg: ClipTextConfig, f: &mut WeightFile, device: Device) -> Result<Clip, TextError> {
        let (h, eps) = (cfg.hidden_size, cfg.layer_norm_eps as f32);
        // text_projection sits beside text_model.*, never under its prefix.
        let (projection, dim) = match f.shape_of("text_projection.weight").map(|s| s.to_vec()) {
            Some(s) => {
                let out = if s.len() == 2 { s[0] } else { cfg.projection_dim };
                (Some(Linear::load(f, "text_projection", h, out, false, device)?), out)
            }
            None => (None, h),
        };
        f.detect_prefix("embeddings.token_embedding.weight", &["text_model.", "", "model.text_model."])?;
        let token = f.take("embeddings.token_embedding.weight", &[cfg.vocab_size, h])?;
        let position = f.take("embeddings.position_embedding.weight", &[cfg.max_position_embeddings, h])?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let n = |s: &str| format!("encoder.layers.{i}.{s}");
            layers.push(Layer {
                ln1: LayerNorm::load(f, &n("layer_norm1"), h, eps, device)?,
                attn: SelfAttention::load(
                    f,
                    [&n("self_attn.q_proj"), &n("self_attn.k_proj"), &n("self_attn.v_proj"), &n("self_attn.out_proj")],
                    h,
                    cfg.num_attention_heads,
                    device,
                )?,
                ln2: LayerNorm::load(f, &n("layer_norm2"), h, eps, device)?,
                fc1: Linear::load(f, &n("mlp.fc1"), h, cfg.intermediate_size, true, device)?,
                fc2: Linear::load(f, &n("mlp.fc2"), cfg.intermediate_size, h, true, device)?,
            });
        }
        let final_ln = LayerNorm::load(f, "final_layer_norm", h, eps, device)?;
        let act = Activation::from_name(&cfg.hidden_act).expect("checked in ClipTextConfig::from_file");
        Ok(Clip { cfg, act, token, position, layers, final_ln, projection, dim, device })
    }

    /// Output width (the projection's, when present).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Context length.
    pub fn max_len(&self) -> usize {
        self.cfg.max_position_embeddings
    }

    /// The position whose state is pooled: the first `eos_token_id`, or the largest id for
    /// legacy configs (eos_token_id 2), else the last token.
    pub fn eos_position(&self, ids: &[u32]) -> usize {
        if self.cfg.eos_token_id == 2 {
            // First index of the maximum, as torch.argmax.
            let mut best = 0;
            for (i, &id) in ids.iter().enumerate() {
                if id > ids[best] {
                    best = i;
                }
            }
            best
        } else {
            ids.iter().position(|&id| id == self.cfg.eos_token_id).unwrap_or(ids.len().saturating_sub(1))
        }
    }

    /// The pooled (and projected) state `[dim]` for one unpadded sequence, on the device.
    pub fn pooled(&self, ids: &[u32]) -> Result<Tensor, TextError> {
        let (h, l) = (self.cfg.hidden_size, ids.len());
        if l == 0 || l > self.cfg.max_position_embeddings {
            return Err(crate::Error::shape(
                "clip",
                format!("expected 1..={} token ids, found {l}", self.cfg.max_position_embeddings),
            )
            .into());
        }
        let mut x = vec![0f32; l * h];
        for (i, &id) in ids.iter().enumerate() {
            let id = id as usize;
            if id >= self.cfg.vocab_size {
                return Err(crate::Error::invalid(
                    "clip",
                    format!("token id {id} at position {i} is outside the vocabulary of {}", self.cfg.vocab_size),
                )
                .into());
            }
            let row = &mut x[i * h..(i + 1) * h];
            for j in 0..h {
                row[j] = self.token[id * h + j] + self.position[i * h + j];
            }
        }
        let mut causal = vec![0f32; l * l];
        for i in 0..l {
            for j in i + 1..l {
                causal[i * l + j] = f32::NEG_INFINITY;
            }
        }
        let causal = Tensor::from_vec(causal, &[l, l], self.device)?;
        let mut x = Tensor::from_vec(x, &[l, h], self.device)?;
        for layer in &self.layers {
            x = add(&x, &layer.attn.forward(&layer.ln1.forward(&x)?, Some(&causal))?)?;
            x = add(&x, &layer.fc2.forward(&self.act.apply(&layer.fc1.forward(&layer.ln2.forward(&x)?)?)?)?)?;
        }
        let x = self.final_ln.forward(&x)?;
        // One row of x as a one-hot matmul, so it stays on the device.
        let mut pick = vec![0f32; l];
        pick[self.eos_position(ids)] = 1.0;
        let pooled = matmul(&Tensor::from_vec(pick, &[1, l], self.device)?, &x)?;
        let out = match &self.projection {
            Some(p) => p.forward(&pooled)?,
            None => pooled,
        };
        let n = out.numel();
        Ok(out.reshape_view(&[n])?)
    }
}
