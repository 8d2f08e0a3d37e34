//! Transformer pieces shared by the text towers (inference only, so no autodiff bookkeeping).
//!
//! Self-attention works on transposed projections: `q^T = W_q x^T + b_q` is `[H*D, L]`, which
//! is `[H, D, L]` as a plain view, so the per-head scores, the softmax and the context come out
//! of batched matmuls with transpose flags, and no permute of activations is ever needed.

use super::weights::WeightFile;
use super::TextError;
use crate::ops::elementwise::{add, gelu, gelu_tanh, mul, mul_scalar, relu, sigmoid};
use crate::ops::layer_norm::layer_norm;
use crate::ops::matmul::matmul_ex;
use crate::ops::softmax::softmax;
use crate::{Device, Result, Tensor};

/// The feed-forward activation named by a model config.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// GELU, erf form (BERT's `gelu`).
    Gelu,
    /// GELU, tanh approximation (`gelu_new`, `gelu_pytorch_tanh`).
    GeluTanh,
    /// x * sigmoid(1.702 x) (CLIP's `quick_gelu`).
    QuickGelu,
    /// max(x, 0).
    Relu,
}

impl Activation {
    /// Parses a Hugging Face `hidden_act` name.
    pub fn from_name(name: &str) -> Option<Activation> {
        match name {
            "gelu" => Some(Activation::Gelu),
            "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast" => Some(Activation::GeluTanh),
            "quick_gelu" => Some(Activation::QuickGelu),
            "relu" => Some(Activation::Relu),
            _ => None,
        }
    }

    /// Applies the activation.
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Gelu => gelu(x),
            Activation::GeluTanh => gelu_tanh(x),
            Activation::QuickGelu => mul(x, &sigmoid(&mul_scalar(x, 1.702)?)?),
            Activation::Relu => relu(x),
        }
    }
}

/// LayerNorm over the last axis of `[L, H]` with weight and bias `[H]`.
pub struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f32,
}

impl LayerNorm {
    /// Loads `{name}.weight` and `{name}.bias`.
    pub fn load(f: &mut WeightFile, name: &str, h: usize, eps: f32, device: Device) -> std::result::Result<Self, TextError> {
        Ok(LayerNorm {
            w: f.tensor(&format!("{name}.weight"), &[h], device)?,
            b: f.tensor(&format!("{name}.bias"), &[h], device)?,
            eps,
        })
    }

    /// (x - mean) / sqrt(var + eps) * w + b, biased variance as PyTorch.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, Some(&self.w), Some(&self.b), self.eps)
    }
}

/// A dense layer `y = x W^T + b` with `W [out, in]` (PyTorch's layout).
pub struct Linear {
    w: Tensor,
    b: Option<Tensor>,
    /// The bias as a column `[out, 1]`, for the transposed form.
    b_col: Option<Tensor>,
}

impl Linear {
    /// Loads `{name}.weight [out, in]` and, when `bias`, `{name}.bias [out]`.
    pub fn load(
        f: &mut WeightFile,
        name: &str,
        n_in: usize,
        n_out: usize,
        bias: bool,
        device: Device,
    ) -> std::result::Result<Self, TextError> {
        let w = f.tensor(&format!("{name}.weight"), &[n_out, n_in], device)?;
        let b = if bias { Some(f.tensor(&format!("{name}.bias"), &[n_out], device)?) } else { None };
        let b_col = b.as_ref().map(|b| b.reshape_view(&[n_out, 1])).transpose()?;
        Ok(Linear { w, b, b_col })
    }

    /// `x [.., in] -> [.., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        matmul_ex(x, &self.w, false, true, self.b.as_ref())
    }

    /// `(x W^T + b)^T = W x^T + b[:, None]` for `x [L, in]`: `[out, L]`.
    pub fn forward_t(&self, x: &Tensor) -> Result<Tensor> {
        let y = matmul_ex(&self.w, x, false, true, None)?;
        match &self.b_col {
            Some(b) => add(&y, b),
            None => Ok(y),
        }
    }

    /// `y = a^T W^T + b` for an input given transposed, `a_t [in, L]`: `[L, out]`.
    pub fn forward_from_t(&self, a_t: &Tensor) -> Result<Tensor> {
        matmul_ex(a_t, &self.w, true, true, self.b.as_ref())
    }
}

/// Multi-head self-attention with PyTorch-layout q/k/v/out projections.
pub struct SelfAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
}

impl SelfAttention {
    /// Loads the four projections `{q,k,v,out}` (full names given) of width `h`.
    pub fn load(
        f: &mut WeightFile,
        names: [&str; 4],
        h: usize,
        heads: usize,
        device: Device,
    ) -> std::result::Result<Self, TextError> {
        Ok(SelfAttention {
            q: Linear::load(f, names[0], h, h, true, device)?,
            k: Linear::load(f, names[1], h, h, true, device)?,
            v: Linear::load(f, names[2], h, h, true, device)?,
            out: Linear::load(f, names[3], h, h, true, device)?,
            heads,
        })
    }

    /// `x [L, H] -> [L, H]`: softmax(q k^T / sqrt(D) + mask) v per head, then the output
    /// projection. `mask` is additive `[L, L]` (0 or -inf), e.g. CLIP's causal mask.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (l, h) = (x.shape()[0], x.shape()[1]);
        let d = h / self.heads;
        let heads = |t: Tensor| t.reshape_view(&[self.heads, d, l]);
        let q_t = heads(mul_scalar(&self.q.forward_t(x)?, 1.0 / (d as f32).sqrt())?)?;
        let k_t = heads(self.k.forward_t(x)?)?;
        let v_t = heads(self.v.forward_t(x)?)?;
        // scores[h, i, j] = sum_d q_t[h, d, i] k_t[h, d, j]
        let mut scores = matmul_ex(&q_t, &k_t, true, false, None)?;
        if let Some(m) = mask {
            scores = add(&scores, m)?;
        }
        let p = softmax(&scores)?;
        // ctx_t[h, d, i] = sum_j v_t[h, d, j] p[h, i, j]; rows h*D + d match the heads' concat order.
        let ctx_t = matmul_ex(&v_t, &p, false, true, None)?.reshape_view(&[h, l])?;
        self.out.forward_from_t(&ctx_t)
    }
}
