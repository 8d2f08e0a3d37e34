//! DP3, the 3D Diffusion Policy baseline (Ze et al. 2024; docs/DESIGN.md §4, "Baselines"), built from
//! `model.architecture = "dp3"` and the `[dp3]` section. It is trained and sampled with the same
//! EDM preconditioning, loss and 4-step DDIM sampler as FPV-Net (`crate::diffusion`), so the
//! comparison isolates the network; the UNet is the raw network `F(c_in x, c_noise)`.
//!
//! * **Encoder** (DP3's `PointNetEncoderXYZ`): the cloud's xyz (its first 3 channels; colour is
//!   not used) FPS-down-sampled to `model.num_points` (when it has more), per-point
//!   Linear -> LayerNorm -> ReLU stages of widths `dp3.point_mlp` (3 -> 64 -> 128 -> 256 by default,
//!   DP3's), a max-pool over all points, and Linear -> `dp3.encoder_dim` followed by a LayerNorm
//!   (DP3's `final_norm = layernorm`).
//! * **Condition**: `[point feature, Linear(proprio) -> dp3.state_dim, Linear(text) -> dp3.lang_dim]`
//!   (DP3's code maps the state through a 2-layer MLP, Linear -> ReLU -> Linear 64; one Linear
//!   here). DP3 itself has no language input; the frozen instruction embedding is added here so that one
//!   model can serve several tasks, as every other model in this crate does. The diffusion-step
//!   embedding (sinusoidal of c_noise -> Linear 4x -> Mish -> Linear, Diffusion Policy's
//!   `diffusion_step_encoder`) is concatenated in front of it: the global condition of the UNet.
//!   The sinusoidal embedding is this crate's DiT-style `[cos, sin]` one
//!   ([`crate::nn::sinusoidal_embedding`]), not Diffusion Policy's `[sin, cos]` with its slightly
//!   different frequency spacing; c_noise = ln(sigma) / 4 replaces the integer DDPM timestep.
//! * **Denoiser**: Diffusion Policy's `ConditionalUnet1D` with FiLM (`cond_predict_scale = True`,
//!   as DP3 uses it) over the action chunk as a 1-D sequence (length H, channels action_dim).
//!   Each down level (widths `dp3.down_dims`) has two conditional residual blocks — Conv1d
//!   (kernel `dp3.kernel`) -> GroupNorm(`dp3.groups`) -> Mish, then `scale * h + bias` with
//!   `[scale, bias] = Linear(Mish(cond))`, a second Conv1d block, plus the input through a 1x1
//!   conv when the widths differ — followed by a Conv1d k=3 stride 2 down-sample except after the
//!   last level; two mid blocks; the up path over the levels in reverse (without the first) with
//!   the skip concatenated on the channel axis, two blocks and a x2 up-sample each; a final
//!   Conv1d block and a 1x1 conv to action_dim. As in the reference code, the first level's skip
//!   is never used (the up path has one stage fewer than the down path). Differences:
//!   - everything is channels-last `[B, L, C]`, the convolutions are [`crate::nn::Conv1d`];
//!   - up-sampling is nearest-neighbour x2 followed by a Conv1d k=3 (padding 1), instead of
//!     `ConvTranspose1d(k=4, s=2, p=1)`;
//!   - the chunk is zero-padded at the end to a multiple of 2^(levels - 1) inside the network
//!     (H = 10 -> 12 with 3 levels), so that every down-sample halves an even length, and the
//!     output is sliced back to H.
//!
//! Parameter names: `encoder.mlp.{i}.{linear,norm}`, `encoder.proj`, `encoder.proj_norm`,
//! `state_proj`, `lang_proj`, and under `unet.`: `step_encoder.{1,3}`, `down.{i}.{res0,res1,downsample}`,
//! `mid.{0,1}`, `up.{j}.{res0,res1,upsample}`, `final.{0,1}`; a residual block has
//! `block0`, `block1` (each `conv`, `norm`), `film` and, when the widths differ, `residual`.

use super::config::{Architecture, Config, DiffusionConfig, Dp3Config};
use super::observation::Observation;
use crate::diffusion::Edm;
use crate::nn::{sinusoidal_embedding, Builder, Conv1d, GroupNorm, LayerNorm, Linear, ParamStore};
use crate::ops::{elementwise as ew, fps, layout};
use crate::{Device, Error, Result, Tensor};

/// The EDM parameters of a config's `[diffusion]` section.
fn edm_of(d: &DiffusionConfig) -> Edm {
    Edm { sigma_data: d.sigma_data, sigma_min: d.sigma_min, sigma_max: d.sigma_max, log_loc: d.sigma_loc, log_scale: d.sigma_scale }
}

/// GroupNorm of a channels-last `x [B, L, C]` (the op normalises `[B, C, *]`).
fn group_norm_last(norm: &GroupNorm, x: &Tensor) -> Result<Tensor> {
    layout::transpose(&norm.forward(&layout::transpose(x, 1, 2)?)?, 1, 2)
}

/// Nearest-neighbour x2 up-sampling along L: `[B, L, C] -> [B, 2L, C]`.
fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (b, l, c) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let twice = layout::broadcast_to(&layout::reshape(x, &[b, l, 1, c])?, &[b, l, 2, c])?;
    layout::reshape(&twice, &[b, 2 * l, c])
}

/// Conv1d (same-length padding) -> GroupNorm -> Mish (Diffusion Policy's `Conv1dBlock`).
#[derive(Clone, Debug)]
struct ConvBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl ConvBlock {
    fn new(b: &Builder, cin: usize, cout: usize, d: &Dp3Config) -> Result<ConvBlock> {
        Ok(ConvBlock {
            conv: Conv1d::new(&b.pp("conv"), cin, cout, d.kernel, 1, d.kernel / 2, true)?,
            norm: GroupNorm::new(&b.pp("norm"), d.groups, cout, 1e-5)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ew::mish(&group_norm_last(&self.norm, &self.conv.forward(x)?)?)
    }
}

/// Diffusion Policy's `ConditionalResidualBlock1D` with FiLM scale and bias.
#[derive(Clone, Debug)]
struct ResBlock {
    block0: ConvBlock,
    block1: ConvBlock,
    film: Linear,
    residual: Option<Conv1d>,
    width: usize,
}

impl ResBlock {
    fn new(b: &Builder, cin: usize, cout: usize, cond_dim: usize, d: &Dp3Config) -> Result<ResBlock> {
        Ok(ResBlock {
            block0: ConvBlock::new(&b.pp("block0"), cin, cout, d)?,
            block1: ConvBlock::new(&b.pp("block1"), cout, cout, d)?,
            film: Linear::new(&b.pp("film"), cond_dim, 2 * cout, true)?,
            residual: (cin != cout).then(|| Conv1d::new(&b.pp("residual"), cin, cout, 1, 1, 0, true)).transpose()?,
            width: cout,
        })
    }

    /// `x [B, L, Cin]` and `cond [B, cond_dim]` (already through Mish) -> `[B, L, Cout]`.
    fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let (bsz, w) = (x.shape()[0], self.width);
        let film = self.film.forward(cond)?; // [B, 2 Cout]: scale, then bias
        let scale = layout::reshape(&layout::slice(&film, 1, 0, w)?, &[bsz, 1, w])?;
        let bias = layout::reshape(&layout::slice(&film, 1, w, 2 * w)?, &[bsz, 1, w])?;
        let h = ew::add(&ew::mul(&self.block0.forward(x)?, &scale)?, &bias)?;
        let h = self.block1.forward(&h)?;
        match &self.residual {
            Some(conv) => ew::add(&h, &conv.forward(x)?),
            None => ew::add(&h, x),
        }
    }
}

/// One UNet level: two residual blocks and the down- or up-sampling conv after them.
#[derive(Clone, Debug)]
struct Level {
    res0: ResBlock,
    res1: ResBlock,
    resample: Option<Conv1d>,
}

impl Level {
    fn blocks(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        self.res1.forward(&self.res0.forward(x, cond)?, cond)
    }
}

/// Diffusion Policy's `ConditionalUnet1D` (FiLM), channels-last; see the module doc.
#[derive(Clone, Debug)]
pub struct ConditionalUnet1d {
    step_mlp: (Linear, Linear),
    step_dim: usize,
    down: Vec<Level>,
    mid: (ResBlock, ResBlock),
    up: Vec<Level>,
    final_block: ConvBlock,
    final_out: Conv1d,
    input_dim: usize,
    /// The sequence length is padded to a multiple of this (2^(levels - 1)).
    multiple: usize,
}

impl ConditionalUnet1d {
    /// A UNet over sequences of `input_dim` channels conditioned on a `[B, global_cond_dim]` vector.
    pub fn new(b: &Builder, input_dim: usize, global_cond_dim: usize, d: &Dp3Config) -> Result<ConditionalUnet1d> {
        d.check().map_err(|e| Error::invalid("dp3", e))?;
        let sd = d.step_embed_dim;
        let cond_dim = sd + global_cond_dim;
        let dims: Vec<usize> = std::iter::once(input_dim).chain(d.down_dims.iter().copied()).collect();
        let n = d.down_dims.len();
        let res = |b: &Builder, cin: usize, cout: usize| ResBlock::new(b, cin, cout, cond_dim, d);
        let mut down = Vec::with_capacity(n);
        for i in 0..n {
            let lb = b.pp(format!("down.{i}"));
            let (cin, cout) = (dims[i], dims[i + 1]);
            down.push(Level {
                res0: res(&lb.pp("res0"), cin, cout)?,
                res1: res(&lb.pp("res1"), cout, cout)?,
                resample: (i + 1 < n).then(|| Conv1d::new(&lb.pp("downsample"), cout, cout, 3, 2, 1, true)).transpose()?,
            });
        }
        let mid_dim = dims[n];
        let mid = (res(&b.pp("mid.0"), mid_dim, mid_dim)?, res(&b.pp("mid.1"), mid_dim, mid_dim)?);
        // The reference's `reversed(in_out[1:])`: levels n-1 .. 1, each back from dims[i + 1] to dims[i].
        let mut up = Vec::with_capacity(n - 1);
        for (j, i) in (1..n).rev().enumerate() {
            let lb = b.pp(format!("up.{j}"));
            let (cin, cout) = (dims[i], dims[i + 1]);
            up.push(Level {
                res0: res(&lb.pp("res0"), 2 * cout, cin)?,
                res1: res(&lb.pp("res1"), cin, cin)?,
                resample: Some(Conv1d::new(&lb.pp("upsample"), cin, cin, 3, 1, 1, true)?),
            });
        }
        let start = dims[1];
        Ok(ConditionalUnet1d {
            step_mlp: (Linear::new(&b.pp("step_encoder.1"), sd, 4 * sd, true)?, Linear::new(&b.pp("step_encoder.3"), 4 * sd, sd, true)?),
            step_dim: sd,
            down,
            mid,
            up,
            final_block: ConvBlock::new(&b.pp("final.0"), start, start, d)?,
            final_out: Conv1d::new(&b.pp("final.1"), start, input_dim, 1, 1, 0, true)?,
            input_dim,
            multiple: 1 << (n - 1),
        })
    }

    /// `x [B, H, input_dim]`, `c_noise [B]`, `global_cond [B, G]` -> `[B, H, input_dim]`.
    pub fn forward(&self, x: &Tensor, c_noise: &Tensor, global_cond: &Tensor) -> Result<Tensor> {
        let s = x.shape();
        if s.len() != 3 || s[2] != self.input_dim || s[1] == 0 {
            return Err(Error::shape("dp3 unet", format!("expected x [B, H >= 1, {}], found {s:?}", self.input_dim)));
        }
        let (bsz, h) = (s[0], s[1]);
        let step = sinusoidal_embedding(c_noise, self.step_dim, 10_000.0)?;
        let step = self.step_mlp.1.forward(&ew::mish(&self.step_mlp.0.forward(&step)?)?)?;
        // Every FiLM layer is Linear(Mish(cond)): apply the Mish once.
        let cond = ew::mish(&layout::concat(&[&step, global_cond], 1)?)?;
        let padded = h.div_ceil(self.multiple) * self.multiple;
        let mut x = if padded > h { layout::concat(&[x, &Tensor::zeros(&[bsz, padded - h, self.input_dim], x.device())?], 1)? } else { x.clone() };
        let mut skips = Vec::with_capacity(self.down.len());
        for lvl in &self.down {
            x = lvl.blocks(&x, &cond)?;
            skips.push(x.clone());
            if let Some(conv) = &lvl.resample {
                x = conv.forward(&x)?;
            }
        }
        x = self.mid.1.forward(&self.mid.0.forward(&x, &cond)?, &cond)?;
        // Up stage j takes the skip of down level n-1-j; level 0's skip is unused (as in the reference).
        for (lvl, skip) in self.up.iter().zip(skips.iter().rev()) {
            x = lvl.blocks(&layout::concat(&[&x, skip], 2)?, &cond)?;
            if let Some(conv) = &lvl.resample {
                x = conv.forward(&upsample2(&x)?)?;
            }
        }
        let y = self.final_out.forward(&self.final_block.forward(&x)?)?;
        if padded > h {
            layout::slice(&y, 1, 0, h)
        } else {
            Ok(y)
        }
    }
}

/// DP3's PointNet over the whole cloud (xyz only) -> one feature vector per sample.
#[derive(Clone, Debug)]
struct PointNet {
    mlp: Vec<(Linear, LayerNorm)>,
    proj: Linear,
    proj_norm: LayerNorm,
    num_points: usize,
}

impl PointNet {
    fn new(b: &Builder, widths: &[usize], out: usize, num_points: usize) -> Result<PointNet> {
        let mut mlp = Vec::with_capacity(widths.len());
        let mut cin = 3;
        for (i, &w) in widths.iter().enumerate() {
            let lb = b.pp(format!("mlp.{i}"));
            mlp.push((Linear::new(&lb.pp("linear"), cin, w, true)?, LayerNorm::new(&lb.pp("norm"), w, 1e-5, true)?));
            cin = w;
        }
        Ok(PointNet { mlp, proj: Linear::new(&b.pp("proj"), cin, out, true)?, proj_norm: LayerNorm::new(&b.pp("proj_norm"), out, 1e-5, true)?, num_points })
    }

    /// `cloud [B, N, C >= 3]` (xyz first) -> `[B, out]`.
    fn forward(&self, cloud: &Tensor) -> Result<Tensor> {
        let s = cloud.shape();
        if s.len() != 3 || s[1] == 0 || s[2] < 3 {
            return Err(Error::shape("dp3 encoder", format!("expected a cloud [B, N >= 1, C >= 3] (xyz first), found {s:?}")));
        }
        let bsz = s[0];
        let mut xyz = if s[2] == 3 { cloud.clone() } else { layout::slice(cloud, 2, 0, 3)? };
        if s[1] > self.num_points {
            let idx = fps::fps(&xyz, self.num_points, None)?;
            xyz = layout::gather_rows(&xyz, &idx)?;
        }
        let n = xyz.shape()[1];
        let pooled = crate::model::point::mlp_max(layout::reshape(&xyz, &[bsz * n, 3])?, &self.mlp, bsz, n)?;
        self.proj_norm.forward(&self.proj.forward(&pooled)?)
    }
}

/// The DP3 baseline policy: PointNet encoder, condition vector, FiLM 1-D conv UNet, EDM / DDIM.
pub struct Dp3 {
    /// The configuration it was built from.
    pub cfg: Config,
    /// All parameters, named.
    pub store: ParamStore,
    encoder: PointNet,
    state_proj: Linear,
    lang_proj: Linear,
    unet: ConditionalUnet1d,
    edm: Edm,
}

impl Dp3 {
    /// Builds the network for `cfg` (which must say `model.architecture = "dp3"`) on `device`,
    /// with seeded initialisation.
    pub fn new(cfg: &Config, device: Device) -> Result<Dp3> {
        let (m, d) = (&cfg.model, &cfg.dp3);
        // Before `validate`, which checks the sections of the architecture the config names.
        if m.architecture != Architecture::Dp3 {
            return Err(Error::invalid("dp3", format!("expected a config with model.architecture = \"dp3\", found {:?}", m.architecture)));
        }
        cfg.validate("<model>").map_err(|e| Error::invalid("dp3", e.to_string()))?;
        let store = ParamStore::new();
        let b = Builder::new(&store, device, cfg.train.seed);
        let cond = d.encoder_dim + d.state_dim + d.lang_dim;
        Ok(Dp3 {
            encoder: PointNet::new(&b.pp("encoder"), &d.point_mlp, d.encoder_dim, m.num_points)?,
            state_proj: Linear::new(&b.pp("state_proj"), m.proprio_dim, d.state_dim, true)?,
            lang_proj: Linear::new(&b.pp("lang_proj"), m.text_dim, d.lang_dim, true)?,
            unet: ConditionalUnet1d::new(&b.pp("unet"), m.action_dim, cond, d)?,
            edm: edm_of(&cfg.diffusion),
            cfg: cfg.clone(),
            store,
        })
    }

    /// The EDM parameters the network was configured with.
    pub fn edm(&self) -> &Edm {
        &self.edm
    }

    /// The global condition `[B, encoder_dim + state_dim + lang_dim]` of an observation (its
    /// points, proprioception and text embedding; images are ignored). Run once per chunk.
    pub fn encode(&self, obs: &Observation) -> Result<Tensor> {
        obs.expect_single_frame("dp3")?;
        let m = &self.cfg.model;
        let points = obs.points.as_ref().ok_or_else(|| Error::invalid("dp3", "DP3 needs points in the observation, found none"))?;
        let bsz = points.shape().first().copied().unwrap_or(0);
        for (name, t, width) in [("lang", &obs.lang, m.text_dim), ("proprio", &obs.proprio, m.proprio_dim)] {
            if t.shape() != [bsz, width] {
                return Err(Error::shape("dp3", format!("expected {name} [{bsz}, {width}] (points {:?}), found {:?}", points.shape(), t.shape())));
            }
        }
        let feat = self.encoder.forward(points)?;
        layout::concat(&[&feat, &self.state_proj.forward(&obs.proprio)?, &self.lang_proj.forward(&obs.lang)?], 1)
    }

    /// The raw network F(c_in x, c_noise): `cond` from [`Dp3::encode`], `x_in [B, H, A]`,
    /// `c_noise [B]` -> `[B, H, A]`.
    pub fn network(&self, cond: &Tensor, x_in: &Tensor, c_noise: &Tensor) -> Result<Tensor> {
        let m = &self.cfg.model;
        let bsz = x_in.shape().first().copied().unwrap_or(0);
        if x_in.shape() != [bsz, m.horizon, m.action_dim] {
            return Err(Error::shape("dp3", format!("expected actions [B, {}, {}], found {:?}", m.horizon, m.action_dim, x_in.shape())));
        }
        self.unet.forward(x_in, c_noise, cond)
    }

    /// The EDM training loss of clean normalised action chunks `actions [B, H, A]`.
    pub fn loss<R: rand::Rng + ?Sized>(&self, obs: &Observation, actions: &Tensor, rng: &mut R) -> Result<Tensor> {
        let cond = self.encode(obs)?;
        self.edm.loss(actions, rng, crate::diffusion::LossWeighting::Edm, |x, cn| self.network(&cond, x, cn))
    }

    /// Samples normalised action chunks `[B, H, A]` with the configured DDIM steps (no autodiff).
    pub fn sample<R: rand::Rng + ?Sized>(&self, obs: &Observation, rng: &mut R) -> Result<Tensor> {
        crate::autograd::no_grad(|| {
            let cond = self.encode(obs)?;
            let m = &self.cfg.model;
            let bsz = cond.shape()[0];
            crate::diffusion::sample(&self.edm, &[bsz, m.horizon, m.action_dim], self.cfg.diffusion.sampling_steps, cond.device(), rng, |x, cn| {
                self.network(&cond, x, cn)
            })
        })
    }
}
