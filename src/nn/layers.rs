//! Basic layers: Linear, the norms, Conv1d (channels-last), Conv2d, BatchNorm2d, Mlp, Dropout, sinusoidal embedding.
//! Parameter names and initialisation follow PyTorch (`weight`, `bias`; kaiming-uniform a = sqrt 5
//! weights, U(+-1/sqrt(fan_in)) biases; norm scales 1 and shifts 0).

use super::init::{Builder, Init, Rng};
use super::param::Param;
use crate::autograd::no_grad;
use crate::ops::{batch_norm as bn, conv2d as conv, elementwise as ew, group_norm as gn, layer_norm as ln, matmul};
use crate::{Error, Result, Tensor};
use std::sync::Mutex;

/// `y = x W^T + b` over the last axis (`torch.nn.Linear`): weight `[out, in]`, bias `[out]`.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Param,
    /// `[out]`, when the layer has a bias.
    pub bias: Option<Param>,
}

impl Linear {
    /// A layer with PyTorch's default initialisation.
    pub fn new(b: &Builder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
        let weight = b.weight("weight", &[out_dim, in_dim], Init::KaimingUniform { fan_in: in_dim })?;
        let bias = if bias { Some(b.weight("bias", &[out_dim], Init::FanInUniform { fan_in: in_dim })?) } else { None };
        Ok(Linear { weight, bias })
    }

    /// A layer with weight and bias set to zero (AdaLN-Zero modulation, zero-initialised heads).
    pub fn zeros(b: &Builder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
        let weight = b.weight("weight", &[out_dim, in_dim], Init::Zeros)?;
        let bias = if bias { Some(b.weight("bias", &[out_dim], Init::Zeros)?) } else { None };
        Ok(Linear { weight, bias })
    }

    /// `x [.., in] -> [.., out]` (x at least 2-D).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let bias = self.bias.as_ref().map(|p| p.value());
        matmul::matmul_ex(x, &self.weight.value(), false, true, bias.as_ref())
    }
}

/// Layer norm over the last axis (`torch.nn.LayerNorm`), with or without the affine weight/bias.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// `[D]` scale (ones), when affine.
    pub weight: Option<Param>,
    /// `[D]` shift (zeros), when affine.
    pub bias: Option<Param>,
    /// Variance epsilon.
    pub eps: f32,
}

impl LayerNorm {
    /// A norm over `dim` features; `affine = false` is DiT's `elementwise_affine=False`.
    pub fn new(b: &Builder, dim: usize, eps: f32, affine: bool) -> Result<LayerNorm> {
        let (weight, bias) = if affine {
            (Some(b.weight("weight", &[dim], Init::Ones)?), Some(b.weight("bias", &[dim], Init::Zeros)?))
        } else {
            (None, None)
        };
        Ok(LayerNorm { weight, bias, eps })
    }

    /// Normalises the last axis.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let w = self.weight.as_ref().map(|p| p.value());
        let b = self.bias.as_ref().map(|p| p.value());
        ln::layer_norm(x, w.as_ref(), b.as_ref(), self.eps)
    }
}

/// RMS norm over the last axis with a learned scale (ones at init).
#[derive(Clone, Debug)]
pub struct RmsNorm {
    /// `[D]` scale.
    pub weight: Param,
    /// Epsilon added to mean(x^2).
    pub eps: f32,
}

impl RmsNorm {
    /// A norm over `dim` features.
    pub fn new(b: &Builder, dim: usize, eps: f32) -> Result<RmsNorm> {
        Ok(RmsNorm { weight: b.weight("weight", &[dim], Init::Ones)?, eps })
    }

    /// Normalises the last axis.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ln::rms_norm(x, Some(&self.weight.value()), self.eps)
    }
}

/// 2-D convolution (`torch.nn.Conv2d`, groups 1, square kernel, zero padding).
#[derive(Clone, Debug)]
pub struct Conv2d {
    /// `[O, C, k, k]`.
    pub weight: Param,
    /// `[O]`, when present.
    pub bias: Option<Param>,
    /// Stride.
    pub stride: usize,
    /// Zero padding on each side.
    pub padding: usize,
}

impl Conv2d {
    /// A convolution with PyTorch's default initialisation (fan_in = C k k).
    pub fn new(b: &Builder, in_ch: usize, out_ch: usize, kernel: usize, stride: usize, padding: usize, bias: bool) -> Result<Conv2d> {
        let fan_in = in_ch * kernel * kernel;
        let weight = b.weight("weight", &[out_ch, in_ch, kernel, kernel], Init::KaimingUniform { fan_in })?;
        let bias = if bias { Some(b.weight("bias", &[out_ch], Init::FanInUniform { fan_in })?) } else { None };
        Ok(Conv2d { weight, bias, stride, padding })
    }

    /// `x [B, C, H, W] -> [B, O, Ho, Wo]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let bias = self.bias.as_ref().map(|p| p.value());
        conv::conv2d(x, &self.weight.value(), bias.as_ref(), self.stride, self.padding)
    }
}

/// 1-D convolution over a channels-last sequence (`torch.nn.Conv1d` with groups 1 and zero
/// padding, but with `[B, L, C]` instead of PyTorch's `[B, C, L]`).
///
/// The weight is stored `[k * Cin, Cout]`: row `j * Cin + c` holds tap `j` of input channel `c`
/// (PyTorch's `[Cout, Cin, k]` permuted to `[k, Cin, Cout]`). See [`conv1d`] for the computation.
#[derive(Clone, Debug)]
pub struct Conv1d {
    /// `[k * Cin, Cout]`.
    pub weight: Param,
    /// `[Cout]`, when present.
    pub bias: Option<Param>,
    /// Stride.
    pub stride: usize,
    /// Zero padding on each side.
    pub padding: usize,
}

impl Conv1d {
    /// A convolution with PyTorch's default initialisation (fan_in = Cin k).
    pub fn new(b: &Builder, in_ch: usize, out_ch: usize, kernel: usize, stride: usize, padding: usize, bias: bool) -> Result<Conv1d> {
        if kernel == 0 || stride == 0 || in_ch == 0 || out_ch == 0 {
            return Err(Error::invalid(
                "Conv1d",
                format!("kernel, stride and channels must be positive, found kernel {kernel}, stride {stride}, {in_ch} -> {out_ch} channels"),
            ));
        }
        let fan_in = in_ch * kernel;
        let weight = b.weight("weight", &[kernel * in_ch, out_ch], Init::KaimingUniform { fan_in })?;
        let bias = if bias { Some(b.weight("bias", &[out_ch], Init::FanInUniform { fan_in })?) } else { None };
        Ok(Conv1d { weight, bias, stride, padding })
    }

    /// `x [B, L, Cin] -> [B, Lout, Cout]`, `Lout = (L + 2 padding - k) / stride + 1`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let bias = self.bias.as_ref().map(|p| p.value());
        conv1d(x, &self.weight.value(), bias.as_ref(), self.stride, self.padding)
    }
}

/// Channels-last 1-D convolution: `x [B, L, Cin]`, `weight [k * Cin, Cout]` (row `j * Cin + c` =
/// tap `j`, input channel `c`), optional `bias [Cout]` -> `[B, Lout, Cout]` with
/// `out[b, i, o] = bias[o] + sum_{j, c} xpad[b, i * stride + j, c] * weight[j * Cin + c, o]`,
/// `xpad` being `x` with `padding` zero rows on each side and `Lout = (L + 2 padding - k) / stride + 1`.
///
/// Composed from differentiable ops (so autograd gives its backward): zero rows are concatenated
/// along L, the k shifted windows are sliced and concatenated on the channel axis (im2col,
/// `[B, rows, k Cin]`), and one matmul with the weight finishes it. For stride s the windows are
/// `Lout * s` rows long (a few extra zero rows at the end when needed) and every s-th row is kept
/// through a reshape to `[B, Lout, s, k Cin]` and a slice, before the matmul.
pub fn conv1d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize) -> Result<Tensor> {
    use crate::ops::layout;
    const OP: &str = "conv1d";
    if x.rank() != 3 || weight.rank() != 2 {
        return Err(Error::shape(OP, format!("expected x [B, L, Cin] and weight [k * Cin, Cout], found x {:?} and weight {:?}", x.shape(), weight.shape())));
    }
    let (bsz, len, cin) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let rows_w = weight.shape()[0];
    if cin == 0 || rows_w == 0 || rows_w % cin != 0 {
        return Err(Error::shape(OP, format!("weight {:?} must have k * Cin rows for Cin = {cin} (x {:?})", weight.shape(), x.shape())));
    }
    if stride == 0 {
        return Err(Error::invalid(OP, "stride must be positive, found 0"));
    }
    let k = rows_w / cin;
    let padded = len + 2 * padding;
    if padded < k {
        return Err(Error::shape(OP, format!("kernel {k} is longer than the padded input ({len} + 2 x {padding}) of x {:?}", x.shape())));
    }
    let lout = (padded - k) / stride + 1;
    let cols = if k == 1 && stride == 1 && padding == 0 {
        x.clone()
    } else {
        // Every window needs `lout * stride` rows: pad the end with up to stride - 1 extra zeros.
        let rows = lout * stride;
        let extra = (rows + k - 1).saturating_sub(padded);
        let zeros = |n: usize| (n > 0).then(|| Tensor::zeros(&[bsz, n, cin], x.device())).transpose();
        let (front, back) = (zeros(padding)?, zeros(padding + extra)?);
        let parts: Vec<&Tensor> = front.iter().chain(std::iter::once(x)).chain(back.iter()).collect();
        let xp = if parts.len() == 1 { x.clone() } else { layout::concat(&parts, 1)? };
        let windows = (0..k).map(|j| layout::slice(&xp, 1, j, j + rows)).collect::<Result<Vec<_>>>()?;
        let cols = if k == 1 { windows[0].clone() } else { layout::concat(&windows.iter().collect::<Vec<_>>(), 2)? };
        if stride == 1 {
            cols
        } else {
            let every = layout::slice(&layout::reshape(&cols, &[bsz, lout, stride, k * cin])?, 2, 0, 1)?;
            layout::reshape(&every, &[bsz, lout, k * cin])?
        }
    };
    matmul::matmul_ex(&cols, weight, false, false, bias)
}

/// Batch norm over `[B, C, H, W]` (`torch.nn.BatchNorm2d`): batch statistics in training (and the
/// running statistics updated with momentum and the unbiased variance), running statistics in
/// evaluation. Buffers `running_mean` (zeros) and `running_var` (ones) are checkpointed.
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    /// `[C]` scale (ones).
    pub weight: Param,
    /// `[C]` shift (zeros).
    pub bias: Param,
    /// `[C]` buffer.
    pub running_mean: Param,
    /// `[C]` buffer.
    pub running_var: Param,
    /// Variance epsilon (PyTorch default 1e-5).
    pub eps: f32,
    /// Running-statistics momentum (PyTorch default 0.1).
    pub momentum: f32,
}

impl BatchNorm2d {
    /// A norm over `channels` with PyTorch's defaults (eps 1e-5, momentum 0.1).
    pub fn new(b: &Builder, channels: usize) -> Result<BatchNorm2d> {
        let dev = b.device();
        Ok(BatchNorm2d {
            weight: b.weight("weight", &[channels], Init::Ones)?,
            bias: b.weight("bias", &[channels], Init::Zeros)?,
            running_mean: b.buffer("running_mean", Tensor::zeros(&[channels], dev)?)?,
            running_var: b.buffer("running_var", Tensor::full(&[channels], 1.0, dev)?)?,
            eps: 1e-5,
            momentum: 0.1,
        })
    }

    /// Normalises `x [B, C, H, W]`; `train` uses (and updates the running statistics from) this
    /// batch, otherwise the running statistics.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (w, b) = (self.weight.value(), self.bias.value());
        if !train {
            return bn::batch_norm(x, &self.running_mean.value(), &self.running_var.value(), Some(&w), Some(&b), self.eps);
        }
        let (y, mean, var) = bn::batch_norm_train(x, Some(&w), Some(&b), self.eps)?;
        let n: usize = x.shape().iter().enumerate().filter(|(i, _)| *i != 1).map(|(_, d)| d).product();
        let unbias = n as f32 / (n.max(2) - 1) as f32;
        let m = self.momentum;
        no_grad(|| -> Result<()> {
            let (mean, var) = (mean.detach(), var.detach());
            let rm = ew::add(&ew::mul_scalar(&self.running_mean.value(), 1.0 - m)?, &ew::mul_scalar(&mean, m)?)?;
            let rv = ew::add(&ew::mul_scalar(&self.running_var.value(), 1.0 - m)?, &ew::mul_scalar(&var, m * unbias)?)?;
            self.running_mean.set(rm)?;
            self.running_var.set(rv)
        })?;
        Ok(y)
    }
}

/// Group norm (`torch.nn.GroupNorm`) with affine weight (ones) and bias (zeros) per channel.
#[derive(Clone, Debug)]
pub struct GroupNorm {
    /// `[C]` scale.
    pub weight: Param,
    /// `[C]` shift.
    pub bias: Param,
    /// Number of channel groups.
    pub groups: usize,
    /// Variance epsilon.
    pub eps: f32,
}

impl GroupNorm {
    /// `groups` groups over `channels` (which it must divide).
    pub fn new(b: &Builder, groups: usize, channels: usize, eps: f32) -> Result<GroupNorm> {
        if groups == 0 || channels % groups != 0 {
            return Err(Error::invalid("GroupNorm", format!("{groups} groups do not divide {channels} channels")));
        }
        Ok(GroupNorm { weight: b.weight("weight", &[channels], Init::Ones)?, bias: b.weight("bias", &[channels], Init::Zeros)?, groups, eps })
    }

    /// Normalises `x [B, C, *]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        gn::group_norm(x, self.groups, Some(&self.weight.value()), Some(&self.bias.value()), self.eps)
    }
}

/// The activation between an MLP's two layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// Exact (erf) GELU.
    Gelu,
    /// tanh-approximate GELU (DiT's `approx_gelu`).
    GeluTanh,
    /// x sigmoid(x).
    Silu,
    /// max(x, 0).
    Relu,
    /// x tanh(softplus(x)).
    Mish,
}

impl Activation {
    /// Applies the activation.
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Gelu => ew::gelu(x),
            Activation::GeluTanh => ew::gelu_tanh(x),
            Activation::Silu => ew::silu(x),
            Activation::Relu => ew::relu(x),
            Activation::Mish => ew::mish(x),
        }
    }
}

/// Two linear layers with an activation between (timm's `Mlp`: `fc1`, `fc2`).
#[derive(Clone, Debug)]
pub struct Mlp {
    /// in -> hidden.
    pub fc1: Linear,
    /// hidden -> out.
    pub fc2: Linear,
    /// Between the layers.
    pub act: Activation,
}

impl Mlp {
    /// `in_dim -> hidden -> out_dim`.
    pub fn new(b: &Builder, in_dim: usize, hidden: usize, out_dim: usize, act: Activation) -> Result<Mlp> {
        Ok(Mlp { fc1: Linear::new(&b.pp("fc1"), in_dim, hidden, true)?, fc2: Linear::new(&b.pp("fc2"), hidden, out_dim, true)?, act })
    }

    /// `fc2(act(fc1(x)))`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.apply(&self.fc1.forward(x)?)?)
    }
}

/// Inverted dropout with its own seeded RNG: in training each element is zeroed with
/// probability `p` and the rest scaled by 1 / (1 - p); identity in evaluation. The mask is drawn
/// on the host and uploaded (one small transfer per call).
#[derive(Debug)]
pub struct Dropout {
    /// Drop probability in [0, 1).
    pub p: f32,
    rng: Mutex<Rng>,
}

impl Dropout {
    /// Dropout with probability `p` and a fixed `seed` (the same seed gives the same masks).
    pub fn new(p: f32, seed: u64) -> Result<Dropout> {
        if !(0.0..1.0).contains(&p) {
            return Err(Error::invalid("Dropout", format!("p must be in [0, 1), found {p}")));
        }
        Ok(Dropout { p, rng: Mutex::new(Rng::new(seed)) })
    }

    /// Applies dropout when `train` and `p > 0`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.p == 0.0 {
            return Ok(x.clone());
        }
        let keep = 1.0 / (1.0 - self.p);
        let mask: Vec<f32> = {
            let mut r = self.rng.lock().unwrap_or_else(|e| e.into_inner());
            (0..x.numel()).map(|_| if r.uniform() < self.p { 0.0 } else { keep }).collect()
        };
        ew::mul(x, &Tensor::from_vec(mask, x.shape(), x.device())?)
    }
}

/// DiT's sinusoidal timestep embedding: `t [B] -> [B, dim]` = `[cos(t f), sin(t f)]` with
/// `f_i = max_period^(-i / half)`, `half = dim / 2` (a zero column appended for odd `dim`).
/// Computed as `sin(t F + P)` with `F = [f, f]`, `P = [pi/2, 0]`, i.e. elementwise ops only, on
/// `t`'s device. `t` is not differentiated (timesteps and noise levels are data).
pub fn sinusoidal_embedding(t: &Tensor, dim: usize, max_period: f32) -> Result<Tensor> {
    if t.rank() != 1 {
        return Err(Error::shape("sinusoidal_embedding", format!("expected t [B], found shape {:?}", t.shape())));
    }
    let half = dim / 2;
    let mut f = vec![0f32; dim];
    let mut p = vec![0f32; dim];
    for i in 0..half {
        let fi = (-(max_period as f64).ln() * i as f64 / half as f64).exp() as f32;
        f[i] = fi;
        f[half + i] = fi;
        p[i] = std::f32::consts::FRAC_PI_2;
    }
    let dev = t.device();
    let tb = t.detach().reshape_view(&[t.numel(), 1])?;
    let arg = ew::add(&ew::mul(&tb, &Tensor::from_vec(f, &[1, dim], dev)?)?, &Tensor::from_vec(p, &[1, dim], dev)?)?;
    // An odd dim's last column has F = P = 0, so it is sin(0) = 0.
    ew::unary(&arg, ew::Unary::Sin)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::ParamStore;
    use crate::Device;

    #[test]
    fn linear_matches_hand_product_and_names() {
        let store = ParamStore::new();
        let b = Builder::new(&store, Device::Cpu, 1);
        let l = Linear::new(&b.pp("head"), 3, 2, true).unwrap();
        l.weight.set(Tensor::from_vec(vec![1.0, 0.0, -1.0, 2.0, 1.0, 0.0], &[2, 3], Device::Cpu).unwrap()).unwrap();
        l.bias.as_ref().unwrap().set(Tensor::from_vec(vec![0.5, -0.5], &[2], Device::Cpu).unwrap()).unwrap();
        let x = Tensor::from_vec(vec![1.0, 2.0, 3.0, 0.0, 1.0, 0.0], &[1, 2, 3], Device::Cpu).unwrap();
        let y = l.forward(&x).unwrap();
        assert_eq!(y.shape(), &[1, 2, 2]);
        assert_eq!(y.to_vec_f32().unwrap(), vec![-1.5, 3.5, 0.5, 0.5]);
        let names: Vec<String> = store.all().iter().map(|p| p.name().to_string()).collect();
        assert_eq!(names, vec!["head.weight", "head.bias"]);
    }

    #[test]
    fn batch_norm_updates_running_stats_with_unbiased_variance() {
        let store = ParamStore::new();
        let bn = BatchNorm2d::new(&Builder::new(&store, Device::Cpu, 0), 1).unwrap();
        // One channel, values 1..4: mean 2.5, biased var 1.25, unbiased 5/3.
        let x = Tensor::from_vec(vec![1.0, 2.0, 3.0, 4.0], &[2, 1, 1, 2], Device::Cpu).unwrap();
        bn.forward(&x, true).unwrap();
        let rm = bn.running_mean.value().to_vec_f32().unwrap()[0];
        let rv = bn.running_var.value().to_vec_f32().unwrap()[0];
        assert!((rm - 0.25).abs() < 1e-6, "{rm}");
        assert!((rv - (0.9 + 0.1 * 5.0 / 3.0)).abs() < 1e-6, "{rv}");
        assert_eq!(store.buffers().len(), 2);
        let e = bn.forward(&x, false).unwrap().to_vec_f32().unwrap();
        assert!((e[0] - (1.0 - rm) / (rv + 1e-5).sqrt()).abs() < 1e-5);
    }

    #[test]
    fn dropout_is_seeded_and_scaled() {
        let x = Tensor::full(&[1000], 1.0, Device::Cpu).unwrap();
        let (a, b) = (Dropout::new(0.25, 7).unwrap(), Dropout::new(0.25, 7).unwrap());
        let ya = a.forward(&x, true).unwrap().to_vec_f32().unwrap();
        assert_eq!(ya, b.forward(&x, true).unwrap().to_vec_f32().unwrap());
        let kept = ya.iter().filter(|&&v| v != 0.0).count();
        assert!((700..800).contains(&kept), "{kept}");
        assert!(ya.iter().all(|&v| v == 0.0 || (v - 4.0 / 3.0).abs() < 1e-6));
        assert_eq!(a.forward(&x, false).unwrap().to_vec_f32().unwrap(), vec![1.0; 1000]);
    }

    #[test]
    fn sinusoidal_embedding_matches_dit_formula() {
        let t = Tensor::from_vec(vec![0.0, 3.0, 999.0], &[3], Device::Cpu).unwrap();
        let e = sinusoidal_embedding(&t, 8, 10000.0).unwrap();
        assert_eq!(e.shape(), &[3, 8]);
        let v = e.to_vec_f32().unwrap();
        for (r, &tt) in [0.0f64, 3.0, 999.0].iter().enumerate() {
            for i in 0..4 {
                let f = (-(10000f64).ln() * i as f64 / 4.0).exp();
                assert!((v[r * 8 + i] as f64 - (tt * f).cos()).abs() < 2e-4, "cos r{r} i{i}");
                assert!((v[r * 8 + 4 + i] as f64 - (tt * f).sin()).abs() < 2e-4, "sin r{r} i{i}");
            }
        }
    }
}
