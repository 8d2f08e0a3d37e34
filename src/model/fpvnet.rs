//! FPV-Net and the comparison models of the fusion study, as one network whose token and
//! condition assignment follows `FpvNetConfig::variant` (`fpvnet.variant`, docs/DESIGN.md §4):
//!
//! | variant | context tokens | condition c (besides sigma) |
//! | --- | --- | --- |
//! | pc_only | point, language, proprio | none |
//! | rgb_only | image, language, proprio | none |
//! | concat | point, image, language, proprio | none |
//! | cond_on_pc | image, language, proprio | point CLS |
//! | cond_on_rgb (FPV-Net) | point, language, proprio | image CLS |
//!
//! The denoiser is a transformer of DiT blocks over [context tokens, noisy action tokens] with
//! learned position embeddings; every block is AdaLN-conditioned on c = cond + sigma embedding.

use super::config::{CondVector, Config, FpvNetConfig, ModelConfig, PointEncoder as PointEncoderKind, Variant};
use super::image::ImageEncoder;
use super::point::PointEncoder;
use super::sugar::SugarEncoder;
use crate::diffusion::Edm;
use crate::nn::{sinusoidal_embedding, Builder, DitBlock, Init, LayerNorm, Linear, Param, ParamStore, TransformerBlock};
use crate::ops::{elementwise as ew, layout, reduce};
pub use super::observation::Observation;
use crate::{Device, Error, Result, Tensor};

/// Makes the condition vector from a modality's tokens: a CLS token through a small transformer,
/// or a max-pool over the tokens.
#[derive(Clone, Debug)]
pub struct CondHead {
    kind: CondVector,
    cls: Param,
    blocks: Vec<TransformerBlock>,
    dim: usize,
}

impl CondHead {
    /// A head of `layers` transformer blocks (for `Cls`).
    pub fn new(b: &Builder, kind: CondVector, dim: usize, heads: usize, mlp_ratio: usize, layers: usize) -> Result<CondHead> {
        let cls = b.weight("cls_token", &[1, 1, dim], Init::Normal(0.02))?;
        let mut blocks = Vec::new();
        if kind == CondVector::Cls {
            for i in 0..layers {
                blocks.push(TransformerBlock::new(&b.pp(format!("blocks.{i}")), dim, heads, mlp_ratio)?);
            }
        }
        Ok(CondHead { kind, cls, blocks, dim })
    }

    /// `tokens [B, T, D] -> [B, D]`.
    pub fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        let bsz = tokens.shape()[0];
        match self.kind {
            CondVector::Maxpool => Ok(reduce::max(tokens, 1, false)?.0),
            CondVector::Cls => {
                let cls = layout::broadcast_to(&self.cls.value(), &[bsz, 1, self.dim])?;
                let mut x = layout::concat(&[&cls, tokens], 1)?;
                for blk in &self.blocks {
                    x = blk.forward(&x)?;
                }
                layout::reshape(&layout::slice(&x, 1, 0, 1)?, &[bsz, self.dim])
            }
        }
    }
}

/// The configured point-patch encoder (`fpvnet.point_encoder`).
#[derive(Clone, Debug)]
enum PointTokens {
    Mlp(PointEncoder),
    Sugar(SugarEncoder),
}

impl PointTokens {
    fn new(b: &Builder, m: &ModelConfig, f: &FpvNetConfig, dim: usize) -> Result<PointTokens> {
        Ok(match f.point_encoder {
            PointEncoderKind::Mlp => PointTokens::Mlp(PointEncoder::new(b, m, f, dim)?),
            PointEncoderKind::Sugar => PointTokens::Sugar(SugarEncoder::new(b, m, f, dim)?),
        })
    }

    /// `cloud [B, N, C] -> [B, G, D]`.
    fn forward(&self, cloud: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            PointTokens::Mlp(e) => e.forward(cloud),
            PointTokens::Sugar(e) => e.forward(cloud, train),
        }
    }
}

/// The policy network: encoders, fusion and the DiT denoiser.
pub struct FpvNet {
    /// The configuration it was built from.
    pub cfg: Config,
    /// All parameters and buffers, named.
    pub store: ParamStore,
    points: Option<PointTokens>,
    images: Option<ImageEncoder>,
    cond_head: Option<CondHead>,
    lang_proj: Linear,
    proprio_proj: Linear,
    action_in: Linear,
    sigma_mlp: (Linear, Linear),
    pos_embed: Param,
    blocks: Vec<DitBlock>,
    final_norm: LayerNorm,
    action_out: Linear,
    context_len: usize,
    edm: Edm,
    /// `fpvnet.point_lang_film`: language -> `[gamma, beta]` for the point tokens.
    point_film: Option<Linear>,
    /// `fpvnet.lang_cond`: language -> a term of the AdaLN condition.
    lang_cond: Option<Linear>,
    /// `fpvnet.aux_goal`: [condition vector, instruction token] -> the demo's final hand position.
    goal_head: Option<(Linear, Linear)>,
}

impl FpvNet {
    /// Builds the network for `cfg` (its `[model]` interface and `[fpvnet]` sizes) on `device`
    /// with seeded initialisation.
    pub fn new(cfg: &Config, device: Device) -> Result<FpvNet> {
        cfg.validate("<model>").map_err(|e| Error::invalid("fpvnet", e.to_string()))?;
        let (m, f) = (&cfg.model, &cfg.fpvnet);
        // `validate` checks [fpvnet] only for an fpvnet config; the sizes must fit whatever it says.
        f.check(m).map_err(|e| Error::invalid("fpvnet", e))?;
        let store = ParamStore::new();
        let b = Builder::new(&store, device, cfg.train.seed);
        let d = f.embed_dim;
        let use_points = matches!(f.variant, Variant::PcOnly | Variant::Concat | Variant::CondOnPc | Variant::CondOnRgb);
        let use_images = matches!(f.variant, Variant::RgbOnly | Variant::Concat | Variant::CondOnPc | Variant::CondOnRgb);
        let points = use_points.then(|| PointTokens::new(&b.pp("point_encoder"), m, f, d)).transpose()?;
        let images = use_images.then(|| ImageEncoder::new(&b.pp("image_encoder"), m, f, d)).transpose()?;
        let cond_head = matches!(f.variant, Variant::CondOnPc | Variant::CondOnRgb)
            .then(|| CondHead::new(&b.pp("cond_head"), f.cond_vector, d, f.heads, f.mlp_ratio, f.cond_layers))
            .transpose()?;
        let n_point = f.num_groups;
        let n_image = f.views(m).len() * ImageEncoder::tokens_per_view(m, f);
        let context_len = 2 + match f.variant {
            Variant::PcOnly | Variant::CondOnRgb => n_point,
            Variant::RgbOnly | Variant::CondOnPc => n_image,
            Variant::Concat => n_point + n_image,
        };
        let total = context_len + m.horizon;
        let mut blocks = Vec::new();
        for i in 0..f.blocks {
            blocks.push(DitBlock::new(&b.pp(format!("blocks.{i}")), d, f.heads, f.mlp_ratio)?);
        }
        Ok(FpvNet {
            points,
            images,
            cond_head,
            lang_proj: Linear::new(&b.pp("lang_proj"), m.text_dim, d, true)?,
            proprio_proj: Linear::new(&b.pp("proprio_proj"), m.proprio_dim, d, true)?,
            action_in: Linear::new(&b.pp("action_in"), m.action_dim, d, true)?,
            sigma_mlp: (Linear::new(&b.pp("sigma_mlp.0"), d, d, true)?, Linear::new(&b.pp("sigma_mlp.2"), d, d, true)?),
            pos_embed: b.weight("pos_embed", &[1, total, d], Init::Normal(0.02))?,
            blocks,
            final_norm: LayerNorm::new(&b.pp("final_norm"), d, 1e-6, true)?,
            action_out: Linear::zeros(&b.pp("action_out"), d, m.action_dim, true)?,
            context_len,
            edm: Edm {
                sigma_data: cfg.diffusion.sigma_data,
                sigma_min: cfg.diffusion.sigma_min,
                sigma_max: cfg.diffusion.sigma_max,
                log_loc: cfg.diffusion.sigma_loc,
                log_scale: cfg.diffusion.sigma_scale,
            },
            // Built last, so that it leaves every other parameter's initialisation as it was.
            point_film: f.point_lang_film.then(|| Linear::zeros(&b.pp("point_film"), m.text_dim, 2 * d, true)).transpose()?,
            lang_cond: f.lang_cond.then(|| Linear::zeros(&b.pp("lang_cond"), m.text_dim, d, true)).transpose()?,
            goal_head: (f.aux_goal > 0.0)
                .then(|| -> Result<(Linear, Linear)> { Ok((Linear::new(&b.pp("goal_head.0"), 2 * d, d, true)?, Linear::new(&b.pp("goal_head.2"), d, 3, true)?)) })
                .transpose()?,
            cfg: cfg.clone(),
            store,
        })
    }

    /// The SUGAR point encoder, when the config chose it (e.g. to write its weights with
    /// [`SugarEncoder::save_weights`]).
    pub fn sugar_encoder(&self) -> Option<&SugarEncoder> {
        match &self.points {
            Some(PointTokens::Sugar(e)) => Some(e),
            _ => None,
        }
    }

    /// Sets `fpvnet.lang_guidance` (classifier-free guidance on the instruction at sampling;
    /// `fpv eval --lang-guidance`): an error naming the field when the config refuses the value.
    pub fn set_lang_guidance(&mut self, w: f32) -> Result<()> {
        let mut f = self.cfg.fpvnet.clone();
        f.lang_guidance = w;
        f.check(&self.cfg.model).map_err(|e| Error::invalid("fpvnet", e))?;
        self.cfg.fpvnet = f;
        Ok(())
    }

    /// The EDM parameters the network was configured with.
    pub fn edm(&self) -> &Edm {
        &self.edm
    }

    /// Encodes an observation into context tokens `[B, T, D]` and the condition vector `[B, D]`
    /// (none for variants without one, unless `fpvnet.lang_cond` adds the instruction). Run once per chunk; the denoiser reuses it every step.
    pub fn encode(&self, obs: &Observation, train: bool) -> Result<(Tensor, Option<Tensor>)> {
        obs.expect_single_frame("fpvnet")?;
        let f = &self.cfg.fpvnet;
        let bsz = obs.lang.shape()[0];
        let d = f.embed_dim;
        let need = |t: &Option<Tensor>, what: &str| -> Result<Tensor> {
            t.clone().ok_or_else(|| Error::invalid("fpvnet", format!("variant {:?} needs {what} in the observation", f.variant)))
        };
        let lang_tok = layout::reshape(&self.lang_proj.forward(&obs.lang)?, &[bsz, 1, d])?;
        let prop_tok = layout::reshape(&self.proprio_proj.forward(&obs.proprio)?, &[bsz, 1, d])?;
        let pt = match &self.points {
            Some(enc) => Some(enc.forward(&need(&obs.points, "points")?, train)?),
            None => None,
        };
        let pt = match (pt, &self.point_film) {
            (Some(p), Some(film)) => {
                let gb = film.forward(&obs.lang)?;
                let gamma = layout::reshape(&layout::slice(&gb, 1, 0, d)?, &[bsz, 1, d])?;
                let beta = layout::reshape(&layout::slice(&gb, 1, d, 2 * d)?, &[bsz, 1, d])?;
                Some(ew::add(&ew::mul(&p, &ew::add_scalar(&gamma, 1.0)?)?, &beta)?)
            }
            (p, _) => p,
        };
        let it = match &self.images {
            Some(enc) => Some(enc.forward(&need(&obs.images, "images")?, &obs.lang, train)?),
            None => None,
        };
        let (ctx_modal, cond) = match f.variant {
            Variant::PcOnly => (vec![pt.unwrap()], None),
            Variant::RgbOnly => (vec![it.unwrap()], None),
            Variant::Concat => (vec![pt.unwrap(), it.unwrap()], None),
            Variant::CondOnPc => {
                let c = self.cond_head.as_ref().unwrap().forward(pt.as_ref().unwrap())?;
                (vec![it.unwrap()], Some(c))
            }
            Variant::CondOnRgb => {
                let c = self.cond_head.as_ref().unwrap().forward(it.as_ref().unwrap())?;
                (vec![pt.unwrap()], Some(c))
            }
        };
        let cond = match (&self.lang_cond, cond) {
            (Some(lc), Some(c)) => Some(ew::add(&c, &lc.forward(&obs.lang)?)?),
            (Some(lc), None) => Some(lc.forward(&obs.lang)?),
            (None, c) => c,
        };
        let mut parts: Vec<&Tensor> = ctx_modal.iter().collect();
        parts.push(&lang_tok);
        parts.push(&prop_tok);
        Ok((layout::concat(&parts, 1)?, cond))
    }

    /// The raw network F(c_in x, c_noise): `x_in [B, H, A]`, `c_noise [B]` -> `[B, H, A]`.
    pub fn network(&self, ctx: &Tensor, cond: Option<&Tensor>, x_in: &Tensor, c_noise: &Tensor) -> Result<Tensor> {
        let m = &self.cfg.model;
        let (bsz, h) = (x_in.shape()[0], m.horizon);
        if x_in.shape() != [bsz, h, m.action_dim] {
            return Err(Error::shape("fpvnet", format!("expected actions [B, {h}, {}], found {:?}", m.action_dim, x_in.shape())));
        }
        let act = self.action_in.forward(x_in)?;
        let mut x = ew::add(&layout::concat(&[ctx, &act], 1)?, &self.pos_embed.value())?;
        let s = sinusoidal_embedding(c_noise, self.cfg.fpvnet.embed_dim, 10_000.0)?;
        let mut c = self.sigma_mlp.1.forward(&ew::silu(&self.sigma_mlp.0.forward(&s)?)?)?;
        if let Some(cond) = cond {
            c = ew::add(&c, cond)?;
        }
        for blk in &self.blocks {
            x = blk.forward(&x, &c)?;
        }
        let a = layout::slice(&x, 1, self.context_len, self.context_len + h)?;
        self.action_out.forward(&self.final_norm.forward(&a)?)
    }

    /// The EDM training loss of clean normalised action chunks `actions [B, H, A]`.
    pub fn loss<R: rand::Rng + ?Sized>(&self, obs: &Observation, actions: &Tensor, rng: &mut R) -> Result<Tensor> {
        let p = self.cfg.fpvnet.lang_dropout;
        let dropped;
        let obs = if p > 0.0 {
            // Classifier-free guidance's training half: some samples see the null instruction.
            let (bsz, dim) = (obs.lang.shape()[0], obs.lang.shape()[1]);
            let keep: Vec<f32> = (0..bsz).flat_map(|_| std::iter::repeat_n(if rng.random::<f32>() < p { 0.0 } else { 1.0 }, dim)).collect();
            let mask = Tensor::from_vec(keep, &[bsz, dim], obs.lang.device())?;
            dropped = Observation { lang: ew::mul(&obs.lang, &mask)?, ..obs.clone() };
            &dropped
        } else {
            obs
        };
        let (ctx, cond) = self.encode(obs, true)?;
        let loss = self.edm.loss(actions, rng, crate::diffusion::LossWeighting::Edm, |x, cn| self.network(&ctx, cond.as_ref(), x, cn))?;
        let w = self.cfg.fpvnet.aux_goal;
        match (&obs.goal, w > 0.0) {
            (Some(goal), true) => ew::add(&loss, &ew::mul_scalar(&self.goal_loss(&ctx, cond.as_ref(), goal)?, w)?),
            (None, true) => Err(Error::invalid("fpvnet", "fpvnet.aux_goal > 0 needs the demos' goals in the observation (Observation::goal)")),
            _ => Ok(loss),
        }
    }

    /// `fpvnet.aux_goal`'s head: the predicted normalised final hand position `[B, 3]` from the
    /// condition vector and the instruction's context token (`ctx` and `cond` from
    /// [`FpvNet::encode`]).
    pub fn goal_prediction(&self, ctx: &Tensor, cond: Option<&Tensor>) -> Result<Tensor> {
        let (l1, l2) = self.goal_head.as_ref().ok_or_else(|| Error::invalid("fpvnet", "the goal head exists only with fpvnet.aux_goal > 0"))?;
        let cond = cond.ok_or_else(|| Error::invalid("fpvnet", "the goal head needs a condition vector"))?;
        let (bsz, t, d) = (ctx.shape()[0], ctx.shape()[1], ctx.shape()[2]);
        // The context ends with [instruction token, proprio token].
        let lang = layout::reshape(&layout::slice(ctx, 1, t - 2, t - 1)?, &[bsz, d])?;
        l2.forward(&ew::silu(&l1.forward(&layout::concat(&[cond, &lang], 1)?)?)?)
    }

    /// The weighted squared error of [`FpvNet::goal_prediction`] against `goal [B, 4]` (xyz and
    /// a weight, [`Observation::goal`]): `sum_b w_b |pred_b - xyz_b|^2 / (3 B)`.
    pub fn goal_loss(&self, ctx: &Tensor, cond: Option<&Tensor>, goal: &Tensor) -> Result<Tensor> {
        let bsz = ctx.shape()[0];
        if goal.shape() != [bsz, 4] {
            return Err(Error::shape("fpvnet", format!("expected goals [{bsz}, 4] (xyz, weight), found {:?}", goal.shape())));
        }
        let pred = self.goal_prediction(ctx, cond)?;
        let err = ew::square(&ew::sub(&pred, &layout::slice(goal, 1, 0, 3)?)?)?;
        let weighted = ew::mul(&err, &layout::slice(goal, 1, 3, 4)?)?;
        ew::mul_scalar(&reduce::sum_all(&weighted)?, 1.0 / (3 * bsz) as f32)
    }

    /// Samples normalised action chunks `[B, H, A]` from an ensemble: the DDIM steps of
    /// `members[0]`'s config, each denoiser output the mean of every member's (each encodes the
    /// observation once per chunk, as [`FpvNet::sample`] does). The members must share the
    /// `[model]` and `[diffusion]` sections and the data statistics ([`super::Policy::ensemble`]
    /// checks the first two, `fpv eval --ensemble` the third). [`FpvNet::sample`] without
    /// guidance is the ensemble of the model alone.
    pub fn sample_ensemble<R: rand::Rng + ?Sized>(members: &[&FpvNet], obs: &Observation, rng: &mut R) -> Result<Tensor> {
        let first = *members.first().ok_or_else(|| Error::invalid("fpvnet", "an ensemble of no members".to_string()))?;
        crate::autograd::no_grad(|| {
            let encoded = members.iter().map(|m| m.encode(obs, false)).collect::<Result<Vec<_>>>()?;
            let m = &first.cfg.model;
            let shape = [obs.lang.shape()[0], m.horizon, m.action_dim];
            let scale = 1.0 / members.len() as f32;
            crate::diffusion::sample(&first.edm, &shape, first.cfg.diffusion.sampling_steps, encoded[0].0.device(), rng, |x, cn| {
                let mut sum = first.network(&encoded[0].0, encoded[0].1.as_ref(), x, cn)?;
                for (net, (ctx, cond)) in members.iter().zip(&encoded).skip(1) {
                    sum = ew::add(&sum, &net.network(ctx, cond.as_ref(), x, cn)?)?;
                }
                if members.len() == 1 { Ok(sum) } else { ew::mul_scalar(&sum, scale) }
            })
        })
    }

    /// Samples normalised action chunks `[B, H, A]` with the configured DDIM steps (no autodiff).
    pub fn sample<R: rand::Rng + ?Sized>(&self, obs: &Observation, rng: &mut R) -> Result<Tensor> {
        let w = self.cfg.fpvnet.lang_guidance;
        if w == 1.0 {
            return Self::sample_ensemble(&[self], obs, rng);
        }
        crate::autograd::no_grad(|| {
            let (ctx, cond) = self.encode(obs, false)?;
            let m = &self.cfg.model;
            let bsz = obs.lang.shape()[0];
            let shape = [bsz, m.horizon, m.action_dim];
            // Classifier-free guidance: D(null) + w (D(instruction) - D(null)), the null
            // instruction encoded once per chunk like the real one.
            let null = Observation { lang: Tensor::zeros(obs.lang.shape(), obs.lang.device())?, ..obs.clone() };
            let (ctx_u, cond_u) = self.encode(&null, false)?;
            crate::diffusion::sample(&self.edm, &shape, self.cfg.diffusion.sampling_steps, ctx.device(), rng, |x, cn| {
                let dc = self.network(&ctx, cond.as_ref(), x, cn)?;
                let du = self.network(&ctx_u, cond_u.as_ref(), x, cn)?;
                ew::add(&du, &ew::mul_scalar(&ew::sub(&dc, &du)?, w)?)
            })
        })
    }
}
