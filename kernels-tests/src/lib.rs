//! Shared helpers for the GPU-vs-CPU parity tests in `tests/`.
//!
//! Every test calls [`gpu_available`] first: without an adapter it skips, unless
//! `REQUIRE_GPU_ADAPTER=1` (set by `make test`), where a missing adapter fails the test.

use fpvnet::{Device, Tensor};

pub use fpvnet::testutil::{gpu_available, rand_vec};

/// The repository root: `FPV_REPO_ROOT` when set (the test binary copied to another machine by
/// `scripts/gpu_check.sh --make-bundle`, run from a checkout there), else where it was built.
pub fn repo_root() -> std::path::PathBuf {
    match std::env::var_os("FPV_REPO_ROOT") {
        Some(r) => r.into(),
        None => std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".."),
    }
}

/// An f32 tensor of random values on the CPU.
pub fn rand_tensor(shape: &[usize], seed: u64) -> Tensor {
    fpvnet::testutil::rand_tensor(shape, seed, -1.0, 1.0)
}

/// Asserts |a - b| <= atol + rtol * |b| elementwise, naming the first failure.
pub fn assert_close(got: &[f32], want: &[f32], atol: f32, rtol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length {} vs {}", got.len(), want.len());
    let mut worst = (0usize, 0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        assert!(
            err <= atol + rtol * w.abs() && g.is_finite() == w.is_finite(),
            "{what}: element {i}: gpu {g} vs cpu {w} (|diff| {err} > atol {atol} + rtol {rtol} * |cpu|)"
        );
        if err > worst.1 {
            worst = (i, err);
        }
    }
    eprintln!("{what}: max |diff| {} at {}", worst.1, worst.0);
}

/// Runs `f` on the CPU copy and on a GPU copy of `inputs` and compares the f32 outputs.
pub fn parity(
    what: &str,
    inputs: &[Tensor],
    atol: f32,
    rtol: f32,
    f: impl Fn(&[Tensor]) -> fpvnet::Result<Vec<Tensor>>,
) {
    let cpu = f(inputs).unwrap_or_else(|e| panic!("{what}: cpu: {e}"));
    let gin: Vec<Tensor> = inputs.iter().map(|t| t.to_device(Device::Gpu).unwrap()).collect();
    let gout = f(&gin).unwrap_or_else(|e| panic!("{what}: gpu: {e}"));
    assert_eq!(cpu.len(), gout.len());
    for (i, (c, g)) in cpu.iter().zip(&gout).enumerate() {
        assert_eq!(g.device(), Device::Gpu, "{what}: output {i} is not on the gpu");
        assert_eq!(c.shape(), g.shape(), "{what}: output {i} shape");
        match c.dtype() {
            fpvnet::DType::F32 => {
                assert_close(&g.to_vec_f32().unwrap(), &c.to_vec_f32().unwrap(), atol, rtol, &format!("{what}[{i}]"))
            }
            fpvnet::DType::U32 => {
                assert_eq!(g.to_vec_u32().unwrap(), c.to_vec_u32().unwrap(), "{what}[{i}] (u32, exact)")
            }
        }
    }
}
