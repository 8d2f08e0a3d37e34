//! Benchmarks of the `conv2d` kernel family, CPU and GPU.

use criterion::Criterion;

/// Registers this family's benchmarks.
pub fn bench(_c: &mut Criterion) {}
