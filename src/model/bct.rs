//! The BC-Transformer baseline (robomimic's BC-Transformer-GMM; docs/DESIGN.md §4, "Baselines"), built
//! from `model.architecture = "bc_transformer"` and the `[bct]` section.
//!
//! * **Per frame and view**: a FiLM-ResNet-18 trunk ([`FilmResNet18`], base width
//!   `bct.resnet_width`, one per view; FiLM from the projected language embedding, shared by
//!   the views, as in `model::image`), then robomimic's `SpatialSoftmax` on the last stage's map
//!   ([`SpatialSoftmax`]: a 1x1 conv to `bct.keypoints` channels, a softmax over the H*W
//!   positions per channel, the expected (x, y) in [-1, 1]) and a Linear to `bct.feature_dim`.
//! * **Frame token**: `Linear([view features..., proprio, text embedding]) -> bct.width`, plus a
//!   learned position embedding of the frame's place in the context.
//! * **Causal GPT** over the `bct.context` frames: `bct.layers` pre-LN [`TransformerBlock`]s
//!   (`bct.heads` heads, GELU MLP 4x) with a causal mask (frame i attends to frames 0..=i), then a
//!   final LayerNorm.
//! * **GMM head** per frame (robomimic's `GMMActorNetwork`): `bct.modes` components with means,
//!   std = softplus(raw) + `bct.min_std` and mixture logits. The loss is the mean over frames and
//!   batch of `-log p(a_t | frames up to t)` of each frame's own normalised action
//!   (robomimic's `supervise_all_steps = True`), see [`gmm_log_prob`].
//! * **Acting**: the last frame's mixture; the action is the mean of its most likely component
//!   (deterministic). robomimic's low-noise evaluation shrinks every std to 1e-4 and samples,
//!   which picks a component at random by its weight; taking the argmax component is its
//!   deterministic limit.
//!
//! Differences from robomimic, on purpose:
//! - the means are **not** tanh-squashed: robomimic's actions lie in [-1, 1], while this crate
//!   z-scores actions with dataset statistics, so normalised actions routinely exceed 1 and a
//!   tanh would make them unreachable;
//! - no dropout (robomimic uses 0.1 on embeddings, attention and block outputs);
//! - the trunk is this crate's language-conditioned FiLM-ResNet-18 (docs/DESIGN.md §4), and the text
//!   embedding is also part of every frame token, so that one model serves several tasks;
//! - it has no diffusion: [`BcTransformer::loss`] is the GMM negative log-likelihood.
//!
//! Input layout: an [`Observation`] with a frame history of exactly `bct.context` frames per
//! sample (`images [B * C, V, 3, S, S]`, `proprio [B * C, P]`, `lang [B, T]`, oldest frame first;
//! see [`Observation`]); actions for the loss are the per-frame actions `[B, C, A]`.
//!
//! Parameter names: `lang_proj`, `views.{v}.resnet`, `views.{v}.spatial_softmax.conv`,
//! `views.{v}.proj`, `frame_proj`, `pos_embed`, `blocks.{i}`, `final_norm`,
//! `gmm.{mean,scale,logits}`.

use super::config::{Architecture, BctConfig, Config};
use super::observation::Observation;
use super::image::FilmResNet18;
use crate::nn::{Builder, Conv2d, Init, LayerNorm, Linear, Param, ParamStore, TransformerBlock};
use crate::ops::{elementwise as ew, layout, matmul, reduce, softmax};
use crate::{Device, Error, Result, Tensor};

/// `ln(2 pi) / 2`, the Gaussian's normalising constant per dimension.
const HALF_LN_2PI: f32 = 0.918_938_5;

/// `n` evenly spaced values from -1 to 1 (`torch.linspace(-1, 1, n)`: `[-1]` for n = 1).
fn linspace(n: usize) -> Vec<f32> {
    (0..n).map(|i| if n == 1 { -1.0 } else { -1.0 + 2.0 * i as f32 / (n - 1) as f32 }).collect()
}

/// The expected (x, y) of each channel's softmax over positions: `maps [N, K, H, W]` ->
/// `[N, 2K]`, keypoint k at columns `2k` (x, along W) and `2k + 1` (y, along H), coordinates in
/// [-1, 1] (robomimic's `SpatialSoftmax` with temperature 1). Composed from reshape, softmax
/// and a matmul with the fixed coordinate grid `[H*W, 2]`.
pub fn spatial_softmax_points(maps: &Tensor) -> Result<Tensor> {
    let s = maps.shape();
    if s.len() != 4 || s[2] * s[3] == 0 {
        return Err(Error::shape("spatial_softmax", format!("expected maps [N, K, H, W] with H, W >= 1, found {s:?}")));
    }
    let (n, k, h, w) = (s[0], s[1], s[2], s[3]);
    let (xs, ys) = (linspace(w), linspace(h));
    let grid: Vec<f32> = (0..h * w).flat_map(|p| [xs[p % w], ys[p / w]]).collect();
    let grid = Tensor::from_vec(grid, &[h * w, 2], maps.device())?;
    let attn = softmax::softmax(&layout::reshape(maps, &[n * k, h * w])?)?;
    layout::reshape(&matmul::matmul(&attn, &grid)?, &[n, 2 * k])
}

/// robomimic's `SpatialSoftmax`: a 1x1 conv to `keypoints` channels, then
/// [`spatial_softmax_points`].
#[derive(Clone, Debug)]
pub struct SpatialSoftmax {
    conv: Conv2d,
    /// Keypoints (output width is twice this).
    pub keypoints: usize,
}

impl SpatialSoftmax {
    /// Keypoints from a `channels`-channel map.
    pub fn new(b: &Builder, channels: usize, keypoints: usize) -> Result<SpatialSoftmax> {
        Ok(SpatialSoftmax { conv: Conv2d::new(&b.pp("conv"), channels, keypoints, 1, 1, 0, true)?, keypoints })
    }

    /// `map [N, C, H, W] -> [N, 2 keypoints]`.
    pub fn forward(&self, map: &Tensor) -> Result<Tensor> {
        spatial_softmax_points(&self.conv.forward(map)?)
    }
}

/// One view's encoder: FiLM-ResNet-18, spatial softmax on its last stage, Linear to the feature.
#[derive(Clone, Debug)]
struct ViewEncoder {
    resnet: FilmResNet18,
    pool: SpatialSoftmax,
    proj: Linear,
}

impl ViewEncoder {
    fn new(b: &Builder, c: &BctConfig) -> Result<ViewEncoder> {
        let resnet = FilmResNet18::new(&b.pp("resnet"), c.resnet_width, c.width)?;
        let pool = SpatialSoftmax::new(&b.pp("spatial_softmax"), resnet.widths[3], c.keypoints)?;
        Ok(ViewEncoder { proj: Linear::new(&b.pp("proj"), 2 * c.keypoints, c.feature_dim, true)?, resnet, pool })
    }

    /// `img [N, 3, S, S]`, FiLM condition `cond [N, width]` -> `[N, feature_dim]`.
    fn forward(&self, img: &Tensor, cond: &Tensor, train: bool) -> Result<Tensor> {
        let f = self.resnet.forward(img, cond, train)?;
        self.proj.forward(&self.pool.forward(&f.stage4)?)
    }
}

/// A Gaussian mixture over actions, one per row: `means` and `stds` `[N, K, A]`, `logits [N, K]`.
#[derive(Clone, Debug)]
pub struct Gmm {
    /// Component means.
    pub means: Tensor,
    /// Component standard deviations (positive).
    pub stds: Tensor,
    /// Unnormalised mixture weights.
    pub logits: Tensor,
}

/// `log p(a)` of each row under its mixture: `actions [N, A]` -> `[N]`, where
/// `log p = logsumexp_k (log_softmax(logits)_k + sum_d log N(a_d; mu_kd, std_kd))`, with the
/// logsumexp stabilised by the row maximum (held constant: its gradient cancels). Differentiable in
/// the means, stds and logits.
pub fn gmm_log_prob(gmm: &Gmm, actions: &Tensor) -> Result<Tensor> {
    let ms = gmm.means.shape();
    if ms.len() != 3 || gmm.stds.shape() != ms || gmm.logits.shape() != [ms[0], ms[1]] || actions.shape() != [ms[0], ms[2]] {
        return Err(Error::shape(
            "gmm_log_prob",
            format!(
                "expected means and stds [N, K, A], logits [N, K], actions [N, A]; found means {ms:?}, stds {:?}, logits {:?}, actions {:?}",
                gmm.stds.shape(),
                gmm.logits.shape(),
                actions.shape()
            ),
        ));
    }
    let (n, a) = (ms[0], ms[2]);
    let x = layout::reshape(actions, &[n, 1, a])?;
    let z = ew::div(&ew::sub(&x, &gmm.means)?, &gmm.stds)?;
    // log N = -z^2 / 2 - ln std - ln(2 pi) / 2, summed over the action dimensions.
    let log_n = ew::sub(&ew::mul_scalar(&ew::square(&z)?, -0.5)?, &ew::log(&gmm.stds)?)?;
    let comp = ew::add_scalar(&reduce::sum(&log_n, 2, false)?, -HALF_LN_2PI * a as f32)?; // [N, K]
    let joint = ew::add(&comp, &softmax::log_softmax(&gmm.logits)?)?;
    let top = reduce::max(&joint, 1, true)?.0.detach(); // [N, 1]
    let lse = ew::log(&reduce::sum(&ew::exp(&ew::sub(&joint, &top)?)?, 1, true)?)?;
    layout::reshape(&ew::add(&lse, &top)?, &[n])
}

/// The mean negative log-likelihood `-mean_n log p(a_n)` (a `[1]` tensor), see [`gmm_log_prob`].
pub fn gmm_nll(gmm: &Gmm, actions: &Tensor) -> Result<Tensor> {
    let lp = gmm_log_prob(gmm, actions)?;
    let n = lp.numel().max(1) as f32;
    ew::mul_scalar(&reduce::sum_all(&lp)?, -1.0 / n)
}

/// The mean of each row's most likely component (the first on ties): `[N, A]` on the host.
pub fn gmm_mode_mean(gmm: &Gmm) -> Result<Vec<f32>> {
    let ms = gmm.means.shape();
    let (k, a) = (ms[1], ms[2]);
    let logits = gmm.logits.to_vec_f32()?;
    let means = gmm.means.to_vec_f32()?;
    let mut out = Vec::with_capacity(ms[0] * a);
    for (row, l) in logits.chunks_exact(k.max(1)).enumerate() {
        let best = l.iter().enumerate().fold(0, |best, (j, v)| if *v > l[best] { j } else { best });
        out.extend_from_slice(&means[(row * k + best) * a..(row * k + best + 1) * a]);
    }
    Ok(out)
}

/// robomimic's `GMMActorNetwork` head: three Linears from the transformer width.
#[derive(Clone, Debug)]
struct GmmHead {
    mean: Linear,
    scale: Linear,
    logits: Linear,
    modes: usize,
    action_dim: usize,
    min_std: f32,
}

impl GmmHead {
    /// `h [N, width]` -> the mixture of each row.
    fn forward(&self, h: &Tensor) -> Result<Gmm> {
        let (n, k, a) = (h.shape()[0], self.modes, self.action_dim);
        let means = layout::reshape(&self.mean.forward(h)?, &[n, k, a])?;
        let raw = layout::reshape(&self.scale.forward(h)?, &[n, k, a])?;
        let stds = ew::add_scalar(&ew::softplus(&raw)?, self.min_std)?;
        Ok(Gmm { means, stds, logits: self.logits.forward(h)? })
    }
}

/// The causal keep-mask `[C, C]` (U32, 1 = keep): frame i attends to frames 0..=i.
fn causal_mask(c: usize, device: Device) -> Result<Tensor> {
    let m: Vec<u32> = (0..c * c).map(|p| (p % c <= p / c) as u32).collect();
    Tensor::from_u32(m, &[c, c], device)
}

/// The BC-Transformer-GMM baseline; see the module doc.
pub struct BcTransformer {
    /// The configuration it was built from.
    pub cfg: Config,
    /// All parameters and buffers, named.
    pub store: ParamStore,
    lang_proj: Linear,
    views: Vec<ViewEncoder>,
    frame_proj: Linear,
    pos_embed: Param,
    blocks: Vec<TransformerBlock>,
    final_norm: LayerNorm,
    head: GmmHead,
}

impl BcTransformer {
    /// Builds the network for `cfg` (which must say `model.architecture = "bc_transformer"`) on
    /// `device`, with seeded initialisation.
    pub fn new(cfg: &Config, device: Device) -> Result<BcTransformer> {
        let (m, c) = (&cfg.model, &cfg.bct);
        // Before `validate`, which checks the sections of the architecture the config names.
        if m.architecture != Architecture::BcTransformer {
            return Err(Error::invalid(
                "bc_transformer",
                format!("expected a config with model.architecture = \"bc_transformer\", found {:?}", m.architecture),
            ));
        }
        cfg.validate("<model>").map_err(|e| Error::invalid("bc_transformer", e.to_string()))?;
        let store = ParamStore::new();
        let b = Builder::new(&store, device, cfg.train.seed);
        let views = (0..m.cameras).map(|v| ViewEncoder::new(&b.pp(format!("views.{v}")), c)).collect::<Result<Vec<_>>>()?;
        let blocks = (0..c.layers).map(|i| TransformerBlock::new(&b.pp(format!("blocks.{i}")), c.width, c.heads, 4)).collect::<Result<Vec<_>>>()?;
        let g = b.pp("gmm");
        let (k, a) = (c.modes, m.action_dim);
        Ok(BcTransformer {
            lang_proj: Linear::new(&b.pp("lang_proj"), m.text_dim, c.width, true)?,
            views,
            frame_proj: Linear::new(&b.pp("frame_proj"), m.cameras * c.feature_dim + m.proprio_dim + m.text_dim, c.width, true)?,
            pos_embed: b.weight("pos_embed", &[1, c.context, c.width], Init::Normal(0.02))?,
            blocks,
            final_norm: LayerNorm::new(&b.pp("final_norm"), c.width, 1e-5, true)?,
            head: GmmHead {
                mean: Linear::new(&g.pp("mean"), c.width, k * a, true)?,
                scale: Linear::new(&g.pp("scale"), c.width, k * a, true)?,
                logits: Linear::new(&g.pp("logits"), c.width, k, true)?,
                modes: k,
                action_dim: a,
                min_std: c.min_std,
            },
            cfg: cfg.clone(),
            store,
        })
    }

    /// Frames of history per sample (`bct.context`).
    pub fn context(&self) -> usize {
        self.cfg.bct.context
    }

    /// The transformer's output for every frame `[B, C, width]` (after the final LayerNorm);
    /// `train` selects batch-norm statistics.
    pub fn hidden(&self, obs: &Observation, train: bool) -> Result<Tensor> {
        let (m, c) = (&self.cfg.model, &self.cfg.bct);
        let frames = obs.frames()?;
        if frames != c.context {
            return Err(Error::shape(
                "bc_transformer",
                format!("expected a {}-frame history per sample (bct.context), found {frames} (proprio {:?}, lang {:?})", c.context, obs.proprio.shape(), obs.lang.shape()),
            ));
        }
        let bsz = obs.lang.shape()[0];
        let rows = bsz * frames;
        let images = obs.images.as_ref().ok_or_else(|| Error::invalid("bc_transformer", "the BC-Transformer needs images in the observation, found none"))?;
        let (s, want_lang, want_prop) = (m.image_size, [bsz, m.text_dim], [rows, m.proprio_dim]);
        if images.shape() != [rows, m.cameras, 3, s, s] || obs.lang.shape() != want_lang || obs.proprio.shape() != want_prop {
            return Err(Error::shape(
                "bc_transformer",
                format!(
                    "expected images [{rows}, {}, 3, {s}, {s}], lang {want_lang:?}, proprio {want_prop:?} (B = {bsz}, C = {frames}); found images {:?}, lang {:?}, proprio {:?}",
                    m.cameras,
                    images.shape(),
                    obs.lang.shape(),
                    obs.proprio.shape()
                ),
            ));
        }
        // One row of the text embedding (and its FiLM projection) per frame.
        let per_frame = |t: &Tensor| -> Result<Tensor> {
            let d = t.shape()[1];
            layout::reshape(&layout::broadcast_to(&layout::reshape(t, &[bsz, 1, d])?, &[bsz, frames, d])?, &[rows, d])
        };
        let lang = per_frame(&obs.lang)?;
        let film = per_frame(&self.lang_proj.forward(&obs.lang)?)?;
        let mut parts = Vec::with_capacity(self.views.len() + 2);
        for (v, enc) in self.views.iter().enumerate() {
            let img = layout::reshape(&layout::slice(images, 1, v, v + 1)?, &[rows, 3, s, s])?;
            parts.push(enc.forward(&img, &film, train)?);
        }
        parts.push(obs.proprio.clone());
        parts.push(lang);
        let refs: Vec<&Tensor> = parts.iter().collect();
        let tok = self.frame_proj.forward(&layout::concat(&refs, 1)?)?;
        let mut x = ew::add(&layout::reshape(&tok, &[bsz, frames, c.width])?, &self.pos_embed.value())?;
        let mask = causal_mask(frames, x.device())?;
        for blk in &self.blocks {
            x = blk.forward_masked(&x, Some(&mask))?;
        }
        self.final_norm.forward(&x)
    }

    /// The action mixture of every frame: `h [B, C, width]` from [`BcTransformer::hidden`] ->
    /// a [`Gmm`] with `B * C` rows (sample-major).
    pub fn mixture(&self, h: &Tensor) -> Result<Gmm> {
        let s = h.shape();
        self.head.forward(&layout::reshape(h, &[s[0] * s[1], s[2]])?)
    }

    /// The GMM negative log-likelihood of each frame's own normalised action `actions [B, C, A]`,
    /// averaged over frames and batch.
    pub fn loss(&self, obs: &Observation, actions: &Tensor) -> Result<Tensor> {
        let (c, a) = (self.cfg.bct.context, self.cfg.model.action_dim);
        let bsz = obs.lang.shape().first().copied().unwrap_or(0);
        if actions.shape() != [bsz, c, a] {
            return Err(Error::shape("bc_transformer", format!("expected per-frame actions [{bsz}, {c}, {a}] (B, bct.context, A), found {:?}", actions.shape())));
        }
        let gmm = self.mixture(&self.hidden(obs, true)?)?;
        gmm_nll(&gmm, &layout::reshape(actions, &[bsz * c, a])?)
    }

    /// The next normalised action `[B, 1, A]`: the mean of the most likely component of the last
    /// frame's mixture (deterministic; no autodiff).
    pub fn sample(&self, obs: &Observation) -> Result<Tensor> {
        crate::autograd::no_grad(|| {
            let h = self.hidden(obs, false)?;
            let (bsz, c, w) = (h.shape()[0], h.shape()[1], h.shape()[2]);
            let last = layout::reshape(&layout::slice(&h, 1, c - 1, c)?, &[bsz, w])?;
            let action = gmm_mode_mean(&self.head.forward(&last)?)?;
            Tensor::from_vec(action, &[bsz, 1, self.cfg.model.action_dim], h.device())
        })
    }
}
