//! Kernels: `cpu` (the reference path, also what trains on CPU-only machines) and `gpu` (wgpu +
//! the WGSL shaders in `shaders/`). One file per kernel family in each, paired by name; the
//! descriptors and op enums both take live in `desc`.

pub mod desc;
pub mod cpu;
pub mod gpu;
