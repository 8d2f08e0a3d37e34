//! Gradient clipping by global norm (PyTorch `clip_grad_norm_`), computed on the device.

use crate::autograd::{no_grad, sum_to_shape, Gradients};
use crate::nn::Param;
use crate::ops::elementwise as ew;
use crate::{Error, Result, Tensor};

/// sqrt of the sum of squares of every gradient of `params` present in `grads`, as a
/// one-element tensor on their device (`None` when no parameter has a gradient).
pub fn global_grad_norm(grads: &Gradients, params: &[Param]) -> Result<Option<Tensor>> {
    no_grad(|| {
        let mut total: Option<Tensor> = None;
        for p in params {
            let Some(g) = grads.get(&p.value()) else { continue };
            let sq = sum_to_shape(&ew::square(g)?, &[1])?;
            total = Some(match total {
                None => sq,
                Some(t) => {
                    if t.device() != sq.device() {
                        return Err(Error::Device {
                            op: "global_grad_norm",
                            detail: format!("gradients on {:?} and {:?}", t.device(), sq.device()),
                        });
                    }
                    ew::add(&t, &sq)?
                }
            });
        }
        total.map(|t| ew::sqrt(&t)).transpose()
    })
}

/// min(1, max_norm / (norm + 1e-6)) as a one-element tensor (PyTorch's clip coefficient).
pub fn clip_factor(norm: &Tensor, max_norm: f32) -> Result<Tensor> {
    no_grad(|| ew::clamp(&ew::mul_scalar(&ew::unary(&ew::add_scalar(norm, 1e-6)?, ew::Unary::Recip)?, max_norm)?, 0.0, 1.0))
}

/// Scales every gradient of `params` so their global norm is at most `max_norm`; returns the
/// norm before clipping (a one-element device tensor; `.item()` reads it, syncing). Multiplies
/// each gradient on the device; [`AdamW::step_scaled`](super::AdamW::step_scaled) with
/// [`clip_factor`] does the same without rewriting the gradients.
pub fn clip_grad_norm(grads: &mut Gradients, params: &[Param], max_norm: f32) -> Result<Option<Tensor>> {
    let Some(norm) = global_grad_norm(grads, params)? else { return Ok(None) };
    let f = clip_factor(&norm, max_norm)?;
    no_grad(|| -> Result<()> {
        for p in params {
            let v = p.value();
            if let Some(g) = grads.get(&v) {
                let scaled = ew::mul(g, &f)?;
                grads.insert(&v, scaled);
            }
        }
        Ok(())
    })?;
    Ok(Some(norm))
}
