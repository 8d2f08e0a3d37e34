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
pub mod adamw;
