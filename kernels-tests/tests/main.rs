//! Every kernel family's GPU-vs-CPU parity tests, the naga validation of every shader and the
//! context tests, as one test binary (see Cargo.toml: one link instead of one per file). Each
//! file is its own module, named after its family as the pairing test wants.

mod adaln;
mod adamw;
mod attention;
mod batch_norm;
mod context;
mod conv2d;
mod elementwise;
mod fps;
mod group_norm;
mod knn;
mod layer_norm;
mod layout;
mod matmul;
mod naga_validate;
mod pool;
mod reduce;
mod run_kernel;
mod softmax;
