//! Exponential moving average of the parameters (the weights evaluated at test time).

use crate::autograd::no_grad;
use crate::nn::Param;
use crate::ops::adamw::ema_update;
use crate::{Result, Tensor};

/// shadow <- shadow + (1 - decay) (p - shadow) after each optimiser step, for every weight
/// (buffers excluded); decay 0.995 by the paper.
pub struct Ema {
    decay: f32,
    entries: Vec<(Param, Tensor)>,
}

impl Ema {
    /// Starts the average at the current values of `params` (buffers are skipped).
    pub fn new(params: &[Param], decay: f32) -> Ema {
        let entries = params.iter().filter(|p| !p.is_buffer()).map(|p| (p.clone(), p.value().detach())).collect();
        Ema { decay, entries }
    }

    /// The decay.
    pub fn decay(&self) -> f32 {
        self.decay
    }

    /// Moves every shadow toward its parameter's current value (on the parameter's device).
    pub fn update(&mut self) -> Result<()> {
        no_grad(|| {
            for (p, s) in self.entries.iter_mut() {
                let v = p.value();
                let sh = if s.device() != v.device() { s.to_device(v.device())? } else { s.clone() };
                *s = ema_update(&sh, &v, self.decay)?;
            }
            Ok(())
        })
    }

    /// (parameter name, averaged tensor) pairs, in parameter order (for checkpoints).
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        self.entries.iter().map(|(p, s)| (p.name().to_string(), s.clone())).collect()
    }

    /// The averaged tensor of the parameter named `name`.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.entries.iter().find(|(p, _)| p.name() == name).map(|(_, s)| s)
    }

    /// Replaces the shadow of `name` (checkpoint loading); errors on an unknown name or shape.
    pub fn set(&mut self, name: &str, t: Tensor) -> Result<()> {
        match self.entries.iter_mut().find(|(p, _)| p.name() == name) {
            Some((p, s)) => {
                if t.shape() != s.shape() {
                    return Err(crate::Error::shape("Ema::set", format!("{name}: expected {:?}, found {:?}", s.shape(), t.shape())));
                }
                *s = t.to_device(p.device())?;
                Ok(())
            }
            None => Err(crate::Error::invalid("Ema::set", format!("no parameter named {name:?}"))),
        }
    }

    /// Swaps the averaged values into the parameters and the live values into the shadows: call
    /// once to evaluate with the EMA weights, again to resume training.
    pub fn swap(&mut self) -> Result<()> {
        for (p, s) in self.entries.iter_mut() {
            let live = p.value().detach();
            p.set(s.clone())?;
            *s = live;
        }
        Ok(())
    }
}
