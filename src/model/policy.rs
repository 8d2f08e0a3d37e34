//! The policy network a config names (`model.architecture`): FPV-Net with its fusion variants, or
//! the DP3 baseline. `fpv train`, `fpv eval`, run checkpoints and the benches use this one type,
//! so every model trains and evaluates through the same commands and the same EDM recipe.

use super::config::{Architecture, Config};
use super::dp3::Dp3;
use super::fpvnet::{FpvNet, Observation};
use crate::diffusion::Edm;
use crate::nn::ParamStore;
use crate::{Device, Result, Tensor};

/// A trainable, sampleable policy of either architecture.
pub enum Policy {
    /// FPV-Net or one of its fusion variants.
    FpvNet(FpvNet),
    /// The DP3 baseline.
    Dp3(Dp3),
}

impl Policy {
    /// Builds the network `cfg.model.architecture` names, on `device`, with seeded initialisation.
    pub fn new(cfg: &Config, device: Device) -> Result<Policy> {
        Ok(match cfg.model.architecture {
            Architecture::FpvNet => Policy::FpvNet(FpvNet::new(cfg, device)?),
            Architecture::Dp3 => Policy::Dp3(Dp3::new(cfg, device)?),
        })
    }

    /// The configuration it was built from.
    pub fn cfg(&self) -> &Config {
        match self {
            Policy::FpvNet(m) => &m.cfg,
            Policy::Dp3(m) => &m.cfg,
        }
    }

    /// All parameters and buffers, named.
    pub fn store(&self) -> &ParamStore {
        match self {
            Policy::FpvNet(m) => &m.store,
            Policy::Dp3(m) => &m.store,
        }
    }

    /// The EDM parameters the network was configured with.
    pub fn edm(&self) -> &Edm {
        match self {
            Policy::FpvNet(m) => m.edm(),
            Policy::Dp3(m) => m.edm(),
        }
    }

    /// The EDM training loss of clean normalised action chunks `actions [B, H, A]`.
    pub fn loss<R: rand::Rng + ?Sized>(&self, obs: &Observation, actions: &Tensor, rng: &mut R) -> Result<Tensor> {
        match self {
            Policy::FpvNet(m) => m.loss(obs, actions, rng),
            Policy::Dp3(m) => m.loss(obs, actions, rng),
        }
    }

    /// Samples normalised action chunks `[B, H, A]` with the configured DDIM steps (no autodiff).
    pub fn sample<R: rand::Rng + ?Sized>(&self, obs: &Observation, rng: &mut R) -> Result<Tensor> {
        match self {
            Policy::FpvNet(m) => m.sample(obs, rng),
            Policy::Dp3(m) => m.sample(obs, rng),
        }
    }
}

impl From<FpvNet> for Policy {
    fn from(m: FpvNet) -> Policy {
        Policy::FpvNet(m)
    }
}

impl From<Dp3> for Policy {
    fn from(m: Dp3) -> Policy {
        Policy::Dp3(m)
    }
}
