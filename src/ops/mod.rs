//! The op set. Each op checks shapes and dtypes, dispatches to `backend::cpu::<family>` or
//! `backend::gpu::<family>`, and records its backward with `autograd::record`.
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

use crate::{DType, Device, Error, Result, Tensor};

/// The common device of an op's inputs; an error naming the op when they differ.
pub fn same_device(op: &'static str, inputs: &[&Tensor]) -> Result<Device> {
    let first = inputs.first().map(|t| t.device()).unwrap_or(Device::Cpu);
    if let Some(t) = inputs.iter().find(|t| t.device() != first) {
        return Err(Error::Device {
            op,
            detail: format!("inputs on different devices: {first:?} and {:?}", t.device()),
        });
    }
    Ok(first)
}

/// Errors unless every input is f32.
pub fn expect_f32(op: &'static str, inputs: &[&Tensor]) -> Result<()> {
    for t in inputs {
        t.expect_dtype(op, DType::F32)?;
    }
    Ok(())
}

/// Errors unless `t` has exactly `rank` dimensions, naming the argument.
pub fn expect_rank(op: &'static str, name: &str, t: &Tensor, rank: usize) -> Result<()> {
    if t.rank() != rank {
        return Err(Error::shape(op, format!("{name}: expected {rank}-D, found shape {:?}", t.shape())));
    }
    Ok(())
}
