//! Batched tiled GEMM on the GPU (`shaders/matmul.wgsl`); CPU twin `backend::cpu::matmul`.

use super::{context, for_each_chunk, GpuStorage, Kernel, Shader, Uniform, MAX_GROUPS};
use crate::backend::desc::Gemm;
use crate::{Error, Result};

/// Output tile edge of one workgroup (`MATMUL_TILE`, TM = TN in the shader).
pub const TILE: usize = 64;

crate::uniform! {
    /// `Params` of `matmul.wgsl`.
    pub(crate) struct MatmulParams = "Params" {
        m: u32,
        n: u32,
        k: u32,
        rsa: u32,
        csa: u32,
        rsb: u32,
        csb: u32,
        a_bs: u32,
        b_bs: u32,
        has_bias: u32,
        z0: u32,
        trans_a: u32,
        trans_b: u32,
    }
}

/// `shaders/matmul.wgsl`.
pub static SHADER: Shader = Shader {
    name: "matmul",
    source: include_str!("../../../shaders/matmul.wgsl"),
    common: &[],
    uniforms: &[MatmulParams::LAYOUT],
};
const KERNEL: Kernel = Kernel { shader: &SHADER, entry: "matmul" };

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
    let bias_buf = ctx.or_placeholder(bias);
    let gx = g.n.div_ceil(TILE) as u32;
    let gy = g.m.div_ceil(TILE) as u32;
    if g.n.div_ceil(TILE) > MAX_GROUPS || g.m.div_ceil(TILE) > MAX_GROUPS {
        return Err(Error::invalid("matmul", format!("M = {} and N = {} must each be at most {} on the GPU", g.m, g.n, MAX_GROUPS * TILE)));
    }
    for_each_chunk(g.batch, |z0, nz| {
        let params = MatmulParams {
            m: g.m as u32,
            n: g.n as u32,
            k: g.k as u32,
            rsa: rsa as u32,
            csa: csa as u32,
            rsb: rsb as u32,
            csb: csb as u32,
            a_bs: (g.m * g.k) as u32,
            b_bs: g.b_batch_stride() as u32,
            has_bias: bias.is_some() as u32,
            z0: z0 as u32,
            trans_a: g.trans_a as u32,
            trans_b: g.trans_b as u32,
        };
        ctx.dispatch(&KERNEL, &[a, b, bias_buf, &out], &params, [gx, gy, nz as u32]);
    });
    Ok(out)
}
