//! The image encoder: one language-conditioned FiLM-ResNet-18 per camera view, global + local
//! tokens for all views (docs/DESIGN.md §4). The condition vector is made from these tokens by
//! `CondHead` (fpvnet.rs).

use super::config::{FpvNetConfig, ImageTokens, ModelConfig};
use crate::nn::{BatchNorm2d, Builder, Conv2d, Linear};
use crate::ops::{elementwise as ew, layout, pool};
use crate::{Result, Tensor};

/// FiLM: `(1 + gamma) x + beta` per channel, gamma and beta from the language embedding through a
/// zero-initialised Linear (so training starts from the plain ResNet).
#[derive(Clone, Debug)]
pub struct Film {
    proj: Linear,
    channels: usize,
}

impl Film {
    /// FiLM for `channels` channels from a `cond_dim` language vector.
    pub fn new(b: &Builder, cond_dim: usize, channels: usize) -> Result<Film> {
        Ok(Film { proj: Linear::zeros(b, cond_dim, 2 * channels, true)?, channels })
    }

    /// `x [B, C, H, W]`, `lang [B, cond_dim]`.
    pub fn forward(&self, x: &Tensor, lang: &Tensor) -> Result<Tensor> {
        let gb = self.proj.forward(lang)?; // [B, 2C]
        let bsz = gb.shape()[0];
        let c = self.channels;
        let gamma = layout::reshape(&layout::slice(&gb, 1, 0, c)?, &[bsz, c, 1, 1])?;
        let beta = layout::reshape(&layout::slice(&gb, 1, c, 2 * c)?, &[bsz, c, 1, 1])?;
        let scaled = ew::mul(x, &ew::add_scalar(&gamma, 1.0)?)?;
        ew::add(&scaled, &beta)
    }
}

/// ResNet's basic block: two 3x3 convs with batch norm, a 1x1 projection on the skip when the
/// shape changes.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    conv2: Conv2d,
    bn2: BatchNorm2d,
    down: Option<(Conv2d, BatchNorm2d)>,
}

impl BasicBlock {
    /// A block from `cin` to `cout` channels with the first conv at `stride`.
    pub fn new(b: &Builder, cin: usize, cout: usize, stride: usize) -> Result<BasicBlock> {
        let down = if stride != 1 || cin != cout {
            Some((Conv2d::new(&b.pp("downsample.0"), cin, cout, 1, stride, 0, false)?, BatchNorm2d::new(&b.pp("downsample.1"), cout)?))
        } else {
            None
        };
        Ok(BasicBlock {
            conv1: Conv2d::new(&b.pp("conv1"), cin, cout, 3, stride, 1, false)?,
            bn1: BatchNorm2d::new(&b.pp("bn1"), cout)?,
            conv2: Conv2d::new(&b.pp("conv2"), cout, cout, 3, 1, 1, false)?,
            bn2: BatchNorm2d::new(&b.pp("bn2"), cout)?,
            down,
        })
    }

    /// `x [B, cin, H, W] -> [B, cout, H/stride, W/stride]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = ew::relu(&self.bn1.forward(&self.conv1.forward(x)?, train)?)?;
        let h = self.bn2.forward(&self.conv2.forward(&h)?, train)?;
        let skip = match &self.down {
            Some((conv, bn)) => bn.forward(&conv.forward(x)?, train)?,
            None => x.clone(),
        };
        ew::relu(&ew::add(&h, &skip)?)
    }
}

/// The four stages' outputs of one view.
pub struct ResNetFeatures {
    /// Stage 3 map `[B, 4w, S/16, S/16]` (8x8 at 128 px).
    pub stage3: Tensor,
    /// Stage 4 map `[B, 8w, S/32, S/32]` (4x4 at 128 px).
    pub stage4: Tensor,
}

/// ResNet-18 (widths w, 2w, 4w, 8w) with FiLM after each stage.
#[derive(Clone, Debug)]
pub struct FilmResNet18 {
    stem: Conv2d,
    stem_bn: BatchNorm2d,
    stages: Vec<Vec<BasicBlock>>,
    films: Vec<Film>,
    /// Channels of each stage.
    pub widths: [usize; 4],
}

impl FilmResNet18 {
    /// A network of base width `w` conditioned on a `cond_dim` vector.
    pub fn new(b: &Builder, w: usize, cond_dim: usize) -> Result<FilmResNet18> {
        let widths = [w, 2 * w, 4 * w, 8 * w];
        let mut stages = Vec::new();
        let mut films = Vec::new();
        let mut cin = w;
        for (i, &cout) in widths.iter().enumerate() {
            let sb = b.pp(format!("layer{}", i + 1));
            let stride = if i == 0 { 1 } else { 2 };
            stages.push(vec![BasicBlock::new(&sb.pp(0), cin, cout, stride)?, BasicBlock::new(&sb.pp(1), cout, cout, 1)?]);
            films.push(Film::new(&b.pp(format!("film{}", i + 1)), cond_dim, cout)?);
            cin = cout;
        }
        Ok(FilmResNet18 {
            stem: Conv2d::new(&b.pp("conv1"), 3, w, 7, 2, 3, false)?,
            stem_bn: BatchNorm2d::new(&b.pp("bn1"), w)?,
            stages,
            films,
            widths,
        })
    }

    /// `img [B, 3, S, S]`, `lang [B, cond_dim]` -> stage 3 and 4 maps.
    pub fn forward(&self, img: &Tensor, lang: &Tensor, train: bool) -> Result<ResNetFeatures> {
        let x = ew::relu(&self.stem_bn.forward(&self.stem.forward(img)?, train)?)?;
        let (mut x, _) = pool::max_pool2d(&x, 3, 2, 1)?;
        let mut stage3 = None;
        for (i, (blocks, film)) in self.stages.iter().zip(&self.films).enumerate() {
            for blk in blocks {
                x = blk.forward(&x, train)?;
            }
            x = film.forward(&x, lang)?;
            if i == 2 {
                stage3 = Some(x.clone());
            }
        }
        Ok(ResNetFeatures { stage3: stage3.expect("four stages"), stage4: x })
    }
}

/// Tokens of one view from its ResNet maps: a global token and, optionally, local tokens.
fn view_tokens(f: &ResNetFeatures, global: &Linear, local: Option<&Linear>, kind: ImageTokens) -> Result<Tensor> {
    let bsz = f.stage4.shape()[0];
    let g = global.forward(&pool::global_avg_pool(&f.stage4)?)?; // [B, D]
    let d = g.shape()[1];
    let g = layout::reshape(&g, &[bsz, 1, d])?;
    let map = match kind {
        ImageTokens::Global => return Ok(g),
        ImageTokens::Local8x8 => &f.stage3,
        ImageTokens::Local4x4 => &f.stage4,
    };
    let (c, h, w) = (map.shape()[1], map.shape()[2], map.shape()[3]);
    let flat = layout::permute(&layout::reshape(map, &[bsz, c, h * w])?, &[0, 2, 1])?; // [B, HW, C]
    let loc = local.expect("local projection exists for local tokens").forward(&flat)?; // [B, HW, D]
    layout::concat(&[&g, &loc], 1)
}

/// All views' encoders and the token projections.
#[derive(Clone, Debug)]
pub struct ImageEncoder {
    nets: Vec<FilmResNet18>,
    global_proj: Vec<Linear>,
    local_proj: Vec<Option<Linear>>,
    /// Learned position embedding of the tokens of all views `[1, T, D]`.
    pos: crate::nn::Param,
    tokens: ImageTokens,
    lang_proj: Linear,
    /// The stored views read (`FpvNetConfig::views`), one net each.
    views: Vec<usize>,
    /// Views in the input (`model.cameras`).
    cameras: usize,
    /// Token width.
    pub dim: usize,
}

impl ImageEncoder {
    /// Tokens per view for FPV-Net's token kind `f.image_tokens` at the image size `m.image_size`.
    pub fn tokens_per_view(m: &ModelConfig, f: &FpvNetConfig) -> usize {
        match f.image_tokens {
            ImageTokens::Global => 1,
            ImageTokens::Local8x8 => 1 + (m.image_size / 16).pow(2),
            ImageTokens::Local4x4 => 1 + (m.image_size / 32).pow(2),
        }
    }

    /// The encoder for the image size and text width of `m` and FPV-Net's views, ResNet width and
    /// token kind `f`, at token width `dim`. A view's weights are named by its stored index.
    pub fn new(b: &Builder, m: &ModelConfig, f: &FpvNetConfig, dim: usize) -> Result<ImageEncoder> {
        let mut nets = Vec::new();
        let mut global_proj = Vec::new();
        let mut local_proj = Vec::new();
        // FiLM is conditioned on the projected language token, shared by all views.
        let lang_proj = Linear::new(&b.pp("lang_proj"), m.text_dim, dim, true)?;
        let views = f.views(m);
        for &v in &views {
            let vb = b.pp(format!("views.{v}"));
            let net = FilmResNet18::new(&vb.pp("resnet"), f.resnet_width, dim)?;
            global_proj.push(Linear::new(&vb.pp("global_proj"), net.widths[3], dim, true)?);
            local_proj.push(match f.image_tokens {
                ImageTokens::Global => None,
                ImageTokens::Local8x8 => Some(Linear::new(&vb.pp("local_proj"), net.widths[2], dim, true)?),
                ImageTokens::Local4x4 => Some(Linear::new(&vb.pp("local_proj"), net.widths[3], dim, true)?),
            });
            nets.push(net);
        }
        let total = views.len() * Self::tokens_per_view(m, f);
        let pos = b.weight("pos_embed", &[1, total, dim], crate::nn::Init::Normal(0.02))?;
        Ok(ImageEncoder { nets, global_proj, local_proj, pos, tokens: f.image_tokens, lang_proj, views, cameras: m.cameras, dim })
    }

    /// `images [B, V, 3, S, S]` (all `model.cameras` views, normalised), `lang [B, text_dim]` ->
    /// tokens `[B, V' T, D]` of the `V'` views read.
    pub fn forward(&self, images: &Tensor, lang: &Tensor, train: bool) -> Result<Tensor> {
        let s = images.shape().to_vec();
        if s.len() != 5 || s[1] != self.cameras || s[2] != 3 {
            return Err(crate::Error::shape(
                "image_encoder",
                format!("expected images [B, {}, 3, S, S], found {s:?}", self.cameras),
            ));
        }
        let lang_tok = self.lang_proj.forward(lang)?;
        let mut per_view = Vec::new();
        for (i, (net, &v)) in self.nets.iter().zip(&self.views).enumerate() {
            let img = layout::reshape(&layout::slice(images, 1, v, v + 1)?, &[s[0], s[2], s[3], s[4]])?;
            let f = net.forward(&img, &lang_tok, train)?;
            per_view.push(view_tokens(&f, &self.global_proj[i], self.local_proj[i].as_ref(), self.tokens)?);
        }
        let refs: Vec<&Tensor> = per_view.iter().collect();
        ew::add(&layout::concat(&refs, 1)?, &self.pos.value())
    }
}
