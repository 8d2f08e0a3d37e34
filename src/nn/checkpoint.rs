//! Checkpoints in safetensors: every parameter and buffer of a [`ParamStore`] plus JSON metadata
//! (format, step, config) in the `__metadata__` header, and the optimiser state (AdamW moments
//! and step counts, EMA shadows) in a companion file ([`optimizer_path`]).
//!
//! Writes are atomic ([`crate::fsio::atomic_write`]): the bytes go to a temporary file in the same
//! directory, are synced, then renamed over the target, so a crash leaves the old checkpoint or the new one, never half of one.
//! Loads check every name, shape and dtype before touching the store and report all mismatches
//! in one error; a truncated or corrupt file is an error, never a panic.

use super::param::{Param, ParamStore};
use crate::{DType, Device, Tensor};
use safetensors::tensor::{Dtype as StDtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The `format` metadata value this code writes and accepts.
pub const FORMAT: &str = "fpvnet-checkpoint-1";
/// The `format` of weight files of one module ([`save_prefixed`], [`load_prefixed`]).
pub const WEIGHTS_FORMAT: &str = "fpvnet-weights-1";

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file-system failure.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Not a readable safetensors file (truncated, corrupt header, bad offsets) or not ours.
    #[error("checkpoint {path}: corrupt or not a fpvnet checkpoint: {detail}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        detail: String,
    },
    /// The file is readable but does not fit the model: every problem found, one per line.
    #[error("checkpoint {path} does not match the model ({} problems):\n  {}", problems.len(), problems.join("\n  "))]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// Missing, unexpected, wrong-shape and wrong-dtype entries.
        problems: Vec<String>,
    },
    /// A tensor operation failed (moving data between devices).
    #[error("checkpoint: {0}")]
    Tensor(#[from] crate::Error),
}

/// Result of checkpoint operations.
pub type CkptResult<T> = std::result::Result<T, CheckpointError>;

/// What a checkpoint carries besides the tensors.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CheckpointMeta {
    /// Optimiser steps taken when it was written.
    pub step: u64,
    /// The model / training configuration (any JSON).
    pub config: serde_json::Value,
}

/// Host bytes (little endian) and safetensors dtype of a tensor.
fn tensor_bytes(t: &Tensor) -> crate::Result<(StDtype, Vec<u8>)> {
    Ok(match t.dtype() {
        DType::F32 => (StDtype::F32, t.to_vec_f32()?.iter().flat_map(|v| v.to_le_bytes()).collect()),
        DType::U32 => (StDtype::U32, t.to_vec_u32()?.iter().flat_map(|v| v.to_le_bytes()).collect()),
    })
}

pub(crate) fn dtype_name(d: StDtype) -> String {
    format!("{d:?}")
}

fn our_dtype(d: DType) -> StDtype {
    match d {
        DType::F32 => StDtype::F32,
        DType::U32 => StDtype::U32,
    }
}

/// A tensor from a safetensors view (F32 or U32) on `device`.
pub(crate) fn from_view(v: &TensorView<'_>, device: Device) -> crate::Result<Tensor> {
    let data = v.data();
    match v.dtype() {
        StDtype::F32 => {
            let vals = data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            Tensor::from_vec(vals, v.shape(), device)
        }
        StDtype::U32 => {
            let vals = data.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            Tensor::from_u32(vals, v.shape(), device)
        }
        other => Err(crate::Error::invalid("checkpoint", format!("unsupported dtype {other:?}"))),
    }
}

/// Serialises `tensors` with `metadata` into safetensors bytes (`path` only names the file in
/// errors).
pub(crate) fn safetensors_bytes(path: &Path, tensors: Vec<(String, Tensor)>, metadata: HashMap<String, String>) -> CkptResult<Vec<u8>> {
    let mut owned = Vec::with_capacity(tensors.len());
    for (name, t) in &tensors {
        let (dt, bytes) = tensor_bytes(t)?;
        owned.push((name.clone(), dt, t.shape().to_vec(), bytes));
    }
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, dt, shape, bytes)| {
            TensorView::new(*dt, shape.clone(), bytes)
                .map(|v| (n.clone(), v))
                .map_err(|e| CheckpointError::Corrupt { path: path.to_path_buf(), detail: format!("{n}: {e}") })
        })
        .collect::<CkptResult<_>>()?;
    safetensors::tensor::serialize(views, Some(metadata)).map_err(|e| CheckpointError::Corrupt { path: path.to_path_buf(), detail: format!("serialize: {e}") })
}

/// Serialises `tensors` with `metadata` and writes them atomically to `path`.
fn write_safetensors(path: &Path, tensors: Vec<(String, Tensor)>, metadata: HashMap<String, String>) -> CkptResult<()> {
    let bytes = safetensors_bytes(path, tensors, metadata)?;
    crate::fsio::atomic_write(path, &bytes).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

pub(crate) fn read_file(path: &Path) -> CkptResult<Vec<u8>> {
    std::fs::read(path).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

/// The tensors and the `__metadata__` map of a safetensors file, whatever its format tag.
fn parse_any<'a>(path: &Path, bytes: &'a [u8]) -> CkptResult<(SafeTensors<'a>, HashMap<String, String>)> {
    let corrupt = |detail: String| CheckpointError::Corrupt { path: path.to_path_buf(), detail };
    let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
    Ok((st, meta.metadata().clone().unwrap_or_default()))
}

pub(crate) fn parse<'a>(path: &Path, bytes: &'a [u8], format: &str) -> CkptResult<(SafeTensors<'a>, HashMap<String, String>)> {
    let corrupt = |detail: String| CheckpointError::Corrupt { path: path.to_path_buf(), detail };
    let (st, md) = parse_any(path, bytes)?;
    match md.get("format") {
        Some(f) if f == format => {}
        Some(f) => return Err(corrupt(format!("format {f:?}, expected {format:?}"))),
        None => return Err(corrupt(format!("no \"format\" entry in __metadata__ (expected {format:?})"))),
    }
    Ok((st, md))
}

/// Saves every parameter and buffer of `store` to `path` (atomically) with `meta`.
pub fn save_checkpoint(path: &Path, store: &ParamStore, meta: &CheckpointMeta) -> CkptResult<()> {
    let bytes = checkpoint_bytes(path, store, meta)?;
    crate::fsio::atomic_write(path, &bytes).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

/// The bytes [`save_checkpoint`] would write (for a checkpoint written as part of a file set,
/// [`crate::fsio::write_set`]); `path` only names the file in errors.
pub fn checkpoint_bytes(path: &Path, store: &ParamStore, meta: &CheckpointMeta) -> CkptResult<Vec<u8>> {
    let mut kinds = BTreeMap::new();
    let mut tensors = Vec::new();
    for p in store.all() {
        kinds.insert(p.name().to_string(), if p.is_buffer() { "buffer" } else { "weight" });
        tensors.push((p.name().to_string(), p.value()));
    }
    let mut md = HashMap::new();
    md.insert("format".to_string(), FORMAT.to_string());
    md.insert("step".to_string(), meta.step.to_string());
    md.insert("config".to_string(), meta.config.to_string());
    md.insert("kinds".to_string(), serde_json::to_string(&kinds).expect("a map of strings serialises"));
    safetensors_bytes(path, tensors, md)
}

/// The metadata (step, config) of the checkpoint `path`, without loading its tensors.
pub fn read_checkpoint_meta(path: &Path) -> CkptResult<CheckpointMeta> {
    let bytes = read_file(path)?;
    let (_, md) = parse(path, &bytes, FORMAT)?;
    meta_of(path, &md)
}

fn meta_of(path: &Path, md: &HashMap<String, String>) -> CkptResult<CheckpointMeta> {
    let corrupt = |detail: String| CheckpointError::Corrupt { path: path.to_path_buf(), detail };
    let step = md.get("step").map(|s| s.parse::<u64>()).transpose().map_err(|e| corrupt(format!("step: {e}")))?.unwrap_or(0);
    let config = match md.get("config") {
        Some(c) => serde_json::from_str(c).map_err(|e| corrupt(format!("config: {e}")))?,
        None => serde_json::Value::Null,
    };
    Ok(CheckpointMeta { step, config })
}

/// Loads `path` into `store`: every entry of the store must be in the file with the same shape
/// and dtype, and the file must hold nothing else; otherwise nothing is changed and the error
/// lists every problem. Tensors go to each parameter's current device.
pub fn load_checkpoint(path: &Path, store: &ParamStore) -> CkptResult<CheckpointMeta> {
    let bytes = read_file(path)?;
    let (st, md) = parse(path, &bytes, FORMAT)?;
    let meta = meta_of(path, &md)?;
    let entries: Vec<(String, Param)> = store.all().into_iter().map(|p| (p.name().to_string(), p)).collect();
    load_entries(path, &st, &entries)?;
    Ok(meta)
}

/// Loads `entries` (the name each has in the file, and the parameter it goes to) from `st`:
/// every entry must be in the file with its parameter's shape and dtype, and the file must hold
/// nothing else; otherwise nothing is changed and the error lists every problem. Tensors go to
/// each parameter's current device.
fn load_entries(path: &Path, st: &SafeTensors<'_>, entries: &[(String, Param)]) -> CkptResult<()> {
    let mut problems = Vec::new();
    let mut views = Vec::with_capacity(entries.len());
    for (name, p) in entries {
        match st.tensor(name) {
            Ok(v) => {
                let want_shape = p.shape();
                let want_dt = our_dtype(p.dtype());
                if v.shape() != want_shape.as_slice() {
                    problems.push(format!("{name}: shape {:?} in file, model expects {want_shape:?}", v.shape()));
                }
                if v.dtype() != want_dt {
                    problems.push(format!("{name}: dtype {} in file, model expects {}", dtype_name(v.dtype()), dtype_name(want_dt)));
                }
                views.push(Some(v));
            }
            Err(_) => {
                problems.push(format!("{name}: missing from the file (model expects {:?})", p.shape()));
                views.push(None);
            }
        }
    }
    let known: std::collections::HashSet<&str> = entries.iter().map(|(n, _)| n.as_str()).collect();
    let mut extra: Vec<&str> = st.names().into_iter().filter(|n| !known.contains(n)).collect();
    extra.sort_unstable();
    for n in extra {
        problems.push(format!("{n}: in the file but not in the model"));
    }
    if !problems.is_empty() {
        return Err(CheckpointError::Mismatch { path: path.to_path_buf(), problems });
    }
    // Convert everything first so a failure cannot leave the store half loaded.
    let mut loaded = Vec::with_capacity(entries.len());
    for ((_, p), v) in entries.iter().zip(&views) {
        loaded.push(from_view(v.as_ref().expect("checked above"), p.device())?);
    }
    for ((_, p), t) in entries.iter().zip(loaded) {
        p.set(t)?;
    }
    Ok(())
}

/// The entries of `store` under `prefix` (named `prefix.*`; an empty prefix selects all), each
/// with its name relative to the prefix.
fn entries_under(store: &ParamStore, prefix: &str) -> Vec<(String, Param)> {
    store
        .all()
        .into_iter()
        .filter_map(|p| {
            let rel = if prefix.is_empty() { Some(p.name()) } else { p.name().strip_prefix(prefix).and_then(|r| r.strip_prefix('.')) };
            rel.map(|r| r.to_string()).map(|r| (r, p))
        })
        .collect()
}

/// Saves the weights and buffers of `store` under `prefix` (e.g. `point_encoder`) to `path`
/// (atomically), named without the prefix (`point_encoder.blocks.0.norm1.weight` is stored as
/// `blocks.0.norm1.weight`), with `format` = [`WEIGHTS_FORMAT`] in the metadata; returns how many
/// tensors it wrote. Nothing under the prefix is an error. [`load_prefixed`] reads the file back.
pub fn save_prefixed(path: &Path, store: &ParamStore, prefix: &str) -> CkptResult<usize> {
    let entries = entries_under(store, prefix);
    if entries.is_empty() {
        return Err(crate::Error::invalid("save_prefixed", format!("no parameters under {prefix:?} to write to {}", path.display())).into());
    }
    let kinds: BTreeMap<&str, &str> = entries.iter().map(|(n, p)| (n.as_str(), if p.is_buffer() { "buffer" } else { "weight" })).collect();
    let mut md = HashMap::new();
    md.insert("format".to_string(), WEIGHTS_FORMAT.to_string());
    md.insert("prefix".to_string(), prefix.to_string());
    md.insert("kinds".to_string(), serde_json::to_string(&kinds).expect("a map of strings serialises"));
    let n = entries.len();
    write_safetensors(path, entries.into_iter().map(|(name, p)| (name, p.value())).collect(), md)?;
    Ok(n)
}

/// Loads a weights file into the entries of `store` under `prefix`: the file names them without
/// the prefix (as [`save_prefixed`] writes them), and must hold exactly those entries with their
/// shapes and dtypes; otherwise nothing is changed and the error lists every missing, unexpected
/// and mismatched tensor. The file's `format` metadata must be [`WEIGHTS_FORMAT`] or absent (a
/// file converted from another framework carries none). Returns how many tensors it loaded.
pub fn load_prefixed(path: &Path, store: &ParamStore, prefix: &str) -> CkptResult<usize> {
    let bytes = read_file(path)?;
    let (st, md) = parse_any(path, &bytes)?;
    if let Some(f) = md.get("format").filter(|f| f.as_str() != WEIGHTS_FORMAT) {
        return Err(CheckpointError::Corrupt {
            path: path.to_path_buf(),
            detail: format!("format {f:?}, expected a weights file ({WEIGHTS_FORMAT:?} or no format entry)"),
        });
    }
    let entries = entries_under(store, prefix);
    load_entries(path, &st, &entries)?;
    Ok(entries.len())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::nn::{BatchNorm2d, Builder, Init, Linear};

    pub(crate) fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("fpvnet-ckpt-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    pub(crate) fn model(seed: u64, hidden: usize) -> ParamStore {
        let store = ParamStore::new();
        let b = Builder::new(&store, Device::Cpu, seed);
        Linear::new(&b.pp("blocks").pp(0).pp("fc"), 4, hidden, true).unwrap();
        BatchNorm2d::new(&b.pp("bn"), 3).unwrap();
        b.buffer("index", Tensor::from_u32(vec![7, 8, 9], &[3], Device::Cpu).unwrap()).unwrap();
        store
    }

    fn bits(store: &ParamStore) -> Vec<(String, Vec<u32>)> {
        store
            .all()
            .iter()
            .map(|p| {
                let v = p.value();
                let b = match v.dtype() {
                    DType::F32 => v.to_vec_f32().unwrap().iter().map(|x| x.to_bits()).collect(),
                    DType::U32 => v.to_vec_u32().unwrap(),
                };
                (p.name().to_string(), b)
            })
            .collect()
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let dir = tmpdir("rt");
        let path = dir.join("model.safetensors");
        let a = model(1, 5);
        // Awkward values survive as bits: NaN payload, -0, subnormal, infinity.
        a.get("bn.running_mean").unwrap().set(Tensor::from_vec(vec![f32::from_bits(0x7fc0_1234), -0.0, 1e-45], &[3], Device::Cpu).unwrap()).unwrap();
        a.get("bn.running_var").unwrap().set(Tensor::from_vec(vec![f32::INFINITY, 3.0, 1.0], &[3], Device::Cpu).unwrap()).unwrap();
        let meta = CheckpointMeta { step: 1234, config: serde_json::json!({"hidden": 5, "name": "dit"}) };
        save_checkpoint(&path, &a, &meta).unwrap();
        let b = model(2, 5);
        assert_ne!(bits(&a), bits(&b));
        let got = load_checkpoint(&path, &b).unwrap();
        assert_eq!(got, meta);
        assert_eq!(bits(&a), bits(&b));
        assert!(b.get("blocks.0.fc.weight").unwrap().value().requires_grad(), "loaded weights stay trainable");
        assert!(!b.get("bn.running_var").unwrap().value().requires_grad());
        // No temporary files are left behind.
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left.len(), 1, "{left:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn mismatches_are_all_reported_and_nothing_changes() {
        let dir = tmpdir("mm");
        let path = dir.join("m.safetensors");
        save_checkpoint(&path, &model(1, 5), &CheckpointMeta::default()).unwrap();
        // Different hidden size (2 shape problems), an extra weight (missing), a u32 vs f32 buffer.
        let other = model(3, 6);
        let b = Builder::new(&other, Device::Cpu, 0);
        b.weight("head.weight", &[2], Init::Zeros).unwrap();
        let before = bits(&other);
        let err = load_checkpoint(&path, &other).unwrap_err();
        let msg = err.to_string();
        match &err {
            CheckpointError::Mismatch { problems, .. } => assert_eq!(problems.len(), 3, "{msg}"),
            e => panic!("expected a mismatch, got {e}"),
        }
        assert!(msg.contains("blocks.0.fc.weight: shape [5, 4] in file, model expects [6, 4]"), "{msg}");
        assert!(msg.contains("blocks.0.fc.bias") && msg.contains("head.weight: missing"), "{msg}");
        assert_eq!(before, bits(&other), "a failed load changes nothing");
        // A file holding more than the model: reported as unexpected; dtype mismatch reported too.
        let small = ParamStore::new();
        let sb = Builder::new(&small, Device::Cpu, 0);
        Linear::new(&sb.pp("blocks").pp(0).pp("fc"), 4, 5, true).unwrap();
        sb.weight("index", &[3], Init::Zeros).unwrap();
        let msg = load_checkpoint(&path, &small).unwrap_err().to_string();
        assert!(msg.contains("bn.running_mean: in the file but not in the model"), "{msg}");
        assert!(msg.contains("index: dtype U32 in file, model expects F32"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn truncated_and_garbage_files_are_errors() {
        let dir = tmpdir("bad");
        let path = dir.join("m.safetensors");
        let store = model(1, 5);
        save_checkpoint(&path, &store, &CheckpointMeta::default()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [0usize, 3, 8, 20, bytes.len() / 2, bytes.len() - 1] {
            let p = dir.join(format!("cut{cut}.safetensors"));
            std::fs::write(&p, &bytes[..cut]).unwrap();
            let e = load_checkpoint(&p, &store).unwrap_err();
            assert!(matches!(e, CheckpointError::Corrupt { .. }), "cut {cut}: {e}");
        }
        let p = dir.join("garbage.safetensors");
        let mut g = bytes.clone();
        g[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(&p, &g).unwrap();
        assert!(matches!(load_checkpoint(&p, &store), Err(CheckpointError::Corrupt { .. })));
        // A valid safetensors file without our format tag.
        let p = dir.join("foreign.safetensors");
        let v = TensorView::new(StDtype::F32, vec![1], &[0u8; 4]).unwrap();
        std::fs::write(&p, safetensors::tensor::serialize([("x", v)], None).unwrap()).unwrap();
        let msg = load_checkpoint(&p, &store).unwrap_err().to_string();
        assert!(msg.contains("format"), "{msg}");
        let e = load_checkpoint(&dir.join("nope.safetensors"), &store).unwrap_err();
        assert!(matches!(e, CheckpointError::Io { .. }), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn prefixed_weights_round_trip_without_the_prefix() {
        let dir = tmpdir("pre");
        let path = dir.join("enc.safetensors");
        let a = model(1, 5);
        save_prefixed(&path, &a, "blocks.0").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let (st, md) = parse_any(&path, &bytes).unwrap();
        let mut names = st.names();
        names.sort_unstable();
        assert_eq!(names, ["fc.bias", "fc.weight"]);
        assert_eq!(md.get("format").map(String::as_str), Some(WEIGHTS_FORMAT));
        // Only the entries under the prefix change; the rest of the store keeps its values.
        let b = model(2, 5);
        let bn_before = b.get("bn.weight").unwrap().value().to_vec_f32().unwrap();
        assert_eq!(load_prefixed(&path, &b, "blocks.0").unwrap(), 2);
        assert_eq!(bits(&a)[..2], bits(&b)[..2]);
        assert_eq!(b.get("bn.weight").unwrap().value().to_vec_f32().unwrap(), bn_before);
        // A prefix matches whole name components only, and a full checkpoint is not a weights file.
        assert!(save_prefixed(&dir.join("none.safetensors"), &a, "blocks.").is_err());
        let msg = load_prefixed(&path, &b, "bn").unwrap_err().to_string();
        assert!(msg.contains("fc.weight: in the file but not in the model") && msg.contains("running_mean: missing"), "{msg}");
        let full = dir.join("full.safetensors");
        save_checkpoint(&full, &a, &CheckpointMeta::default()).unwrap();
        let msg = load_prefixed(&full, &b, "blocks.0").unwrap_err().to_string();
        assert!(msg.contains(FORMAT) && msg.contains(WEIGHTS_FORMAT), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
