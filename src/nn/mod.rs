//! Neural-network building blocks over the op set: named parameters ([`Param`], [`ParamStore`]),
//! seeded PyTorch-default initialisation ([`Builder`], [`Init`]), and layers.

pub mod checkpoint;
mod init;
mod layers;
mod param;
mod transformer;

pub use checkpoint::{load_checkpoint, save_checkpoint, CheckpointError, CheckpointMeta};
pub use init::{Builder, Init, Rng};
pub use layers::{conv1d, Conv1d};
pub use layers::{sinusoidal_embedding, Activation, BatchNorm2d, Conv2d, Dropout, GroupNorm, LayerNorm, Linear, Mlp, RmsNorm};
pub use param::{Param, ParamStore};
pub use transformer::{DitBlock, Embedding, MultiHeadAttention, TransformerBlock};
