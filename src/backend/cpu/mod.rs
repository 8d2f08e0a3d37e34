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

/// Whether this CPU has AVX2 and FMA, the features of the kernels' `*_avx2` variants (std caches
/// the detection after the first call); false on other architectures.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
    #[allow(unreachable_code)]
    false
}
