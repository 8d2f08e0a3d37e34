//! fpvnet: FPV-Net (fusing point cloud and visual representations for imitation learning) in Rust.
//!
//! The compute core (`tensor`, `backend`, `ops`, `autograd`) runs on a CPU backend and on a wgpu
//! backend with hand-written WGSL kernels; everything else is built on it. See DESIGN.md.

pub mod autograd;
pub mod backend;
pub mod data;
pub mod eval;
pub mod fsio;
pub mod nn;
pub mod diffusion;
pub mod model;
pub mod ops;
pub mod optim;
pub mod plot;
pub mod sim;
pub mod tensor;
#[cfg(any(test, feature = "testutil"))]
pub mod testutil;
pub mod text;
pub mod train;
pub mod study;

pub use tensor::{DType, Device, Error, Result, Tensor};
