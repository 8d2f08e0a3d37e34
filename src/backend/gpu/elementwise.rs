//! Elementwise kernels on the GPU (`shaders/elementwise.wgsl`).

use super::{context, groups_1d, GpuStorage, Kernel};
use crate::backend::cpu::elementwise::{Binary, Unary};
use crate::{Error, Result};

const SRC: &str = include_str!("../../../shaders/elementwise.wgsl");
const UNARY: Kernel = Kernel { family: "elementwise", source: SRC, entry: "unary" };
const BINARY: Kernel = Kernel { family: "elementwise", source: SRC, entry: "binary" };
/// The shader's shape/stride slots.
pub const MAX_RANK: usize = 8;

/// `op` on `n` elements.
pub fn unary(x: &GpuStorage, n: usize, op: Unary) -> Result<GpuStorage> {
    let ctx = context()?;
    let out = ctx.alloc((n * 4) as u64);
    let (code, a, b) = op.code();
    ctx.dispatch(&UNARY, &[x, &out], &[code, n as u32, a.to_bits(), b.to_bits()], groups_1d(n, 256));
    Ok(out)
}

/// Broadcasting `op(a, b)` over `out_shape` with per-input strides (0 on broadcast axes).
pub fn binary(a: &GpuStorage, b: &GpuStorage, op: Binary, out_shape: &[usize], sa: &[usize], sb: &[usize]) -> Result<GpuStorage> {
    if out_shape.len() > MAX_RANK {
        return Err(Error::shape("binary", format!("gpu broadcasting supports rank <= {MAX_RANK}, found {out_shape:?}")));
    }
    let ctx = context()?;
    let n: usize = out_shape.iter().product();
    let out = ctx.alloc((n * 4) as u64);
    let mut params = vec![op as u32, n as u32, out_shape.len() as u32, 0];
    for src in [out_shape, sa, sb] {
        let mut slots = [0u32; MAX_RANK];
        for (s, &v) in slots.iter_mut().zip(src) {
            *s = v as u32;
        }
        params.extend_from_slice(&slots);
    }
    ctx.dispatch(&BINARY, &[a, b, &out], &params, groups_1d(n, 256));
    Ok(out)
}
