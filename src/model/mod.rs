//! FPV-Net and its comparison models: configs, encoders, fusion and the diffusion policy.

pub mod config;

pub use config::{CondVector, Config, ImageTokens, ModelConfig, PointEncoder as PointEncoderKind, Variant};
