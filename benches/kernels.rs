//! Criterion benchmarks of every kernel family on the CPU and, when an adapter exists, the GPU.
//! Each family has its own file under `benches/kernels/`; sizes are the paper's (see BENCHMARKS.md).

use criterion::{criterion_group, criterion_main};

#[path = "kernels/elementwise.rs"]
mod elementwise;
#[path = "kernels/matmul.rs"]
mod matmul;
#[path = "kernels/attention.rs"]
mod attention;
#[path = "kernels/reduce.rs"]
mod reduce;
#[path = "kernels/softmax.rs"]
mod softmax;
#[path = "kernels/layer_norm.rs"]
mod layer_norm;
#[path = "kernels/adaln.rs"]
mod adaln;
#[path = "kernels/conv2d.rs"]
mod conv2d;
#[path = "kernels/batch_norm.rs"]
mod batch_norm;
#[path = "kernels/group_norm.rs"]
mod group_norm;
#[path = "kernels/pool.rs"]
mod pool;
#[path = "kernels/fps.rs"]
mod fps;
#[path = "kernels/knn.rs"]
mod knn;
#[path = "kernels/layout.rs"]
mod layout;
#[path = "kernels/adamw.rs"]
mod adamw;

criterion_group!(
    name = benches;
    config = criterion::Criterion::default().sample_size(10).warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = elementwise::bench, matmul::bench, attention::bench, reduce::bench, softmax::bench, layer_norm::bench, adaln::bench, conv2d::bench, batch_norm::bench, group_norm::bench, pool::bench, fps::bench, knn::bench, layout::bench, adamw::bench, 
);
criterion_main!(benches);
