//! EDM diffusion for action chunks (Karras et al. 2022, as the BESO/MDT framework configures it):
//! preconditioning, the training-sigma distribution and loss ([`edm`]), and the exponential sigma
//! schedule with the first-order DDIM sampler ([`sampler`]).
//!
//! Everything works on [`Tensor`]s, so it runs on either device, and is generic over the network
//! `F(c_in x, c_noise)` as a closure, so the policy plugs in without this module knowing it.
//! Randomness comes from a caller-supplied seeded [`rand::Rng`].
//!
//! [`Tensor`]: crate::Tensor

pub mod edm;
pub mod sampler;

pub use edm::{Edm, LossWeighting, Precond};
pub use sampler::{ddim_sample, ddim_step, exponential_schedule, sample};

use crate::{Device, Result, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;

/// Standard-normal noise of `shape` on `device`, drawn on the host from `rng` (so a seed fixes it
/// on both devices).
pub fn randn<R: Rng + ?Sized>(rng: &mut R, shape: &[usize], device: Device) -> Result<Tensor> {
    let n = crate::tensor::numel(shape);
    let v: Vec<f32> = (0..n).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    Tensor::from_vec(v, shape, device)
}
