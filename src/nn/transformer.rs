//! Attention blocks: multi-head self-attention, a pre-norm transformer block, a DiT block with
//! AdaLN-Zero conditioning, and a token embedding table. Names follow timm / DiT
//! (`attn.qkv`, `attn.proj`, `mlp.fc1`, `mlp.fc2`, `adaLN_modulation.1`).

use super::init::{Builder, Init};
use super::layers::{Activation, LayerNorm, Linear, Mlp};
use super::param::Param;
use crate::ops::{adaln, attention, elementwise as ew, layout};
use crate::{DType, Error, Result, Tensor};

fn expect_tokens(op: &'static str, x: &Tensor, dim: usize) -> Result<(usize, usize)> {
    if x.rank() != 3 || x.shape()[2] != dim {
        return Err(Error::shape(op, format!("expected x [B, L, {dim}], found {:?}", x.shape())));
    }
    Ok((x.shape()[0], x.shape()[1]))
}

/// Multi-head self-attention with a fused `qkv` projection and an output projection `proj`.
#[derive(Clone, Debug)]
pub struct MultiHeadAttention {
    /// `dim -> 3 dim` (q, k, v stacked in that order, heads contiguous within each).
    pub qkv: Linear,
    /// `dim -> dim`.
    pub proj: Linear,
    /// Number of heads.
    pub heads: usize,
    /// Model width.
    pub dim: usize,
}

impl MultiHeadAttention {
    /// `heads` heads over width `dim` (which they must divide).
    pub fn new(b: &Builder, dim: usize, heads: usize) -> Result<MultiHeadAttention> {
        if heads == 0 || dim % heads != 0 {
            return Err(Error::invalid("MultiHeadAttention", format!("{heads} heads do not divide width {dim}")));
        }
        Ok(MultiHeadAttention { qkv: Linear::new(&b.pp("qkv"), dim, 3 * dim, true)?, proj: Linear::new(&b.pp("proj"), dim, dim, true)?, heads, dim })
    }

    /// `x [B, L, D] -> [B, L, D]`; `mask` is attention's optional U32 `[L, L]` keep-mask.
    pub fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (bsz, len) = expect_tokens("MultiHeadAttention", x, self.dim)?;
        let (h, dh) = (self.heads, self.dim / self.heads);
        let qkv = layout::reshape(&self.qkv.forward(x)?, &[bsz, len, 3, h, dh])?;
        let qkv = layout::permute(&qkv, &[2, 0, 3, 1, 4])?; // [3, B, H, L, Dh]
        let part = |i: usize| layout::reshape(&layout::slice(&qkv, 0, i, i + 1)?, &[bsz, h, len, dh]);
        let (q, k, v) = (part(0)?, part(1)?, part(2)?);
        let o = attention::attention(&q, &k, &v, mask)?; // [B, H, L, Dh]
        let o = layout::reshape(&layout::permute(&o, &[0, 2, 1, 3])?, &[bsz, len, self.dim])?;
        self.proj.forward(&o)
    }
}

/// Pre-norm transformer block: `x + attn(norm1(x))`, then `x + mlp(norm2(x))` (GELU MLP).
#[derive(Clone, Debug)]
pub struct TransformerBlock {
    /// Before attention (affine, eps 1e-6).
    pub norm1: LayerNorm,
    /// Self-attention.
    pub attn: MultiHeadAttention,
    /// Before the MLP.
    pub norm2: LayerNorm,
    /// `dim -> mlp_ratio dim -> dim`.
    pub mlp: Mlp,
}

impl TransformerBlock {
    /// A block of width `dim` with `heads` heads and an MLP `mlp_ratio` times wider.
    pub fn new(b: &Builder, dim: usize, heads: usize, mlp_ratio: usize) -> Result<TransformerBlock> {
        Ok(TransformerBlock {
            norm1: LayerNorm::new(&b.pp("norm1"), dim, 1e-6, true)?,
            attn: MultiHeadAttention::new(&b.pp("attn"), dim, heads)?,
            norm2: LayerNorm::new(&b.pp("norm2"), dim, 1e-6, true)?,
            mlp: Mlp::new(&b.pp("mlp"), dim, dim * mlp_ratio, dim, Activation::Gelu)?,
        })
    }

    /// `x [B, L, D] -> [B, L, D]` (no mask).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_masked(x, None)
    }

    /// Like [`TransformerBlock::forward`] with attention's optional `[L, L]` keep-mask.
    pub fn forward_masked(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let x = ew::add(x, &self.attn.forward(&self.norm1.forward(x)?, mask)?)?;
        ew::add(&x, &self.mlp.forward(&self.norm2.forward(&x)?)?)
    }
}

/// DiT block with AdaLN-Zero: from `c [B, D]`, `Linear(SiLU(c))` (zero-initialised, so the block
/// starts as the identity) gives shift/scale/gate for attention and for the MLP;
/// `x += gate_msa * attn(modulate(norm(x), shift_msa, scale_msa))`, then the same for the MLP
/// (tanh-GELU, as DiT). The norms are LayerNorm without affine, eps 1e-6, fused in `ops::adaln`.
#[derive(Clone, Debug)]
pub struct DitBlock {
    /// Self-attention.
    pub attn: MultiHeadAttention,
    /// `dim -> mlp_ratio dim -> dim`.
    pub mlp: Mlp,
    /// `D -> 6 D`, zero weight and bias.
    pub ada_ln_modulation: Linear,
    /// Model width.
    pub dim: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
}

impl DitBlock {
    /// A block of width `dim` conditioned on a `dim`-wide vector.
    pub fn new(b: &Builder, dim: usize, heads: usize, mlp_ratio: usize) -> Result<DitBlock> {
        Ok(DitBlock {
            attn: MultiHeadAttention::new(&b.pp("attn"), dim, heads)?,
            mlp: Mlp::new(&b.pp("mlp"), dim, dim * mlp_ratio, dim, Activation::GeluTanh)?,
            ada_ln_modulation: Linear::zeros(&b.pp("adaLN_modulation").pp(1), dim, 6 * dim, true)?,
            dim,
            eps: 1e-6,
        })
    }

    /// `x [B, L, D]`, `c [B, D]` -> `[B, L, D]`.
    pub fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (bsz, _) = expect_tokens("DitBlock", x, self.dim)?;
        if c.shape() != [bsz, self.dim] {
            return Err(Error::shape("DitBlock", format!("expected c [{bsz}, {}] for x {:?}, found {:?}", self.dim, x.shape(), c.shape())));
        }
        let m = self.ada_ln_modulation.forward(&ew::silu(c)?)?; // [B, 6D]
        let d = self.dim;
        let chunk = |i: usize| layout::slice(&m, 1, i * d, (i + 1) * d);
        let (shift_msa, scale_msa, gate_msa) = (chunk(0)?, chunk(1)?, chunk(2)?);
        let (shift_mlp, scale_mlp, gate_mlp) = (chunk(3)?, chunk(4)?, chunk(5)?);
        let h = adaln::adaln(x, &shift_msa, &scale_msa, self.eps)?;
        let x = adaln::gated_residual(x, &gate_msa, &self.attn.forward(&h, None)?)?;
        let h = adaln::adaln(&x, &shift_mlp, &scale_mlp, self.eps)?;
        adaln::gated_residual(&x, &gate_mlp, &self.mlp.forward(&h)?)
    }
}

/// A lookup table (`torch.nn.Embedding`, weights N(0, 1)): U32 indices `[..]` -> `[.., dim]`.
#[derive(Clone, Debug)]
pub struct Embedding {
    /// `[num, dim]`.
    pub weight: Param,
}

impl Embedding {
    /// `num` entries of width `dim`.
    pub fn new(b: &Builder, num: usize, dim: usize) -> Result<Embedding> {
        Ok(Embedding { weight: b.weight("weight", &[num, dim], Init::Normal(1.0))? })
    }

    /// Rows of the table for each index (differentiable in the table, through `gather`).
    pub fn forward(&self, idx: &Tensor) -> Result<Tensor> {
        idx.expect_dtype("Embedding", DType::U32)?;
        let w = self.weight.value();
        let dim = w.shape()[1];
        let rows = layout::gather(&w, 0, &idx.reshape_view(&[idx.numel()])?)?;
        let mut shape = idx.shape().to_vec();
        shape.push(dim);
        layout::reshape(&rows, &shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{ParamStore, Rng};
    use crate::Device;

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let n = shape.iter().product();
        Tensor::from_vec(Rng::new(seed).normal_vec(n, 1.0), shape, Device::Cpu).unwrap()
    }

    #[test]
    fn attention_matches_naive_reference() {
        let store = ParamStore::new();
        let (bsz, len, d, h) = (2, 3, 4, 2);
        let mha = MultiHeadAttention::new(&Builder::new(&store, Device::Cpu, 5).pp("attn"), d, h).unwrap();
        let x = rand(&[bsz, len, d], 1);
        let got = mha.forward(&x, None).unwrap().to_vec_f32().unwrap();
        let lin = |x: &[f32], l: &Linear, i: usize, o: usize| -> Vec<f32> {
            let w = l.weight.value().to_vec_f32().unwrap();
            let b = l.bias.as_ref().unwrap().value().to_vec_f32().unwrap();
            let rows = x.len() / i;
            let mut y = vec![0f32; rows * o];
            for r in 0..rows {
                for j in 0..o {
                    y[r * o + j] = b[j] + (0..i).map(|k| x[r * i + k] * w[j * i + k]).sum::<f32>();
                }
            }
            y
        };
        let xv = x.to_vec_f32().unwrap();
        let qkv = lin(&xv, &mha.qkv, d, 3 * d);
        let dh = d / h;
        let mut o = vec![0f32; bsz * len * d];
        for b in 0..bsz {
            for hh in 0..h {
                let at = |t: usize, which: usize, e: usize| qkv[(b * len + t) * 3 * d + which * d + hh * dh + e];
                for i in 0..len {
                    let s: Vec<f32> = (0..len).map(|j| (0..dh).map(|e| at(i, 0, e) * at(j, 1, e)).sum::<f32>() / (dh as f32).sqrt()).collect();
                    let m = s.iter().cloned().fold(f32::MIN, f32::max);
                    let z: f32 = s.iter().map(|v| (v - m).exp()).sum();
                    for e in 0..dh {
                        o[(b * len + i) * d + hh * dh + e] = (0..len).map(|j| (s[j] - m).exp() / z * at(j, 2, e)).sum();
                    }
                }
            }
        }
        let want = lin(&o, &mha.proj, d, d);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "{g} vs {w}");
        }
        let names: Vec<String> = store.all().iter().map(|p| p.name().to_string()).collect();
        assert_eq!(names, ["attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias"]);
    }

    #[test]
    fn dit_block_starts_as_identity_and_transformer_block_runs() {
        let store = ParamStore::new();
        let b = Builder::new(&store, Device::Cpu, 3);
        let blk = DitBlock::new(&b.pp("blocks").pp(3), 8, 2, 4).unwrap();
        assert!(store.get("blocks.3.adaLN_modulation.1.weight").is_some());
        assert!(store.get("blocks.3.attn.qkv.weight").is_some() && store.get("blocks.3.mlp.fc2.bias").is_some());
        let x = rand(&[2, 5, 8], 1);
        let c = rand(&[2, 8], 2);
        assert_eq!(blk.forward(&x, &c).unwrap().to_vec_f32().unwrap(), x.to_vec_f32().unwrap());
        assert!(blk.forward(&x, &rand(&[3, 8], 2)).is_err());
        let tb = TransformerBlock::new(&b.pp("enc"), 8, 4, 2).unwrap();
        let y = tb.forward(&x).unwrap();
        assert_eq!(y.shape(), &[2, 5, 8]);
        let emb = Embedding::new(&b.pp("tok"), 10, 8).unwrap();
        let idx = Tensor::from_u32(vec![3, 0, 3], &[3], Device::Cpu).unwrap();
        let e = emb.forward(&idx).unwrap().to_vec_f32().unwrap();
        let w = emb.weight.value().to_vec_f32().unwrap();
        assert_eq!(&e[..8], &w[24..32]);
        assert_eq!(&e[16..24], &w[24..32]);
    }
}
