//! Reading a text model's tensors from a safetensors file, with errors that name the file and
//! the tensor.

use super::TextError;
use crate::{Device, Tensor};
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The float tensors of one safetensors file, converted to f32 on the host.
pub struct WeightFile {
    path: PathBuf,
    prefix: String,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    fingerprint: u64,
}

/// f16 bits to f32 (subnormals, infinities and NaN included).
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: value = m * 2^-24.
            let v = m as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 112) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// FNV-1a, for a cheap fingerprint of a model file (its header and first bytes).
fn fnv1a(h: u64, bytes: &[u8]) -> u64 {
    bytes.iter().fold(h, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

impl WeightFile {
    /// Reads every F32/F16/BF16 tensor of `path` (integer tensors such as `position_ids` are
    /// skipped).
    pub fn open(path: &Path) -> Result<WeightFile, TextError> {
        if !path.is_file() {
            return Err(TextError::MissingFile {
                path: path.to_path_buf(),
                hint: "expected the model's weights as safetensors".into(),
            });
        }
        let bytes = std::fs::read(path).map_err(|source| TextError::Io { path: path.to_path_buf(), source })?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| TextError::Format { file: path.to_path_buf(), detail: format!("not a safetensors file: {e}") })?;
        let head = bytes.len().min(1 << 16);
        let fingerprint = fnv1a(fnv1a(0xcbf2_9ce4_8422_2325, &bytes[..head]), &(bytes.len() as u64).to_le_bytes());
        let mut tensors = HashMap::new();
        for (name, view) in st.iter() {
            let data = view.data();
            let v: Vec<f32> = match view.dtype() {
                Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
                Dtype::F16 => data.chunks_exact(2).map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect(),
                Dtype::BF16 => {
                    data.chunks_exact(2).map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16)).collect()
                }
                _ => continue,
            };
            tensors.insert(name.to_string(), (view.shape().to_vec(), v));
        }
        Ok(WeightFile { path: path.to_path_buf(), prefix: String::new(), tensors, fingerprint })
    }

    /// The file this was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A hash of the file's header and first 64 KiB, to key on-disk caches by model.
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }

    /// Picks the first of `prefixes` under which `probe` exists (checkpoints saved from a
    /// wrapper model prefix every name, e.g. `bert.` or `text_model.`); an error naming the file
    /// and the tensor when none does.
    pub fn detect_prefix(&mut self, probe: &str, prefixes: &[&str]) -> Result<(), TextError> {
        match prefixes.iter().find(|p| self.tensors.contains_key(&format!("{p}{probe}"))) {
            Some(p) => {
                self.prefix = p.to_string();
                Ok(())
            }
            None => Err(TextError::MissingTensor {
                file: self.path.clone(),
                name: probe.to_string(),
                hint: format!(
                    "looked under the prefixes {prefixes:?}; the file has {} float tensors, e.g. {:?}",
                    self.tensors.len(),
                    self.tensors.keys().min()
                ),
            }),
        }
    }

    /// Whether `name` (under the detected prefix) exists.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(&format!("{}{name}", self.prefix))
    }

    /// The shape of `name`, if present.
    pub fn shape_of(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(&format!("{}{name}", self.prefix)).map(|(s, _)| s.as_slice())
    }

    /// Removes and returns tensor `name`'s data, checking its shape.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, TextError> {
        let full = format!("{}{name}", self.prefix);
        let (found, data) = self.tensors.remove(&full).ok_or_else(|| TextError::MissingTensor {
            file: self.path.clone(),
            name: full.clone(),
            hint: "the checkpoint does not match the expected architecture".into(),
        })?;
        if found != shape {
            return Err(TextError::BadTensor {
                file: self.path.clone(),
                name: full,
                detail: format!("expected shape {shape:?}, found {found:?}"),
            });
        }
        Ok(data)
    }

    /// Tensor `name` with `shape`, on `device`.
    pub fn tensor(&mut self, name: &str, shape: &[usize], device: Device) -> Result<Tensor, TextError> {
        let data = self.take(name, shape)?;
        Ok(Tensor::from_vec(data, shape, device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::f16_to_f32;

    #[test]
    fn f16_conversion_of_known_values() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
        assert_eq!(f16_to_f32(0x0001), 5.960_464_5e-8);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert!(f16_to_f32(0x7c00).is_infinite());
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x8000).to_bits(), 0x8000_0000);
    }
}
