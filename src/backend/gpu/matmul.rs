//! Batched tiled GEMM on the GPU (`shaders/matmul.wgsl`); CPU twin `backend::cpu::matmul`.

use super::{context, GpuStorage, Kernel};
use crate::backend::cpu::matmul::Gemm;
use crate::{Error, Result};

const KERNEL: Kernel = Kernel { family: "matmul", source: include_str!("../../../shaders/matmul.wgsl"), entry: "matmul" };

/// Output tile edge of one workgroup (TM = TN in the shader).
const TILE: usize = 64;
/// Largest workgroup count per dimension; longer batches take several dispatches.
const MAX_GROUPS: usize = 65535;

/// Records the batched product and returns the output buffer ([batch, M, N] row-major).
pub fn gemm(g: &Gemm, a: &GpuStorage, b: &GpuStorage, bias: Option<&GpuStorage>) -> Result<GpuStorage> {
    let ctx = context()?;
    let g = g.folded();
    let out = ctx.alloc((g.batch * g.m * g.n * 4) as u64);
    if g.batch * g.m * g.n == 0 {
        return Ok(out);
    }
    let (rsa, csa) = g.a_strides();
    let (rsb, csb) = g.b_strides();
    // With no bias the binding still needs a buffer: a 4-byte one that is never read.
    let dummy;
    let bias_buf = match bias {
        Some(b) => b,
        None => {
            dummy = ctx.alloc(4);
            &dummy
        }
    };
    let gx = g.n.div_ceil(TILE) as u32;
    let gy = g.m.div_ceil(TILE) as u32;
    if g.n.div_ceil(TILE) > MAX_GROUPS || g.m.div_ceil(TILE) > MAX_GROUPS {
        return Err(Error::invalid("matmul", format!("M = {} and N = {} must each be at most {} on the GPU", g.m, g.n, MAX_GROUPS * TILE)));
    }
    let mut z0 = 0;
    while z0 < g.batch {
        let nz = (g.batch - z0).min(MAX_GROUPS);
        let params = [
            g.m as u32,
            g.n as u32,
            g.k as u32,
            rsa as u32,
            csa as u32,
            rsb as u32,
            csb as u32,
            (g.m * g.k) as u32,
            g.b_batch_stride() as u32,
            bias.is_some() as u32,
            z0 as u32,
            g.trans_a as u32,
            g.trans_b as u32,
        ];
        ctx.dispatch(&KERNEL, &[a, b, bias_buf, &out], &params, [gx, gy, nz as u32]);
        z0 += nz;
    }
    Ok(out)
}
