//! FPV-Net and its comparison models: configs, encoders, fusion and the diffusion policy.

pub mod config;
pub mod fpvnet;
pub mod image;
pub mod point;

pub use config::{CondVector, Config, ImageTokens, ModelConfig, PointEncoder as PointEncoderKind, Variant};
pub use fpvnet::{CondHead, FpvNet, Observation};
