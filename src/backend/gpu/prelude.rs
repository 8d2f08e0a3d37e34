//! The shader prelude: what the pipeline cache joins in front of a family's WGSL. First the
//! constants generated from Rust (op codes, tile and workgroup sizes: the one place they are
//! numbered, so Rust and WGSL cannot disagree), then `shaders/common/constants.wgsl`, then the
//! `shaders/common/` parts the family asks for ([`Common`]).

use crate::backend::desc::{Binary, Side, UnaryOp};
use std::fmt::Write;

/// A part of `shaders/common/` a family may ask for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Common {
    /// `reduce.wgsl`: `workgroup_sum` / `workgroup_max` (the family declares `const WG`).
    Reduce,
    /// `row_stats.wgsl`: `row_stats`, a normalisation's per-row shift, mean and 1/std (with
    /// [`Common::Reduce`]; the family declares `x`, its rows).
    RowStats,
    /// `broadcast.wgsl`: `BinaryParams` and `broadcast_offsets` (the family declares `bp`).
    Broadcast,
    /// `norm_params.wgsl`: the layer-norm family's `Params` and its workgroup size `WG`.
    NormParams,
    /// `activation.wgsl`: `erf_approx`, `stable_tanh`, `sigmoid`, `softplus` and GELU constants.
    Activation,
    /// `pool_params.wgsl`: the pooling family's window `Params` and its workgroup size `WG`.
    PoolParams,
    /// `attn_params.wgsl`: the attention family's `Params`.
    AttnParams,
}

impl Common {
    /// The part's WGSL source.
    pub fn source(self) -> &'static str {
        match self {
            Common::Reduce => include_str!("../../../shaders/common/reduce.wgsl"),
            Common::RowStats => include_str!("../../../shaders/common/row_stats.wgsl"),
            Common::Broadcast => include_str!("../../../shaders/common/broadcast.wgsl"),
            Common::NormParams => include_str!("../../../shaders/common/norm_params.wgsl"),
            Common::Activation => include_str!("../../../shaders/common/activation.wgsl"),
            Common::PoolParams => include_str!("../../../shaders/common/pool_params.wgsl"),
            Common::AttnParams => include_str!("../../../shaders/common/attn_params.wgsl"),
        }
    }
}

/// `shaders/common/constants.wgsl`, joined in front of every shader.
const CONSTANTS: &str = include_str!("../../../shaders/common/constants.wgsl");

/// The sizes the Rust side dispatches with and the shaders index with, by their WGSL names.
fn sizes() -> Vec<(&'static str, u32)> {
    vec![
        ("WG_1D", super::WG_1D),
        ("WG_ROW", super::WG_ROW),
        ("MAX_RANK", super::MAX_RANK as u32),
        ("MATMUL_TILE", super::matmul::TILE as u32),
        ("CONV2D_TILE", super::conv2d::TILE as u32),
        ("ATTN_ROWS", super::attention::ROWS as u32),
        ("ATTN_BW_ROWS", super::attention::BW_ROWS as u32),
        ("ATTN_MAX_HEAD_DIM", super::attention::MAX_HEAD_DIM as u32),
        ("KNN_WG", super::knn::WG as u32),
        ("KNN_KMAX", super::knn::KMAX as u32),
        ("FPS_SHARED_CAP", super::fps::SHARED_CAP as u32),
        ("GATHER_BW_CHUNK", super::layout::GATHER_BW_CHUNK as u32),
    ]
}

/// The generated part: one `const NAME: u32 = v;` per size and op code.
pub fn generated_constants() -> String {
    let mut s = String::from("// Generated from Rust constants by src/backend/gpu/prelude.rs.\n");
    let codes = UnaryOp::WGSL.iter().chain(Binary::WGSL).chain(Side::WGSL);
    for (name, v) in sizes().into_iter().chain(codes.copied()) {
        writeln!(s, "const {name}: u32 = {v}u;").unwrap();
    }
    s
}

/// The full source of a shader: generated constants, common constants, `common`, `source`.
pub fn join(common: &[Common], source: &str) -> String {
    let mut s = generated_constants();
    s.push_str(CONSTANTS);
    for c in common {
        s.push_str(c.source());
    }
    s.push_str(source);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_names_are_unique() {
        let text = generated_constants();
        let mut names: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("const ")).map(|l| l.split(':').next().unwrap()).collect();
        let n = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), n, "duplicate generated constant in:\n{text}");
        assert!(text.contains("const UNARY_SOFTPLUS: u32 = 21u;"), "{text}");
        assert!(text.contains("const BINARY_MINIMUM: u32 = 5u;"), "{text}");
    }
}
