//! The SUGAR point encoder (docs/DESIGN.md §4): Point-BERT's mini-PointNet group encoder, a pre-LN
//! transformer with the centre-position embedding added at every block's input, a final
//! LayerNorm and a projection to the policy's token width. Interface as
//! [`PointEncoder`](super::point::PointEncoder): cloud `[B, N, C]` -> tokens `[B, G, D]`, with the
//! same grouping ([`Grouping`]).
//!
//! Per group of K points (relative to the centre, C = 3 or 6 channels), as Point-BERT's `Encoder`
//! (its 1x1 `Conv1d`s are `Linear`s on `[B G K, C]`; BatchNorm over those rows):
//! `f = Linear 128->256 (ReLU (BN (Linear C->128 (p))))`, `g = max_K f`,
//! `h = Linear 512->W (ReLU (BN (Linear 512->512 ([g, f]))))`, token = `max_K h`. Then
//! `pos = Linear 128->W (GELU (Linear 3->128 (centre)))`, `x = block_i(x + pos)` for every block,
//! `out = Linear W->D (LayerNorm (x))`.
//!
//! # Weights
//! With `fpvnet.sugar_weights` set, the safetensors file is loaded into the encoder when it is
//! built (a relative path is relative to the working directory). The file names the encoder's
//! tensors without the model's prefix (`point_encoder.`), Point-MAE style; weights are `[out, in]`
//! (a PyTorch `Conv1d` weight `[out, in, 1]` squeezed), all F32:
//!
//! | name | shape |
//! | --- | --- |
//! | `encoder.first_conv.0.{weight,bias}` | `[128, C]`, `[128]` |
//! | `encoder.first_conv.1.{weight,bias,running_mean,running_var}` | `[128]` (BatchNorm; the last two are buffers) |
//! | `encoder.first_conv.3.{weight,bias}` | `[256, 128]`, `[256]` |
//! | `encoder.second_conv.0.{weight,bias}` | `[512, 512]`, `[512]` |
//! | `encoder.second_conv.1.{weight,bias,running_mean,running_var}` | `[512]` |
//! | `encoder.second_conv.3.{weight,bias}` | `[W, 512]`, `[W]` |
//! | `pos_embed.0.{weight,bias}`, `pos_embed.2.{weight,bias}` | `[128, 3]`, `[128]`, `[W, 128]`, `[W]` |
//! | `blocks.{i}.norm1.{weight,bias}`, `blocks.{i}.norm2.{weight,bias}` | `[W]` |
//! | `blocks.{i}.attn.qkv.{weight,bias}`, `blocks.{i}.attn.proj.{weight,bias}` | `[3W, W]`, `[3W]`, `[W, W]`, `[W]` |
//! | `blocks.{i}.mlp.fc1.{weight,bias}`, `blocks.{i}.mlp.fc2.{weight,bias}` | `[4W, W]`, `[4W]`, `[W, 4W]`, `[W]` |
//! | `norm.{weight,bias}` | `[W]` |
//! | `out_proj.{weight,bias}` | `[D, W]`, `[D]` |
//!
//! The file must hold exactly these (a missing, unexpected or wrong-shape tensor is an error that
//! lists them all); [`SugarEncoder::save_weights`] writes this format. Differences from the
//! published Point-BERT: no CLS token, no drop-path, and the blocks' LayerNorm epsilon is
//! `nn::TransformerBlock`'s 1e-6 (PyTorch's default 1e-5 is used for the final norm).
//!
//! # Freezing
//! The first `fpvnet.sugar_frozen_layers` blocks are frozen; when that is at least 1 the group
//! encoder and the position MLP, which feed them, are frozen too, and the frozen BatchNorms use
//! their running statistics even in training (and do not update them). The final norm and the
//! projection stay trainable.

use super::config::{FpvNetConfig, ModelConfig};
use super::point::{Grouping, Patches};
use crate::nn::checkpoint::{load_prefixed, save_prefixed};
use crate::nn::{BatchNorm2d, Builder, LayerNorm, Linear, ParamStore, TransformerBlock};
use crate::ops::{elementwise as ew, layout, reduce};
use crate::{Error, Result, Tensor};
use std::path::Path;

/// Width of the first stage's hidden layer (Point-BERT's `first_conv`).
const FIRST_HIDDEN: usize = 128;
/// Width of the per-point feature whose group maximum is concatenated back.
const FIRST_OUT: usize = 256;
/// Width of the second stage's hidden layer (Point-BERT's `second_conv`).
const SECOND_HIDDEN: usize = 512;
/// Hidden width of the position MLP.
const POS_HIDDEN: usize = 128;
/// Transformer MLP hidden width / width.
const MLP_RATIO: usize = 4;

/// Per point: Linear -> BatchNorm -> ReLU -> Linear (Point-BERT's `Conv1d, BN, ReLU, Conv1d`,
/// named `0`, `1`, `3` as in its `nn.Sequential`).
#[derive(Clone, Debug)]
struct PointConv {
    lin1: Linear,
    bn: BatchNorm2d,
    lin2: Linear,
}

impl PointConv {
    fn new(b: &Builder, cin: usize, hidden: usize, cout: usize) -> Result<PointConv> {
        Ok(PointConv { lin1: Linear::new(&b.pp(0), cin, hidden, true)?, bn: BatchNorm2d::new(&b.pp(1), hidden)?, lin2: Linear::new(&b.pp(3), hidden, cout, true)? })
    }

    /// `x [M, cin] -> [M, cout]`; `batch_stats` normalises with this batch's statistics (and
    /// updates the running ones), otherwise with the running statistics.
    fn forward(&self, x: &Tensor, batch_stats: bool) -> Result<Tensor> {
        let h = self.lin1.forward(x)?;
        let (m, c) = (h.shape()[0], h.shape()[1]);
        // BatchNorm2d normalises axis 1 of [B, C, H, W]: the rows are its batch.
        let h = self.bn.forward(&layout::reshape(&h, &[m, c, 1, 1])?, batch_stats)?;
        self.lin2.forward(&ew::relu(&layout::reshape(&h, &[m, c])?)?)
    }
}

/// The SUGAR point-patch encoder: cloud `[B, N, C]` -> tokens `[B, G, D]`.
#[derive(Clone, Debug)]
pub struct SugarEncoder {
    grouping: Grouping,
    first_conv: PointConv,
    second_conv: PointConv,
    pos1: Linear,
    pos2: Linear,
    blocks: Vec<TransformerBlock>,
    norm: LayerNorm,
    out_proj: Linear,
    /// The group encoder is frozen: its BatchNorms use running statistics even in training.
    frozen_stem: bool,
    store: ParamStore,
    /// Dotted name prefix of the encoder's entries in `store` (`point_encoder`; empty at the root).
    prefix: String,
    /// Transformer width W.
    pub width: usize,
    /// Token width D.
    pub dim: usize,
}

impl SugarEncoder {
    /// The encoder for FPV-Net's sizes `f` (`sugar_layers`, `sugar_width`, `sugar_heads`,
    /// `sugar_frozen_layers`, `sugar_weights`, and the grouping, on clouds of `m.num_points`
    /// points) at token width `dim`, registered under `b`'s prefix. Loads `f.sugar_weights` when
    /// set, then freezes the configured layers.
    pub fn new(b: &Builder, m: &ModelConfig, f: &FpvNetConfig, dim: usize) -> Result<SugarEncoder> {
        let (w, heads, layers, frozen) = (f.sugar_width, f.sugar_heads, f.sugar_layers, f.sugar_frozen_layers);
        if w == 0 || heads == 0 || w % heads != 0 {
            return Err(Error::invalid("sugar_encoder", format!("sugar_width ({w}) must be a positive multiple of sugar_heads ({heads})")));
        }
        if frozen > layers {
            return Err(Error::invalid("sugar_encoder", format!("sugar_frozen_layers ({frozen}) must be at most sugar_layers ({layers})")));
        }
        let eb = b.pp("encoder");
        let first_conv = PointConv::new(&eb.pp("first_conv"), f.point_channels, FIRST_HIDDEN, FIRST_OUT)?;
        let second_conv = PointConv::new(&eb.pp("second_conv"), 2 * FIRST_OUT, SECOND_HIDDEN, w)?;
        let pos1 = Linear::new(&b.pp("pos_embed").pp(0), 3, POS_HIDDEN, true)?;
        let pos2 = Linear::new(&b.pp("pos_embed").pp(2), POS_HIDDEN, w, true)?;
        let blocks = (0..layers).map(|i| TransformerBlock::new(&b.pp("blocks").pp(i), w, heads, MLP_RATIO)).collect::<Result<Vec<_>>>()?;
        let enc = SugarEncoder {
            grouping: Grouping::new(m, f),
            first_conv,
            second_conv,
            pos1,
            pos2,
            blocks,
            norm: LayerNorm::new(&b.pp("norm"), w, 1e-5, true)?,
            out_proj: Linear::new(&b.pp("out_proj"), w, dim, true)?,
            frozen_stem: frozen > 0,
            store: b.store().clone(),
            // `name("")` is "<prefix>." (or "" at the root).
            prefix: b.name("").trim_end_matches('.').to_string(),
            width: w,
            dim,
        };
        if let Some(path) = &f.sugar_weights {
            enc.load_weights(Path::new(path))?;
        }
        if frozen > 0 {
            for name in ["encoder", "pos_embed"].into_iter().map(String::from).chain((0..frozen).map(|i| format!("blocks.{i}"))) {
                b.store().freeze(&b.name(&name));
            }
        }
        Ok(enc)
    }

    /// Loads a weights file (the format of the module doc) into the encoder; on any mismatch
    /// nothing changes and the error lists every missing, unexpected and wrong-shape tensor.
    pub fn load_weights(&self, path: &Path) -> Result<()> {
        load_prefixed(path, &self.store, &self.prefix)
            .map(|_| ())
            .map_err(|e| Error::invalid("sugar_encoder", format!("loading SUGAR weights: {e}")))
    }

    /// Writes the encoder's weights and BatchNorm buffers to `path` (atomically) in the format
    /// [`SugarEncoder::load_weights`] and `fpvnet.sugar_weights` read.
    pub fn save_weights(&self, path: &Path) -> Result<()> {
        save_prefixed(path, &self.store, &self.prefix)
            .map(|_| ())
            .map_err(|e| Error::invalid("sugar_encoder", format!("saving SUGAR weights: {e}")))
    }

    /// `cloud [B, N, C']` (C' >= point_channels; xyz first, then rgb) -> tokens `[B, G, D]`.
    /// `train` normalises the group encoder with batch statistics (unless it is frozen).
    pub fn forward(&self, cloud: &Tensor, train: bool) -> Result<Tensor> {
        let Patches { centres, groups } = self.grouping.group("sugar_encoder", cloud)?;
        let (bsz, g, k, c) = (groups.shape()[0], groups.shape()[1], groups.shape()[2], groups.shape()[3]);
        let batch_stats = train && !self.frozen_stem;
        let f = self.first_conv.forward(&layout::reshape(&groups, &[bsz * g * k, c])?, batch_stats)?;
        let f = layout::reshape(&f, &[bsz * g, k, FIRST_OUT])?;
        let global = layout::broadcast_to(&reduce::max(&f, 1, true)?.0, &[bsz * g, k, FIRST_OUT])?;
        let f = layout::reshape(&layout::concat(&[&global, &f], 2)?, &[bsz * g * k, 2 * FIRST_OUT])?;
        let h = self.second_conv.forward(&f, batch_stats)?;
        let tokens = reduce::max(&layout::reshape(&h, &[bsz * g, k, self.width])?, 1, false)?.0; // [B G, W]
        let mut x = layout::reshape(&tokens, &[bsz, g, self.width])?;
        let pos = self.pos2.forward(&ew::gelu(&self.pos1.forward(&centres)?)?)?; // [B, G, W]
        for blk in &self.blocks {
            x = blk.forward(&ew::add(&x, &pos)?)?;
        }
        self.out_proj.forward(&self.norm.forward(&x)?)
    }
}
