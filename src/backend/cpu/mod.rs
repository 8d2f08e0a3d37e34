//! The CPU backend: plain functions over slices, one file per kernel family. It is the reference
//! the GPU kernels are tested against and also what trains on machines without a GPU, so the hot
//! families use a real GEMM and rayon.
pub mod alloc;
pub mod elementwise;
pub mod matmul;
pub mod attention;
pub mod reduce;
pub mod softmax;
pub mod layer_norm;
pub mod adaln;
pub mod conv2d;
pub mod batch_norm;
pub mod group_norm;
pub mod pool;
pub mod fps;
pub mod knn;
pub mod layout;
pub mod sgemm;
pub mod adamw;

/// Runs `f` on a worker of a rayon pool of its own (`RAYON_NUM_THREADS` threads, else one per
/// core), so that the kernels' parallel loops start from inside a pool. Called from any other
/// thread, every parallel loop hands its work to a pool thread and sleeps until that is done: a
/// round trip per op, which on these VMs made a one-thread training step of `make demo` 20%
/// slower (`profile_step demo`, 591 -> 469 ms on one thread, 294 -> 280 ms on two; BENCHMARKS.md,
/// session 22). Inside a worker the loops run in place and only split off what other workers
/// steal. The pool is separate from rayon's global one, so a thread that `f` waits on (a data
/// loader, a channel) and that itself uses rayon never waits for `f`'s workers. Falls back to
/// running `f` here if the pool cannot be built.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match worker_pool() {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

/// The pool [`on_pool`] runs on (`RAYON_NUM_THREADS` threads, else one per core), for callers
/// that run many calls on it (the policy benches). Worker threads get the main thread's stack
/// size (8 MiB) rather than std's 2 MiB default.
pub fn worker_pool() -> Result<rayon::ThreadPool, rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new().stack_size(8 << 20).thread_name(|i| format!("fpv-cpu-{i}")).build()
}

/// Whether this CPU has AVX2 and FMA, the features of the kernels' `*_avx2` variants (std caches
/// the detection after the first call); false on other architectures.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
    #[allow(unreachable_code)]
    false
}
