//! Neural-network building blocks over the op set: named parameters ([`Param`], [`ParamStore`]),
//! seeded PyTorch-default initialisation ([`Builder`], [`Init`]), and layers.

mod init;
mod layers;
mod param;

pub use init::{Builder, Init, Rng};
pub use layers::{sinusoidal_embedding, Activation, BatchNorm2d, Conv2d, Dropout, GroupNorm, LayerNorm, Linear, Mlp, RmsNorm};
pub use param::{Param, ParamStore};
