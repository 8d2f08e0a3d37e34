//! AdamW with decoupled weight decay and bias correction (PyTorch `torch.optim.AdamW`).

use crate::autograd::{no_grad, Gradients};
use crate::nn::Param;
use crate::ops::adamw::{adamw_step, AdamWStep};
use crate::{Error, Result, Tensor};
use serde::{Deserialize, Serialize};

/// AdamW hyper-parameters; the defaults are the paper's (lr 1e-4, weight decay 0.05) with
/// PyTorch's betas and eps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    /// Learning rate (a schedule may override it per step).
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Denominator epsilon.
    pub eps: f32,
    /// Decoupled weight decay.
    pub weight_decay: f32,
    /// Skip weight decay for 0-D/1-D weights (biases, norm scales), as many transformer recipes
    /// do; `false` decays everything, as `torch.optim.AdamW` over one parameter group does.
    pub no_decay_for_vectors: bool,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.05, no_decay_for_vectors: false }
    }
}

/// One parameter's optimiser state: moments and its own step count (as PyTorch keeps per
/// parameter, so a parameter without a gradient on some step is not advanced).
#[derive(Clone, Debug)]
pub struct AdamWState {
    /// First moment.
    pub m: Tensor,
    /// Second moment.
    pub v: Tensor,
    /// Steps taken on this parameter.
    pub step: u64,
}

/// The AdamW optimiser over a fixed list of parameters.
pub struct AdamW {
    params: Vec<Param>,
    cfg: AdamWConfig,
    state: Vec<Option<AdamWState>>,
    steps: u64,
}

impl AdamW {
    /// An optimiser over `params` (typically `store.trainable()`).
    pub fn new(params: Vec<Param>, cfg: AdamWConfig) -> AdamW {
        let n = params.len();
        AdamW { params, cfg, state: vec![None; n], steps: 0 }
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// Sets the learning rate used by later steps (schedules call this).
    pub fn set_lr(&mut self, lr: f32) {
        self.cfg.lr = lr;
    }

    /// The parameters, in order.
    pub fn params(&self) -> &[Param] {
        &self.params
    }

    /// Number of `step` calls so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update of every trainable parameter that has a gradient in `grads`.
    pub fn step(&mut self, grads: &Gradients) -> Result<()> {
        self.step_scaled(grads, None)
    }

    /// One update with every gradient multiplied by `scale` (a one-element tensor on the
    /// parameters' device, e.g. [`clip_factor`](super::clip_factor)), read on the device.
    pub fn step_scaled(&mut self, grads: &Gradients, scale: Option<&Tensor>) -> Result<()> {
        self.steps += 1;
        no_grad(|| {
            for (p, st) in self.params.iter().zip(self.state.iter_mut()) {
                if !p.is_trainable() {
                    continue;
                }
                let value = p.value();
                let Some(g) = grads.get(&value) else { continue };
                let s = match st.take() {
                    Some(s) => s,
                    None => AdamWState {
                        m: Tensor::zeros(value.shape(), value.device())?,
                        v: Tensor::zeros(value.shape(), value.device())?,
                        step: 0,
                    },
                };
                let t = s.step + 1;
                let wd = if self.cfg.no_decay_for_vectors && value.rank() <= 1 { 0.0 } else { self.cfg.weight_decay };
                let h = AdamWStep::new(self.cfg.lr, self.cfg.beta1, self.cfg.beta2, self.cfg.eps, wd, t);
                let sc = match scale {
                    Some(s) if s.device() != value.device() => Some(s.to_device(value.device())?),
                    Some(s) => Some(s.clone()),
                    None => None,
                };
                let (np, m, v) = adamw_step(&value, g, &s.m, &s.v, sc.as_ref(), &h)?;
                p.set(np)?;
                *st = Some(AdamWState { m, v, step: t });
            }
            Ok(())
        })
    }

    /// The state of parameter `i` (`None` before its first update).
    pub fn state(&self, i: usize) -> Option<&AdamWState> {
        self.state.get(i).and_then(|s| s.as_ref())
    }

    /// Replaces the state of every parameter (checkpoint loading); `states[i]` belongs to
    /// `params()[i]` and must match its shape and device.
    pub fn load_state(&mut self, states: Vec<Option<AdamWState>>, steps: u64) -> Result<()> {
        if states.len() != self.params.len() {
            return Err(Error::invalid("AdamW::load_state", format!("{} states for {} parameters", states.len(), self.params.len())));
        }
        for (p, s) in self.params.iter().zip(&states) {
            if let Some(s) = s {
                let shape = p.shape();
                if s.m.shape() != shape.as_slice() || s.v.shape() != shape.as_slice() {
                    return Err(Error::shape(
                        "AdamW::load_state",
                        format!("{}: moments {:?}/{:?} vs parameter {shape:?}", p.name(), s.m.shape(), s.v.shape()),
                    ));
                }
            }
        }
        self.state = states
            .into_iter()
            .zip(&self.params)
            .map(|(s, p)| -> Result<Option<AdamWState>> {
                Ok(match s {
                    Some(s) => Some(AdamWState { m: s.m.to_device(p.device())?, v: s.v.to_device(p.device())?, step: s.step }),
                    None => None,
                })
            })
            .collect::<Result<_>>()?;
        self.steps = steps;
        Ok(())
    }
}
