//! The point-cloud encoder: FPS down-sampling, FPS patch centres, KNN groups relative to their
//! centre, a per-point MLP max-pooled over each group (psi), plus a position MLP of the centre:
//! token m = psi(G_m - c_m) + pos(c_m) (DESIGN.md §4).

use super::config::ModelConfig;
use crate::nn::{Builder, LayerNorm, Linear};
use crate::ops::{elementwise as ew, fps, knn, layout, reduce};
use crate::{Error, Result, Tensor};

/// One Linear -> LayerNorm -> ReLU stage of psi.
#[derive(Clone, Debug)]
struct PointLayer {
    lin: Linear,
    norm: LayerNorm,
}

/// psi and pos: the MLP point-patch encoder.
#[derive(Clone, Debug)]
pub struct PointEncoder {
    layers: Vec<PointLayer>,
    out: Linear,
    pos1: Linear,
    pos2: Linear,
    num_points: usize,
    num_groups: usize,
    group_size: usize,
    channels: usize,
    /// Token width.
    pub dim: usize,
}

impl PointEncoder {
    /// The encoder for `cfg` at token width `dim`.
    pub fn new(b: &Builder, cfg: &ModelConfig, dim: usize) -> Result<PointEncoder> {
        let mut layers = Vec::new();
        let mut cin = cfg.point_channels;
        for (i, &w) in cfg.point_mlp.iter().enumerate() {
            let lb = b.pp(format!("psi.{i}"));
            layers.push(PointLayer { lin: Linear::new(&lb.pp("linear"), cin, w, true)?, norm: LayerNorm::new(&lb.pp("norm"), w, 1e-5, true)? });
            cin = w;
        }
        Ok(PointEncoder {
            layers,
            out: Linear::new(&b.pp("psi_out"), cin, dim, true)?,
            pos1: Linear::new(&b.pp("pos.0"), 3, dim, true)?,
            pos2: Linear::new(&b.pp("pos.2"), dim, dim, true)?,
            num_points: cfg.num_points,
            num_groups: cfg.num_groups,
            group_size: cfg.group_size,
            channels: cfg.point_channels,
            dim,
        })
    }

    /// `cloud [B, N, C']` (C' >= channels; xyz first, then rgb) -> tokens `[B, G, D]`.
    /// Down-samples to `num_points` by FPS when N is larger.
    pub fn forward(&self, cloud: &Tensor) -> Result<Tensor> {
        let s = cloud.shape().to_vec();
        if s.len() != 3 || s[2] < self.channels || s[1] < self.num_groups.max(self.group_size) {
            return Err(Error::shape(
                "point_encoder",
                format!(
                    "expected a cloud [B, N >= {}, C >= {}], found {s:?}",
                    self.num_groups.max(self.group_size),
                    self.channels
                ),
            ));
        }
        let bsz = s[0];
        let mut pts = if s[2] == self.channels { cloud.clone() } else { layout::slice(cloud, 2, 0, self.channels)? };
        if s[1] > self.num_points {
            let xyz = layout::slice(&pts, 2, 0, 3)?;
            let idx = fps::fps(&xyz, self.num_points, None)?;
            pts = layout::gather_rows(&pts, &idx)?;
        }
        let xyz = if self.channels == 3 { pts.clone() } else { layout::slice(&pts, 2, 0, 3)? };
        let cidx = fps::fps(&xyz, self.num_groups, None)?;
        let centres = layout::gather_rows(&xyz, &cidx)?; // [B, G, 3]
        let groups = knn::knn_group(&pts, &centres, self.group_size)?.groups; // [B, G, K, C]
        let (g, k) = (self.num_groups, self.group_size);
        let mut h = layout::reshape(&groups, &[bsz * g * k, self.channels])?;
        for layer in &self.layers {
            h = ew::relu(&layer.norm.forward(&layer.lin.forward(&h)?)?)?;
        }
        let w = h.shape()[1];
        let pooled = reduce::max(&layout::reshape(&h, &[bsz * g, k, w])?, 1, false)?.0; // [B G, W]
        let psi = layout::reshape(&self.out.forward(&pooled)?, &[bsz, g, self.dim])?;
        let pos = self.pos2.forward(&ew::gelu(&self.pos1.forward(&centres)?)?)?;
        ew::add(&psi, &pos)
    }
}
