//! The frozen language encoder: one L2-normalised vector per instruction, computed once and
//! cached.
//!
//! Default: all-MiniLM-L6-v2 (6-layer BERT, 384-d, mean pooling, L2 normalisation, as
//! sentence-transformers' `modules.json` for it says) from `third_party/minilm/` (fetched by
//! `make setup` / `scripts/fetch_minilm.sh`) or `$FPV_TEXT_MODEL`. A CLIP text tower loads from
//! the same three files (`config.json`, `model.safetensors`, `tokenizer.json`) when the config's
//! `model_type` is `clip` or `clip_text_model`. Forward only: the encoder is never trained, so its
//! ops record nothing for autodiff.

mod bert;
mod blocks;
mod clip;
mod weights;

pub use bert::{Bert, BertConfig};
pub use blocks::Activation;
pub use clip::{Clip, ClipTextConfig};
pub use weights::WeightFile;

use crate::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use tokenizers::{Tokenizer, TruncationParams};

/// Where the default model lives relative to the repository.
pub const DEFAULT_MODEL_DIR: &str = "third_party/minilm";
/// Environment variable that overrides [`DEFAULT_MODEL_DIR`].
pub const MODEL_ENV: &str = "FPV_TEXT_MODEL";
/// sentence-transformers' `max_seq_length` for all-MiniLM-L6-v2 (longer inputs are truncated).
pub const MINILM_MAX_TOKENS: usize = 256;

const SETUP_HINT: &str = "run `make setup` (or `bash scripts/fetch_minilm.sh`) to fetch all-MiniLM-L6-v2, or point FPV_TEXT_MODEL at a directory with config.json, model.safetensors and tokenizer.json";

/// Errors of loading and running a text encoder; each names the file (and tensor) involved.
#[derive(Debug, thiserror::Error)]
pub enum TextError {
    /// A required file does not exist.
    #[error("{}: file not found; {hint}", path.display())]
    MissingFile {
        /// The file looked for.
        path: PathBuf,
        /// What to do about it.
        hint: String,
    },
    /// A file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A tensor the architecture needs is absent from the weights file.
    #[error("{}: tensor {name:?} not found ({hint})", file.display())]
    MissingTensor {
        /// The weights file.
        file: PathBuf,
        /// The tensor's full name.
        name: String,
        /// Context (prefixes tried, what the file holds).
        hint: String,
    },
    /// A tensor with the wrong shape.
    #[error("{}: tensor {name:?}: {detail}", file.display())]
    BadTensor {
        /// The weights file.
        file: PathBuf,
        /// The tensor's full name.
        name: String,
        /// What was expected and found.
        detail: String,
    },
    /// A config, weights or cache file that does not parse or is unsupported.
    #[error("{}: {detail}", file.display())]
    Format {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The tokenizer failed to load or to encode.
    #[error("tokenizer {}: {detail}", file.display())]
    Tokenizer {
        /// The tokenizer.json file.
        file: PathBuf,
        /// The tokenizers crate's message.
        detail: String,
    },
    /// A compute-core error in the forward pass.
    #[error(transparent)]
    Tensor(#[from] crate::Error),
}

/// Result with [`TextError`].
pub type Result<T> = std::result::Result<T, TextError>;

/// The network behind a [`TextEncoder`].
pub enum Tower {
    /// BERT / MiniLM: mean pooling.
    Bert(Bert),
    /// CLIP's text transformer: the end-of-text token's state, projected.
    Clip(Clip),
}

/// A frozen text encoder with a per-instruction cache (shared across threads).
pub struct TextEncoder {
    tower: Tower,
    tokenizer: Tokenizer,
    tokenizer_path: PathBuf,
    device: Device,
    fingerprint: String,
    cache: Mutex<HashMap<String, Vec<f32>>>,
    disk: Option<PathBuf>,
}

/// The on-disk cache: embeddings keyed by text, valid for one model fingerprint.
#[derive(serde::Serialize, serde::Deserialize)]
struct DiskCache {
    fingerprint: String,
    embeddings: HashMap<String, Vec<f32>>,
}

/// The default model directory: `$FPV_TEXT_MODEL`, else `third_party/minilm` under the current
/// directory, else under this crate's source tree (so tests and examples find it from anywhere).
pub fn default_model_dir() -> PathBuf {
    if let Some(d) = std::env::var_os(MODEL_ENV).filter(|d| !d.is_empty()) {
        return PathBuf::from(d);
    }
    let local = PathBuf::from(DEFAULT_MODEL_DIR);
    if local.join("model.safetensors").is_file() {
        return local;
    }
    let in_tree = Path::new(env!("CARGO_MANIFEST_DIR")).join(DEFAULT_MODEL_DIR);
    if in_tree.join("model.safetensors").is_file() {
        return in_tree;
    }
    local
}

fn require(path: PathBuf) -> Result<PathBuf> {
    if path.is_file() {
        Ok(path)
    } else {
        Err(TextError::MissingFile { path, hint: SETUP_HINT.into() })
    }
}

impl TextEncoder {
    /// Loads the model in `dir` on the CPU backend.
    pub fn load(dir: impl AsRef<Path>) -> Result<TextEncoder> {
        TextEncoder::load_on(dir, Device::Cpu)
    }

    /// Loads the model in [`default_model_dir`] on the CPU backend.
    pub fn load_default() -> Result<TextEncoder> {
        TextEncoder::load(default_model_dir())
    }

    /// Loads `dir/{config.json, model.safetensors, tokenizer.json}` with the layers on `device`;
    /// the config's `model_type` picks BERT (`bert`) or CLIP (`clip`, `clip_text_model`).
    pub fn load_on(dir: impl AsRef<Path>, device: Device) -> Result<TextEncoder> {
        let dir = dir.as_ref();
        if !dir.is_dir() {
            return Err(TextError::MissingFile { path: dir.to_path_buf(), hint: SETUP_HINT.into() });
        }
        let config = require(dir.join("config.json"))?;
        let weights = require(dir.join("model.safetensors"))?;
        let tokenizer_path = require(dir.join("tokenizer.json"))?;
        let text = std::fs::read_to_string(&config).map_err(|source| TextError::Io { path: config.clone(), source })?;
        let model_type = serde_json::from_str::<serde_json::Value>(&text)
            .map_err(|e| TextError::Format { file: config.clone(), detail: format!("not JSON: {e}") })?
            .get("model_type")
            .and_then(|v| v.as_str())
            .unwrap_or("bert")
            .to_string();
        let mut file = WeightFile::open(&weights)?;
        let (tower, max_tokens) = match model_type.as_str() {
            "bert" => {
                let bert = Bert::load(BertConfig::from_file(&config)?, &mut file, device)?;
                let max = MINILM_MAX_TOKENS.min(bert.max_len());
                (Tower::Bert(bert), max)
            }
            "clip" | "clip_text_model" => {
                let clip = Clip::load(ClipTextConfig::from_file(&config)?, &mut file, device)?;
                let max = clip.max_len();
                (Tower::Clip(clip), max)
            }
            other => {
                return Err(TextError::Format {
                    file: config,
                    detail: format!("model_type {other:?} is not supported (bert, clip, clip_text_model)"),
                })
            }
        };
        let fingerprint = format!("{model_type}-{:016x}", file.fingerprint());
        let tokenizer = load_tokenizer(&tokenizer_path, max_tokens)?;
        Ok(TextEncoder {
            tower,
            tokenizer,
            tokenizer_path,
            device,
            fingerprint,
            cache: Mutex::new(HashMap::new()),
            disk: None,
        })
    }

    /// Also keeps embeddings in the JSON file `path` (read now if it was written for this model;
    /// rewritten whenever a new text is encoded), so later runs skip the forward pass.
    pub fn with_disk_cache(mut self, path: impl AsRef<Path>) -> Result<TextEncoder> {
        let path = path.as_ref().to_path_buf();
        if path.is_file() {
            let text = std::fs::read_to_string(&path).map_err(|source| TextError::Io { path: path.clone(), source })?;
            let disk: DiskCache = serde_json::from_str(&text)
                .map_err(|e| TextError::Format { file: path.clone(), detail: format!("not an embedding cache: {e}") })?;
            if disk.fingerprint == self.fingerprint {
                let dim = self.dim();
                let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
                cache.extend(disk.embeddings.into_iter().filter(|(_, v)| v.len() == dim));
            }
        }
        self.disk = Some(path);
        Ok(self)
    }

    /// Embedding width (384 for MiniLM).
    pub fn dim(&self) -> usize {
        match &self.tower {
            Tower::Bert(b) => b.dim(),
            Tower::Clip(c) => c.dim(),
        }
    }

    /// Where the layers run.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Identifies the weights (model type + a hash of the file's head), for cache keys.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// The network.
    pub fn tower(&self) -> &Tower {
        &self.tower
    }

    /// Token ids of `text` with the special tokens, unpadded, truncated to the model's limit.
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| TextError::Tokenizer { file: self.tokenizer_path.clone(), detail: e.to_string() })?;
        Ok(enc.get_ids().to_vec())
    }

    /// The L2-normalised embedding of `text`, from the cache when it was seen before.
    pub fn encode(&self, text: &str) -> Result<Vec<f32>> {
        if let Some(v) = self.cache.lock().unwrap_or_else(|e| e.into_inner()).get(text) {
            return Ok(v.clone());
        }
        let v = self.encode_uncached(text)?;
        let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
        cache.insert(text.to_string(), v.clone());
        if let Some(path) = &self.disk {
            let disk = DiskCache { fingerprint: self.fingerprint.clone(), embeddings: cache.clone() };
            drop(cache);
            write_atomic(path, &disk)?;
        }
        Ok(v)
    }

    /// Embeddings of several texts (each through the cache).
    pub fn encode_batch(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        texts.iter().map(|t| self.encode(t)).collect()
    }

    /// The embedding of `text` as a `[dim]` tensor on `device` (through the cache).
    pub fn encode_tensor(&self, text: &str, device: Device) -> Result<Tensor> {
        let v = self.encode(text)?;
        let n = v.len();
        Ok(Tensor::from_vec(v, &[n], device)?)
    }

    /// Runs the network on `text`, bypassing the cache.
    pub fn encode_uncached(&self, text: &str) -> Result<Vec<f32>> {
        let ids = self.tokenize(text)?;
        let pooled = match &self.tower {
            Tower::Bert(b) => b.mean_pooled(&ids)?,
            Tower::Clip(c) => c.pooled(&ids)?,
        };
        let mut v = pooled.to_vec_f32()?;
        // sentence-transformers' Normalize: x / max(||x||, 1e-12).
        let norm = v.iter().map(|x| (*x as f64) * (*x as f64)).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x = (*x as f64 / norm) as f32);
        Ok(v)
    }

    /// Number of texts in the in-memory cache.
    pub fn cache_len(&self) -> usize {
        self.cache.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
}

/// Reads `tokenizer.json`, turning its padding off (the MiniLM file pads to 128) and truncating
/// to `max_tokens`.
fn load_tokenizer(path: &Path, max_tokens: usize) -> Result<Tokenizer> {
    let err = |e: tokenizers::Error| TextError::Tokenizer { file: path.to_path_buf(), detail: e.to_string() };
    let mut tok = Tokenizer::from_file(path).map_err(err)?;
    tok.with_padding(None);
    tok.with_truncation(Some(TruncationParams { max_length: max_tokens, ..Default::default() })).map_err(err)?;
    Ok(tok)
}

fn write_atomic(path: &Path, disk: &DiskCache) -> Result<()> {
    let io = |source| TextError::Io { path: path.to_path_buf(), source };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io)?;
    }
    let json = serde_json::to_string(disk).map_err(|e| TextError::Format { file: path.to_path_buf(), detail: e.to_string() })?;
    crate::fsio::atomic_write(path, json.as_bytes()).map_err(io)
}
