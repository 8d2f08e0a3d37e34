//! FPV-Net and its comparison models: configs, encoders, fusion and the diffusion policy.

pub mod agent;
pub mod bct;
pub mod config;
pub mod dp3;
pub mod fpvnet;
pub mod image;
pub mod observation;
pub mod point;
pub mod sugar;
pub mod policy;

pub use config::{CondVector, Config, ImageTokens, ModelConfig, PointEncoder as PointEncoderKind, Variant};
pub use fpvnet::{CondHead, FpvNet};
pub use observation::{Frame, History, Observation};
pub use bct::BcTransformer;
pub use config::{Architecture, BctConfig, Dp3Config, FpvNetConfig};
pub use dp3::Dp3;
pub use policy::Policy;
