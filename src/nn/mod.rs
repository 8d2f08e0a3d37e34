//! Neural-network building blocks over the op set: named parameters ([`Param`], [`ParamStore`]),
//! seeded PyTorch-default initialisation ([`Builder`], [`Init`]), and layers.

mod init;
mod param;

pub use init::{Builder, Init, Rng};
pub use param::{Param, ParamStore};
