//! Seeded initialisation: a small deterministic RNG and PyTorch's default initialisers, plus the
//! [`Builder`] modules are constructed with (a name prefix, a device, a shared RNG, the store).

use super::param::{Param, ParamStore};
use crate::{Device, Result, Tensor};
use std::sync::{Arc, Mutex};

/// SplitMix64: tiny, seedable, good enough for initialisation and dropout masks.
#[derive(Clone, Debug)]
pub struct Rng {
    state: u64,
}

impl Rng {
    /// A generator for `seed` (the same seed gives the same stream on every platform).
    pub fn new(seed: u64) -> Rng {
        Rng::from_state(seed ^ 0x853C_49E6_748F_EA9B)
    }
    /// A generator whose SplitMix64 state is `state` (how `sim::rng::Rng` seeds its own streams).
    pub fn from_state(state: u64) -> Rng {
        Rng { state }
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1) with 24 random bits.
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in [lo, hi).
    pub fn uniform_in(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform()
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
    /// `n` values uniform in [lo, hi).
    pub fn uniform_vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform_in(lo, hi)).collect()
    }
    /// `n` values from N(0, std^2).
    pub fn normal_vec(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n).map(|_| std * self.normal()).collect()
    }
}

/// How a new weight is filled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// All zeros (AdaLN-Zero modulation, biases of zero-initialised layers).
    Zeros,
    /// All ones (norm scales).
    Ones,
    /// A constant.
    Const(f32),
    /// U(-bound, bound).
    Uniform(f32),
    /// N(0, std^2).
    Normal(f32),
    /// PyTorch's default for Linear/Conv weights: kaiming_uniform(a = sqrt 5), i.e.
    /// U(-b, b) with b = sqrt(6 / ((1 + a^2) fan_in)) = 1 / sqrt(fan_in).
    KaimingUniform {
        /// Inputs per output (in_features, or C * kh * kw).
        fan_in: usize,
    },
    /// PyTorch's default Linear/Conv bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    FanInUniform {
        /// Inputs per output.
        fan_in: usize,
    },
}

impl Init {
    /// `n` values drawn from this initialiser.
    pub fn sample(self, n: usize, rng: &mut Rng) -> Vec<f32> {
        match self {
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Const(c) => vec![c; n],
            Init::Uniform(b) => rng.uniform_vec(n, -b, b),
            Init::Normal(s) => rng.normal_vec(n, s),
            Init::KaimingUniform { fan_in } => {
                let a = 5f32.sqrt();
                let gain = (2.0 / (1.0 + a * a)).sqrt();
                let bound = gain * (3.0 / fan_in.max(1) as f32).sqrt();
                rng.uniform_vec(n, -bound, bound)
            }
            Init::FanInUniform { fan_in } => {
                let b = 1.0 / (fan_in.max(1) as f32).sqrt();
                rng.uniform_vec(n, -b, b)
            }
        }
    }
}

/// What modules are built with: the store they register in, their name prefix, the device and
/// a shared seeded RNG. `b.pp("blocks").pp(3)` names the next weights `blocks.3.<name>`.
#[derive(Clone)]
pub struct Builder {
    store: ParamStore,
    prefix: String,
    device: Device,
    rng: Arc<Mutex<Rng>>,
}

impl Builder {
    /// A root builder registering into `store`, creating tensors on `device`, seeded with `seed`.
    pub fn new(store: &ParamStore, device: Device, seed: u64) -> Builder {
        Builder { store: store.clone(), prefix: String::new(), device, rng: Arc::new(Mutex::new(Rng::new(seed))) }
    }

    /// A child builder one name level down (shares store and RNG).
    pub fn pp(&self, name: impl std::fmt::Display) -> Builder {
        let name = name.to_string();
        let prefix = if self.prefix.is_empty() { name } else { format!("{}.{name}", self.prefix) };
        Builder { prefix, ..self.clone() }
    }

    /// The full name of `name` under this prefix.
    pub fn name(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The device new tensors go to.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The store.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// Runs `f` with the shared RNG (dropout seeds, custom init).
    pub fn with_rng<R>(&self, f: impl FnOnce(&mut Rng) -> R) -> R {
        f(&mut self.rng.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// A new trainable weight `name` of `shape` filled by `init`.
    pub fn weight(&self, name: &str, shape: &[usize], init: Init) -> Result<Param> {
        let n = shape.iter().product();
        let data = self.with_rng(|r| init.sample(n, r));
        let t = Tensor::from_vec(data, shape, self.device)?;
        self.store.add(Param::new(self.name(name), t))
    }

    /// A new buffer `name` holding `value` (moved to the builder's device).
    pub fn buffer(&self, name: &str, value: Tensor) -> Result<Param> {
        self.store.add(Param::buffer(self.name(name), value.to_device(self.device)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_deterministic_and_inits_have_pytorch_bounds() {
        let (mut a, mut b) = (Rng::new(3), Rng::new(3));
        assert_eq!(a.next_u64(), b.next_u64());
        let v = Init::KaimingUniform { fan_in: 64 }.sample(10_000, &mut a);
        let bound = 1.0 / 8.0;
        assert!(v.iter().all(|x| x.abs() <= bound));
        assert!(v.iter().cloned().fold(0.0f32, f32::max) > 0.95 * bound);
        let n = Init::Normal(2.0).sample(20_000, &mut a);
        let mean = n.iter().sum::<f32>() / n.len() as f32;
        let var = n.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / n.len() as f32;
        assert!(mean.abs() < 0.05 && (var.sqrt() - 2.0).abs() < 0.05, "mean {mean} std {}", var.sqrt());
    }

    #[test]
    fn builder_names_and_freezing() {
        let store = ParamStore::new();
        let b = Builder::new(&store, Device::Cpu, 0);
        let w = b.pp("blocks").pp(3).pp("attn").weight("weight", &[2, 2], Init::Ones).unwrap();
        assert_eq!(w.name(), "blocks.3.attn.weight");
        assert!(b.pp("blocks").pp(3).pp("attn").weight("weight", &[1], Init::Ones).is_err(), "duplicate name");
        b.pp("blocks").pp(30).weight("w", &[1], Init::Zeros).unwrap();
        assert_eq!(store.freeze("blocks.3"), 1, "blocks.30 is not under blocks.3");
        assert!(!w.is_trainable() && !w.value().requires_grad());
        assert_eq!(store.trainable().len(), 1);
        w.set(Tensor::zeros(&[2, 2], Device::Cpu).unwrap()).unwrap();
        assert!(!w.value().requires_grad(), "frozen stays frozen across set");
        assert!(w.set(Tensor::zeros(&[3], Device::Cpu).unwrap()).is_err());
        store.unfreeze("");
        assert!(w.value().requires_grad());
    }
}
