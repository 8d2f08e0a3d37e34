//! The policy network a config names (`model.architecture`): FPV-Net with its fusion variants, the
//! DP3 baseline or the BC-Transformer baseline. `fpv train`, `fpv eval`, run checkpoints and the
//! benches use this one type, so every model trains and evaluates through the same commands; the
//! diffusion models share one EDM recipe, the BC-Transformer has its GMM likelihood instead.

use super::bct::BcTransformer;
use super::config::{Architecture, Config};
use super::dp3::Dp3;
use super::fpvnet::FpvNet;
use super::observation::Observation;
use crate::diffusion::Edm;
use crate::nn::ParamStore;
use crate::{Device, Error, Result, Tensor};

/// A trainable, sampleable policy of any architecture.
pub enum Policy {
    /// FPV-Net or one of its fusion variants.
    FpvNet(FpvNet),
    /// The DP3 baseline.
    Dp3(Dp3),
    /// The BC-Transformer (GMM) baseline.
    BcTransformer(BcTransformer),
    /// Several FPV-Net runs of one interface, sampled as one policy (`fpv eval --ensemble`): every
    /// denoiser call averages the members' outputs ([`FpvNet::sample_ensemble`]). Built by
    /// [`Policy::ensemble`]; it only samples.
    Ensemble(Vec<FpvNet>),
}

impl Policy {
    /// Builds the network `cfg.model.architecture` names, on `device`, with seeded initialisation.
    pub fn new(cfg: &Config, device: Device) -> Result<Policy> {
        Ok(match cfg.model.architecture {
            Architecture::FpvNet => Policy::FpvNet(FpvNet::new(cfg, device)?),
            Architecture::Dp3 => Policy::Dp3(Dp3::new(cfg, device)?),
            Architecture::BcTransformer => Policy::BcTransformer(BcTransformer::new(cfg, device)?),
        })
    }

    /// An ensemble of FPV-Net policies (see [`Policy::Ensemble`]); one member gives back that
    /// member. An error naming the difference when a member is another architecture or its
    /// interface (`[model]`, `[diffusion]`) differs from the first's, or when guidance is set.
    pub fn ensemble(members: Vec<Policy>) -> Result<Policy> {
        let mut nets = Vec::with_capacity(members.len());
        for (i, p) in members.into_iter().enumerate() {
            let Policy::FpvNet(m) = p else {
                return Err(Error::invalid("ensemble", format!("member {i}: expected an FPV-Net run, found {:?}", p.cfg().model.architecture)));
            };
            if m.cfg.fpvnet.lang_guidance != 1.0 {
                return Err(Error::invalid("ensemble", format!("member {i}: expected no instruction guidance (lang_guidance 1), found {}", m.cfg.fpvnet.lang_guidance)));
            }
            if let Some(first) = nets.first() {
                let first: &FpvNet = first;
                if m.cfg.model != first.cfg.model {
                    return Err(Error::invalid("ensemble", format!("member {i}: its [model] section differs from member 0's: {:?} against {:?}", m.cfg.model, first.cfg.model)));
                }
                if m.cfg.diffusion != first.cfg.diffusion {
                    return Err(Error::invalid("ensemble", format!("member {i}: its [diffusion] section differs from member 0's: {:?} against {:?}", m.cfg.diffusion, first.cfg.diffusion)));
                }
            }
            nets.push(m);
        }
        match nets.len() {
            0 => Err(Error::invalid("ensemble", "expected at least one member, found none".to_string())),
            1 => Ok(Policy::FpvNet(nets.pop().unwrap())),
            _ => Ok(Policy::Ensemble(nets)),
        }
    }

    /// The configuration it was built from (an ensemble's first member's).
    pub fn cfg(&self) -> &Config {
        match self {
            Policy::FpvNet(m) => &m.cfg,
            Policy::Dp3(m) => &m.cfg,
            Policy::BcTransformer(m) => &m.cfg,
            Policy::Ensemble(ms) => &ms[0].cfg,
        }
    }

    /// All parameters and buffers, named (an ensemble's first member's).
    pub fn store(&self) -> &ParamStore {
        match self {
            Policy::FpvNet(m) => &m.store,
            Policy::Dp3(m) => &m.store,
            Policy::BcTransformer(m) => &m.store,
            Policy::Ensemble(ms) => &ms[0].store,
        }
    }

    /// The EDM parameters of a diffusion model; `None` for the BC-Transformer (no diffusion).
    pub fn edm(&self) -> Option<&Edm> {
        match self {
            Policy::FpvNet(m) => Some(m.edm()),
            Policy::Ensemble(ms) => Some(ms[0].edm()),
            Policy::Dp3(m) => Some(m.edm()),
            Policy::BcTransformer(_) => None,
        }
    }

    /// Frames of history one observation must carry (see [`Observation`]): `bct.context` for the
    /// BC-Transformer, 1 otherwise.
    pub fn context(&self) -> usize {
        match self {
            Policy::BcTransformer(m) => m.context(),
            _ => 1,
        }
    }

    /// Actions one [`Policy::sample`] call returns and a rollout executes before observing again:
    /// 1 for the BC-Transformer, the chunk length `model.horizon` for the diffusion models.
    pub fn actions_per_call(&self) -> usize {
        match self {
            Policy::BcTransformer(_) => 1,
            _ => self.cfg().model.horizon,
        }
    }

    /// The training loss. Diffusion models: the EDM loss of clean normalised action chunks
    /// `actions [B, H, A]` (`rng` draws the noise). BC-Transformer: the GMM negative
    /// log-likelihood of the per-frame normalised actions `actions [B, C, A]` (`rng` unused).
    pub fn loss<R: rand::Rng + ?Sized>(&self, obs: &Observation, actions: &Tensor, rng: &mut R) -> Result<Tensor> {
        match self {
            Policy::FpvNet(m) => m.loss(obs, actions, rng),
            Policy::Dp3(m) => m.loss(obs, actions, rng),
            Policy::BcTransformer(m) => m.loss(obs, actions),
            Policy::Ensemble(_) => Err(Error::invalid("ensemble", "an ensemble only samples; train its members one by one".to_string())),
        }
    }

    /// Normalised actions `[B, actions_per_call(), A]` (no autodiff): a chunk from the configured
    /// DDIM steps for the diffusion models, the deterministic next action for the BC-Transformer.
    pub fn sample<R: rand::Rng + ?Sized>(&self, obs: &Observation, rng: &mut R) -> Result<Tensor> {
        match self {
            Policy::FpvNet(m) => m.sample(obs, rng),
            Policy::Dp3(m) => m.sample(obs, rng),
            Policy::BcTransformer(m) => m.sample(obs),
            Policy::Ensemble(ms) => FpvNet::sample_ensemble(&ms.iter().collect::<Vec<_>>(), obs, rng),
        }
    }

    /// Classifier-free guidance weight on the instruction at sampling (`fpvnet.lang_guidance`;
    /// `fpv eval --lang-guidance`): FPV-Net only, and only for a model trained with
    /// `fpvnet.lang_dropout > 0` unless `w` is 1.
    pub fn set_lang_guidance(&mut self, w: f32) -> Result<()> {
        match self {
            Policy::FpvNet(m) => m.set_lang_guidance(w),
            Policy::Ensemble(_) if w == 1.0 => Ok(()),
            _ => Err(crate::Error::invalid("policy", format!("lang_guidance applies to FPV-Net only; this run's model is {:?}", self.cfg().model.architecture))),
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

impl From<BcTransformer> for Policy {
    fn from(m: BcTransformer) -> Policy {
        Policy::BcTransformer(m)
    }
}
