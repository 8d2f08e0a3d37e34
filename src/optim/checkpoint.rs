//! The optimiser companion file of a checkpoint (`model.optim.safetensors`): the AdamW moments
//! and step counts, and the EMA shadows. It lives here, above `nn`, because it needs the
//! optimiser's types; the safetensors plumbing comes from [`crate::nn::checkpoint`].

use super::{AdamW, AdamWState, Ema};
use crate::nn::checkpoint::{dtype_name, from_view, parse, read_file, safetensors_bytes, CheckpointError, CkptResult};
use crate::Device;
use safetensors::tensor::Dtype as StDtype;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The `format` of optimiser companion files.
pub const OPTIM_FORMAT: &str = "fpvnet-optimizer-1";

/// The optimiser companion file of a checkpoint: `model.safetensors` -> `model.optim.safetensors`.
pub fn optimizer_path(path: &Path) -> PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!("{stem}.optim.safetensors"))
}

/// Saves the AdamW state (moments `adamw.m.<name>`, `adamw.v.<name>`, per-parameter step counts
/// and hyper-parameters in the metadata) and, when given, the EMA shadows (`ema.<name>`).
pub fn save_optimizer(path: &Path, opt: &AdamW, ema: Option<&Ema>) -> CkptResult<()> {
    let bytes = optimizer_bytes(path, opt, ema)?;
    crate::fsio::atomic_write(path, &bytes).map_err(|source| CheckpointError::Io { path: path.to_path_buf(), source })
}

/// The bytes [`save_optimizer`] would write; `path` only names the file in errors.
pub fn optimizer_bytes(path: &Path, opt: &AdamW, ema: Option<&Ema>) -> CkptResult<Vec<u8>> {
    let mut tensors = Vec::new();
    let mut steps = BTreeMap::new();
    for (i, p) in opt.params().iter().enumerate() {
        if let Some(s) = opt.state(i) {
            tensors.push((format!("adamw.m.{}", p.name()), s.m.clone()));
            tensors.push((format!("adamw.v.{}", p.name()), s.v.clone()));
            steps.insert(p.name().to_string(), s.step);
        }
    }
    if let Some(e) = ema {
        for (n, t) in e.tensors() {
            tensors.push((format!("ema.{n}"), t));
        }
    }
    let mut md = HashMap::new();
    md.insert("format".to_string(), OPTIM_FORMAT.to_string());
    md.insert("steps".to_string(), opt.steps().to_string());
    md.insert("param_steps".to_string(), serde_json::to_string(&steps).expect("a map serialises"));
    md.insert("adamw".to_string(), serde_json::to_string(opt.config()).expect("config serialises"));
    if let Some(e) = ema {
        md.insert("ema_decay".to_string(), e.decay().to_string());
    }
    safetensors_bytes(path, tensors, md)
}

/// Loads a file written by [`save_optimizer`] into `opt` (and `ema`): checks that every state
/// tensor belongs to one of `opt`'s parameters with its shape, and that the EMA has every
/// weight, reporting all problems at once; nothing is changed on error. The learning rate and
/// other hyper-parameters of `opt` are kept (the saved ones are informational).
pub fn load_optimizer(path: &Path, opt: &mut AdamW, ema: Option<&mut Ema>) -> CkptResult<()> {
    let bytes = read_file(path)?;
    let (st, md) = parse(path, &bytes, OPTIM_FORMAT)?;
    let corrupt = |detail: String| CheckpointError::Corrupt { path: path.to_path_buf(), detail };
    let steps: u64 = md.get("steps").map(|s| s.parse()).transpose().map_err(|e| corrupt(format!("steps: {e}")))?.unwrap_or(0);
    let param_steps: BTreeMap<String, u64> = match md.get("param_steps") {
        Some(s) => serde_json::from_str(s).map_err(|e| corrupt(format!("param_steps: {e}")))?,
        None => BTreeMap::new(),
    };
    let mut problems = Vec::new();
    let mut used = std::collections::HashSet::new();
    let mut states = Vec::with_capacity(opt.params().len());
    for p in opt.params() {
        let (mn, vn) = (format!("adamw.m.{}", p.name()), format!("adamw.v.{}", p.name()));
        match (st.tensor(&mn), st.tensor(&vn), param_steps.get(p.name())) {
            (Ok(m), Ok(v), Some(&step)) => {
                used.insert(mn.clone());
                used.insert(vn.clone());
                let shape = p.shape();
                let mut ok = true;
                for (n, t) in [(&mn, &m), (&vn, &v)] {
                    if t.shape() != shape.as_slice() || t.dtype() != StDtype::F32 {
                        problems.push(format!("{n}: {} {:?} in file, parameter is F32 {shape:?}", dtype_name(t.dtype()), t.shape()));
                        ok = false;
                    }
                }
                states.push(if ok { Some((m, v, step)) } else { None });
            }
            (Err(_), Err(_), None) => states.push(None),
            _ => {
                problems.push(format!("{}: incomplete AdamW state (needs {mn}, {vn} and a step count)", p.name()));
                states.push(None);
            }
        }
    }
    let mut ema_loaded = Vec::new();
    if let Some(e) = ema.as_deref() {
        for (n, t) in e.tensors() {
            let key = format!("ema.{n}");
            match st.tensor(&key) {
                Ok(v) if v.shape() == t.shape() && v.dtype() == StDtype::F32 => {
                    used.insert(key);
                    ema_loaded.push((n, v));
                }
                Ok(v) => {
                    used.insert(key.clone());
                    problems.push(format!("{key}: {} {:?} in file, EMA expects F32 {:?}", dtype_name(v.dtype()), v.shape(), t.shape()));
                }
                Err(_) => problems.push(format!("{key}: missing from the file")),
            }
        }
    }
    let mut extra: Vec<&str> = st.names().into_iter().filter(|n| !used.contains(*n)).collect();
    extra.sort_unstable();
    for n in extra {
        if !(ema.is_none() && n.starts_with("ema.")) {
            problems.push(format!("{n}: in the file but not in the optimiser"));
        }
    }
    if !problems.is_empty() {
        return Err(CheckpointError::Mismatch { path: path.to_path_buf(), problems });
    }
    let mut new_states = Vec::with_capacity(states.len());
    for (p, s) in opt.params().iter().zip(states) {
        new_states.push(match s {
            Some((m, v, step)) => Some(AdamWState { m: from_view(&m, p.device())?, v: from_view(&v, p.device())?, step }),
            None => None,
        });
    }
    let mut ema_tensors = Vec::with_capacity(ema_loaded.len());
    for (n, v) in &ema_loaded {
        ema_tensors.push((n.clone(), from_view(v, Device::Cpu)?));
    }
    opt.load_state(new_states, steps)?;
    if let Some(e) = ema {
        for (n, t) in ema_tensors {
            e.set(&n, t)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::checkpoint::tests::{model, tmpdir};
    use crate::optim::AdamWConfig;
    use crate::Tensor;

    #[test]
    fn optimizer_state_round_trips() {
        let dir = tmpdir("opt");
        let path = optimizer_path(&dir.join("model.safetensors"));
        assert!(path.ends_with("model.optim.safetensors"));
        let store = model(1, 5);
        let mut opt = AdamW::new(store.trainable(), AdamWConfig::default());
        let mut ema = Ema::new(&store.trainable(), 0.995);
        let mut g = crate::autograd::Gradients::new();
        for p in store.trainable() {
            g.insert(&p.value(), Tensor::full(&p.shape(), 0.5, Device::Cpu).unwrap());
        }
        opt.step(&g).unwrap();
        ema.update().unwrap();
        save_optimizer(&path, &opt, Some(&ema)).unwrap();
        let mut opt2 = AdamW::new(store.trainable(), AdamWConfig::default());
        let mut ema2 = Ema::new(&store.trainable(), 0.995);
        load_optimizer(&path, &mut opt2, Some(&mut ema2)).unwrap();
        assert_eq!(opt2.steps(), 1);
        for i in 0..opt.params().len() {
            let (a, b) = (opt.state(i).unwrap(), opt2.state(i).unwrap());
            assert_eq!(a.step, b.step);
            assert_eq!(a.m.to_vec_f32().unwrap(), b.m.to_vec_f32().unwrap());
            assert_eq!(a.v.to_vec_f32().unwrap(), b.v.to_vec_f32().unwrap());
        }
        for ((n, a), (_, b)) in ema.tensors().iter().zip(ema2.tensors()) {
            assert_eq!(a.to_vec_f32().unwrap(), b.to_vec_f32().unwrap(), "{n}");
        }
        // An optimiser over a different model is a mismatch.
        let other = model(1, 6);
        let mut opt3 = AdamW::new(other.trainable(), AdamWConfig::default());
        let msg = load_optimizer(&path, &mut opt3, None).unwrap_err().to_string();
        assert!(msg.contains("adamw.m.blocks.0.fc.weight"), "{msg}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
