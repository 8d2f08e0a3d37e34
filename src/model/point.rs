//! The point-cloud encoder: FPS down-sampling, FPS patch centres, KNN groups relative to their
//! centre, a per-point MLP max-pooled over each group (psi), plus a position MLP of the centre:
//! token m = psi(G_m - c_m) + pos(c_m) (docs/DESIGN.md §4). The grouping ([`Grouping`]) is shared with
//! the SUGAR encoder (`super::sugar`).

use super::config::{FpvNetConfig, ModelConfig};
use crate::nn::{Builder, LayerNorm, Linear};
use crate::ops::{elementwise as ew, fps, knn, layout, reduce};
use crate::{Error, Result, Tensor};

/// How a cloud is cut into point patches (docs/DESIGN.md §4), shared by the MLP and the SUGAR encoders:
/// FPS down-sampling to `num_points`, `num_groups` centres by FPS, and the `group_size` nearest
/// neighbours of each centre, relative to it, over the first `channels` channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grouping {
    /// Points kept from the cloud by FPS.
    pub num_points: usize,
    /// Patch centres.
    pub num_groups: usize,
    /// Neighbours per centre (K).
    pub group_size: usize,
    /// Channels per point used (3: xyz, 6: xyz + rgb).
    pub channels: usize,
}

/// The patches of a batch of clouds.
#[derive(Clone, Debug)]
pub struct Patches {
    /// Centre coordinates `[B, G, 3]`.
    pub centres: Tensor,
    /// Neighbourhoods `[B, G, K, C]`: xyz relative to the centre, then the other channels.
    pub groups: Tensor,
}

impl Grouping {
    /// The grouping FPV-Net's sizes `f` describe, on clouds of `m.num_points` points.
    pub fn new(m: &ModelConfig, f: &FpvNetConfig) -> Grouping {
        Grouping { num_points: m.num_points, num_groups: f.num_groups, group_size: f.group_size, channels: f.point_channels }
    }

    /// `cloud [B, N, C']` (C' >= channels; xyz first, then rgb) -> its patches. Down-samples to
    /// `num_points` by FPS when N is larger; `op` names the caller in errors.
    pub fn group(&self, op: &'static str, cloud: &Tensor) -> Result<Patches> {
        let s = cloud.shape().to_vec();
        if s.len() != 3 || s[2] < self.channels || s[1] < self.num_groups.max(self.group_size) {
            return Err(Error::shape(
                op,
                format!("expected a cloud [B, N >= {}, C >= {}], found {s:?}", self.num_groups.max(self.group_size), self.channels),
            ));
        }
        let mut pts = if s[2] == self.channels { cloud.clone() } else { layout::slice(cloud, 2, 0, self.channels)? };
        if s[1] > self.num_points {
            let xyz = layout::slice(&pts, 2, 0, 3)?;
            let idx = fps::fps(&xyz, self.num_points, None)?;
            pts = layout::gather_rows(&pts, &idx)?;
        }
        let xyz = if self.channels == 3 { pts.clone() } else { layout::slice(&pts, 2, 0, 3)? };
        let cidx = fps::fps(&xyz, self.num_groups, None)?;
        let centres = layout::gather_rows(&xyz, &cidx)?;
        let groups = knn::knn_group(&pts, &centres, self.group_size)?.groups;
        Ok(Patches { centres, groups })
    }
}

/// `max over k of relu(norm(lin(...)))` for `h [rows k, C]` -> `[rows, W]`: the layers of `layers`
/// in order, each Linear -> LayerNorm -> ReLU, then the max over each row's `k` points. The last
/// ReLU runs after the max (`max relu = relu max`, exactly, and so are the gradients: both pass
/// `dy` to the same argmax where the max is positive and nothing elsewhere), on `k` times fewer
/// values; at the tiny preset's `[32768, 128]` that saved its forward and backward, about 8 ms of
/// a 550 ms training step on one thread.
pub fn mlp_max(mut h: Tensor, layers: &[(Linear, LayerNorm)], rows: usize, k: usize) -> Result<Tensor> {
    for (i, (lin, norm)) in layers.iter().enumerate() {
        h = norm.forward(&lin.forward(&h)?)?;
        if i + 1 < layers.len() {
            h = ew::relu(&h)?;
        }
    }
    let w = h.shape()[1];
    let pooled = reduce::max(&layout::reshape(&h, &[rows, k, w])?, 1, false)?.0;
    if layers.is_empty() {
        return Ok(pooled);
    }
    ew::relu(&pooled)
}

/// psi and pos: the MLP point-patch encoder.
#[derive(Clone, Debug)]
pub struct PointEncoder {
    /// psi's Linear -> LayerNorm -> ReLU stages ([`mlp_max`]).
    layers: Vec<(Linear, LayerNorm)>,
    out: Linear,
    pos1: Linear,
    pos2: Linear,
    grouping: Grouping,
    /// Fourier frequencies of the position embedding (0: raw xyz).
    frequencies: usize,
    /// Token width.
    pub dim: usize,
}

impl PointEncoder {
    /// The encoder for FPV-Net's sizes `f` (on clouds of `m.num_points` points) at token width `dim`.
    pub fn new(b: &Builder, m: &ModelConfig, f: &FpvNetConfig, dim: usize) -> Result<PointEncoder> {
        let mut layers = Vec::new();
        let mut cin = f.point_channels;
        for (i, &w) in f.point_mlp.iter().enumerate() {
            let lb = b.pp(format!("psi.{i}"));
            layers.push((Linear::new(&lb.pp("linear"), cin, w, true)?, LayerNorm::new(&lb.pp("norm"), w, 1e-5, true)?));
            cin = w;
        }
        Ok(PointEncoder {
            layers,
            out: Linear::new(&b.pp("psi_out"), cin, dim, true)?,
            pos1: Linear::new(&b.pp("pos.0"), 3 + 6 * f.point_pos_frequencies, dim, true)?,
            pos2: Linear::new(&b.pp("pos.2"), dim, dim, true)?,
            grouping: Grouping::new(m, f),
            frequencies: f.point_pos_frequencies,
            dim,
        })
    }

    /// `cloud [B, N, C']` (C' >= channels; xyz first, then rgb) -> tokens `[B, G, D]`.
    /// Down-samples to `num_points` by FPS when N is larger.
    pub fn forward(&self, cloud: &Tensor) -> Result<Tensor> {
        let Patches { centres, groups } = self.grouping.group("point_encoder", cloud)?;
        let (bsz, g, k, c) = (groups.shape()[0], groups.shape()[1], groups.shape()[2], groups.shape()[3]);
        let h = layout::reshape(&groups, &[bsz * g * k, c])?;
        let pooled = mlp_max(h, &self.layers, bsz * g, k)?; // [B G, W]
        let psi = layout::reshape(&self.out.forward(&pooled)?, &[bsz, g, self.dim])?;
        let pos = self.pos2.forward(&ew::gelu(&self.pos1.forward(&fourier_features(&centres, self.frequencies)?)?)?)?;
        ew::add(&psi, &pos)
    }
}

/// `xyz [..., 3]` -> `[..., 3 + 6 L]`: the coordinates, then `sin(2^k pi x)` for the 3 L
/// (coordinate, k) pairs (coordinate-major), then the matching cosines; `xyz` itself when L = 0.
/// The input is data (patch centres), so no gradient flows through it.
pub fn fourier_features(xyz: &Tensor, frequencies: usize) -> Result<Tensor> {
    if frequencies == 0 {
        return Ok(xyz.clone());
    }
    let s = xyz.shape().to_vec();
    let rows: usize = s[..s.len() - 1].iter().product();
    let dev = xyz.device();
    let x = layout::reshape(&xyz.detach(), &[rows, 3, 1])?;
    let f: Vec<f32> = (0..frequencies).map(|k| std::f32::consts::PI * (1u32 << k) as f32).collect();
    let arg = layout::reshape(&ew::mul(&x, &Tensor::from_vec(f, &[1, 1, frequencies], dev)?)?, &[rows, 3 * frequencies])?;
    let shifted = ew::add(&arg, &Tensor::from_vec(vec![std::f32::consts::FRAC_PI_2], &[1, 1], dev)?)?;
    let sc = ew::unary(&layout::concat(&[&arg, &shifted], 1)?, ew::Unary::Sin)?;
    let out = layout::concat(&[&layout::reshape(&xyz.detach(), &[rows, 3])?, &sc], 1)?;
    let mut shape = s;
    *shape.last_mut().unwrap() = 3 + 6 * frequencies;
    layout::reshape(&out, &shape)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Device;

    #[test]
    fn mlp_max_equals_relu_before_the_max_with_the_same_gradients() {
        // The encoder's rewrite (last ReLU after the max) against the definition, bit for bit:
        // the output and every gradient, on values coarse enough that ties and all-negative
        // columns occur.
        use crate::autograd::backward;
        use crate::nn::{Builder, ParamStore};
        let store = ParamStore::new();
        let b = Builder::new(&store, Device::Cpu, 7);
        let layers: Vec<(Linear, LayerNorm)> = [(3, 8), (8, 5)]
            .iter()
            .enumerate()
            .map(|(i, &(ci, co))| (Linear::new(&b.pp(format!("l{i}")), ci, co, true).unwrap(), LayerNorm::new(&b.pp(format!("n{i}")), co, 1e-5, true).unwrap()))
            .collect();
        let (rows, k) = (6, 4);
        let v: Vec<f32> = (0..rows * k * 3).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.25).collect();
        let x = Tensor::from_vec(v, &[rows * k, 3], Device::Cpu).unwrap();
        let weights = Tensor::from_vec((0..rows * 5).map(|i| (i % 7) as f32 - 3.0).collect(), &[rows, 5], Device::Cpu).unwrap();
        let run = |rewritten: bool| {
            let out = if rewritten {
                mlp_max(x.clone(), &layers, rows, k).unwrap()
            } else {
                let mut h = x.clone();
                for (lin, norm) in &layers {
                    h = ew::relu(&norm.forward(&lin.forward(&h).unwrap()).unwrap()).unwrap();
                }
                reduce::max(&layout::reshape(&h, &[rows, k, 5]).unwrap(), 1, false).unwrap().0
            };
            let loss = reduce::sum_all(&ew::mul(&out, &weights).unwrap()).unwrap();
            let g = backward(&loss).unwrap();
            let grads: Vec<Vec<f32>> = store.trainable().iter().map(|p| g.get(&p.value()).unwrap().to_vec_f32().unwrap()).collect();
            (out.to_vec_f32().unwrap(), grads)
        };
        let (want, want_g) = run(false);
        let (got, got_g) = run(true);
        assert!(want.contains(&0.0) && want.iter().any(|&v| v > 0.0), "the case should hold clipped and positive maxima: {want:?}");
        assert_eq!(got, want);
        assert_eq!(got_g, want_g);
    }

    #[test]
    fn grouping_downsamples_and_centres_each_patch() {
        let g = Grouping { num_points: 20, num_groups: 4, group_size: 3, channels: 6 };
        // 30 points on a line, rgb = the index.
        let v: Vec<f32> = (0..30).flat_map(|i| [i as f32, 0.0, 0.0, i as f32, 0.5, 1.0, 9.0]).collect();
        let cloud = Tensor::from_vec(v, &[1, 30, 7], Device::Cpu).unwrap();
        let p = g.group("t", &cloud).unwrap();
        assert_eq!(p.centres.shape(), &[1, 4, 3]);
        assert_eq!(p.groups.shape(), &[1, 4, 3, 6]);
        let gv = p.groups.to_vec_f32().unwrap();
        let cv = p.centres.to_vec_f32().unwrap();
        for m in 0..4 {
            // The centre is its own nearest neighbour: relative xyz 0, its own rgb (x = index).
            assert_eq!(&gv[m * 18..m * 18 + 4], &[0.0, 0.0, 0.0, cv[m * 3]], "patch {m}");
        }
        assert!(g.group("t", &Tensor::zeros(&[1, 30, 2], Device::Cpu).unwrap()).unwrap_err().to_string().contains("C >= 6"));
    }

    #[test]
    fn fourier_features_are_sines_and_cosines_of_the_scaled_coordinates() {
        let xyz = [0.3f32, -0.7, 1.1, 0.05, 0.0, -0.25];
        let t = Tensor::from_vec(xyz.to_vec(), &[1, 2, 3], Device::Cpu).unwrap();
        assert_eq!(fourier_features(&t, 0).unwrap().to_vec_f32().unwrap(), xyz.to_vec());
        let l = 4;
        let f = fourier_features(&t, l).unwrap();
        assert_eq!(f.shape(), &[1, 2, 3 + 6 * l]);
        let v = f.to_vec_f32().unwrap();
        let w = 3 + 6 * l;
        for r in 0..2 {
            for d in 0..3 {
                let x = xyz[r * 3 + d];
                assert_eq!(v[r * w + d], x);
                for k in 0..l {
                    let a = std::f32::consts::PI * (1 << k) as f32 * x;
                    let (s, c) = (v[r * w + 3 + d * l + k], v[r * w + 3 + 3 * l + d * l + k]);
                    assert!((s - a.sin()).abs() < 1e-5 && (c - a.cos()).abs() < 1e-5, "row {r} coord {d} k {k}: {s} {c} vs {a}");
                }
            }
        }
    }
}
