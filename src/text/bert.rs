//! A BERT encoder (post-LN, absolute position and token-type embeddings), as all-MiniLM-L6-v2
//! uses it: 6 layers, width 384, 12 heads, intermediate 1536, GELU (erf), LayerNorm eps 1e-12.
//! Tensor names are Hugging Face `BertModel`'s, optionally under a `bert.` prefix.

use super::blocks::{Activation, LayerNorm, Linear, SelfAttention};
use super::weights::WeightFile;
use super::TextError;
use crate::ops::elementwise::add;
use crate::ops::reduce::mean;
use crate::{Device, Tensor};
use serde::Deserialize;
use std::path::Path;

/// The fields of a Hugging Face BERT `config.json` that the forward pass needs.
#[derive(Clone, Debug, Deserialize)]
pub struct BertConfig {
    /// Vocabulary size (rows of the word embedding).
    pub vocab_size: usize,
    /// Model width.
    pub hidden_size: usize,
    /// Number of transformer layers.
    pub num_hidden_layers: usize,
    /// Attention heads per layer.
    pub num_attention_heads: usize,
    /// Width of the feed-forward layer.
    pub intermediate_size: usize,
    /// Rows of the position embedding (longest input).
    pub max_position_embeddings: usize,
    /// Rows of the token-type embedding.
    #[serde(default = "two")]
    pub type_vocab_size: usize,
    /// LayerNorm epsilon.
    #[serde(default = "eps_default")]
    pub layer_norm_eps: f64,
    /// Feed-forward activation name.
    #[serde(default = "gelu_name")]
    pub hidden_act: String,
    /// Only `absolute` is supported.
    #[serde(default = "absolute")]
    pub position_embedding_type: String,
}

fn two() -> usize {
    2
}
fn eps_default() -> f64 {
    1e-12
}
fn gelu_name() -> String {
    "gelu".into()
}
fn absolute() -> String {
    "absolute".into()
}

impl BertConfig {
    /// Reads and checks `config.json`.
    pub fn from_file(path: &Path) -> Result<BertConfig, TextError> {
        let text = std::fs::read_to_string(path).map_err(|source| TextError::Io { path: path.to_path_buf(), source })?;
        let cfg: BertConfig = serde_json::from_str(&text)
            .map_err(|e| TextError::Format { file: path.to_path_buf(), detail: format!("not a BERT config: {e}") })?;
        let bad = |detail: String| Err(TextError::Format { file: path.to_path_buf(), detail });
        if cfg.num_attention_heads == 0 || cfg.hidden_size % cfg.num_attention_heads != 0 {
            return bad(format!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                cfg.hidden_size, cfg.num_attention_heads
            ));
        }
        if cfg.position_embedding_type != "absolute" {
            return bad(format!("position_embedding_type {:?} is not supported (only \"absolute\")", cfg.position_embedding_type));
        }
        if Activation::from_name(&cfg.hidden_act).is_none() {
            return bad(format!("hidden_act {:?} is not supported (gelu, gelu_new, quick_gelu, relu)", cfg.hidden_act));
        }
        Ok(cfg)
    }
}

struct Layer {
    attn: SelfAttention,
    attn_ln: LayerNorm,
    ff_in: Linear,
    ff_out: Linear,
    ff_ln: LayerNorm,
}

/// A loaded BERT encoder. The embedding tables stay on the host (a lookup of a few rows per
/// instruction); the layers live on the chosen device.
pub struct Bert {
    cfg: BertConfig,
    act: Activation,
    word: Vec<f32>,
    position: Vec<f32>,
    token_type0: Vec<f32>,
    emb_ln: LayerNorm,
    layers: Vec<Layer>,
    device: Device,
}

impl Bert {
    /// Loads the weights of `cfg` from `f` onto `device`.
    pub fn load(cfg: BertConfig, f: &mut WeightFile, device: Device) -> Result<Bert, TextError> {
        f.detect_prefix("embeddings.word_embeddings.weight", &["", "bert.", "0.auto_model.", "model."])?;
        let h = cfg.hidden_size;
        let eps = cfg.layer_norm_eps as f32;
        let word = f.take("embeddings.word_embeddings.weight", &[cfg.vocab_size, h])?;
        let position = f.take("embeddings.position_embeddings.weight", &[cfg.max_position_embeddings, h])?;
        let mut token_type0 = f.take("embeddings.token_type_embeddings.weight", &[cfg.type_vocab_size, h])?;
        token_type0.truncate(h);
        let emb_ln = LayerNorm::load(f, "embeddings.LayerNorm", h, eps, device)?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let p = format!("encoder.layer.{i}.");
            let n = |s: &str| format!("{p}{s}");
            layers.push(Layer {
                attn: SelfAttention::load(
                    f,
                    [
                        &n("attention.self.query"),
                        &n("attention.self.key"),
                        &n("attention.self.value"),
                        &n("attention.output.dense"),
                    ],
                    h,
                    cfg.num_attention_heads,
                    device,
                )?,
                attn_ln: LayerNorm::load(f, &n("attention.output.LayerNorm"), h, eps, device)?,
                ff_in: Linear::load(f, &n("intermediate.dense"), h, cfg.intermediate_size, true, device)?,
                ff_out: Linear::load(f, &n("output.dense"), cfg.intermediate_size, h, true, device)?,
                ff_ln: LayerNorm::load(f, &n("output.LayerNorm"), h, eps, device)?,
            });
        }
        let act = Activation::from_name(&cfg.hidden_act).expect("checked in BertConfig::from_file");
        Ok(Bert { cfg, act, word, position, token_type0, emb_ln, layers, device })
    }

    /// Output width.
    pub fn dim(&self) -> usize {
        self.cfg.hidden_size
    }

    /// Longest input the position embedding covers.
    pub fn max_len(&self) -> usize {
        self.cfg.max_position_embeddings
    }

    /// The last layer's hidden states `[L, H]` for one unpadded sequence of token ids (type 0).
    pub fn hidden_states(&self, ids: &[u32]) -> Result<Tensor, TextError> {
        let h = self.cfg.hidden_size;
        if ids.is_empty() || ids.len() > self.cfg.max_position_embeddings {
            return Err(crate::Error::shape(
                "bert",
                format!("expected 1..={} token ids, found {}", self.cfg.max_position_embeddings, ids.len()),
            )
            .into());
        }
        let mut x = vec![0f32; ids.len() * h];
        for (i, &id) in ids.iter().enumerate() {
            let id = id as usize;
            if id >= self.cfg.vocab_size {
                return Err(crate::Error::invalid(
                    "bert",
                    format!("token id {id} at position {i} is outside the vocabulary of {}", self.cfg.vocab_size),
                )
                .into());
            }
            let row = &mut x[i * h..(i + 1) * h];
            let (w, p) = (&self.word[id * h..(id + 1) * h], &self.position[i * h..(i + 1) * h]);
            for j in 0..h {
                row[j] = w[j] + p[j] + self.token_type0[j];
            }
        }
        let mut x = self.emb_ln.forward(&Tensor::from_vec(x, &[ids.len(), h], self.device)?)?;
        for layer in &self.layers {
            let a = layer.attn.forward(&x, None)?;
            x = layer.attn_ln.forward(&add(&a, &x)?)?;
            let f = layer.ff_out.forward(&self.act.apply(&layer.ff_in.forward(&x)?)?)?;
            x = layer.ff_ln.forward(&add(&f, &x)?)?;
        }
        Ok(x)
    }

    /// Mean of the hidden states over the sequence, `[H]` on the device. One sequence is encoded
    /// at a time, unpadded, so its attention mask is all ones and this is sentence-transformers'
    /// masked mean exactly.
    pub fn mean_pooled(&self, ids: &[u32]) -> Result<Tensor, TextError> {
        Ok(mean(&self.hidden_states(ids)?, 0, false)?)
    }
}
