//! The policy's input, one type for every architecture, the trainer and the rollout: an
//! [`Observation`] (tensors on a device), built from host buffers by [`Observation::from_host`],
//! and the frame history a rollout keeps ([`History`]: the last C frames, C = the policy's
//! context, 1 except for the BC-Transformer).

use crate::data::dataset::PROPRIO_DIM;
use crate::data::POINT_DIM;
use crate::{Device, Error, Result, Tensor};
use std::collections::VecDeque;

/// One batch of observations (time step k), already normalised.
///
/// **Frame history** (the BC-Transformer, `model.architecture = "bc_transformer"`): a sample may
/// carry the C most recent frames instead of one. Then `points`, `images` and `proprio` have
/// `B * C` rows, sample-major and oldest frame first (row `b * C + i` is frame `i` of sample `b`),
/// while `lang` keeps one row per sample (the instruction does not change within an episode); C
/// is `proprio` rows / `lang` rows ([`Observation::frames`]). FPV-Net and DP3 take C = 1 only and
/// reject anything else ([`Observation::expect_single_frame`]).
#[derive(Clone, Debug)]
pub struct Observation {
    /// Fused point cloud `[B, N, C]` (xyz in the robot base frame, then rgb), if the model uses it
    /// (`[B * frames, N, C]` with history).
    pub points: Option<Tensor>,
    /// RGB views `[B, V, 3, S, S]`, if the model uses them (`[B * frames, V, 3, S, S]` with history).
    pub images: Option<Tensor>,
    /// Frozen text embedding of the instruction `[B, text_dim]` (one row per sample, always).
    pub lang: Tensor,
    /// Proprioception `[B, proprio_dim]` (`[B * frames, proprio_dim]` with history).
    pub proprio: Tensor,
    /// Training only, for `fpvnet.aux_goal`: `[B, 4]`, the hand's normalised position at the end
    /// of each sample's demo (xyz, normalised like the proprioception's) and a weight, 1 for an
    /// expert demo and 0 for a policy-driven episode (which has no goal). None elsewhere.
    pub goal: Option<Tensor>,
}

impl Observation {
    /// A deterministic batch of `b` single-frame observations and action chunks `[b, horizon,
    /// action_dim]` at the sizes of config `c` (clouds of 4096 points as the demos store them;
    /// the model FPS-samples its own `num_points`): synthetic inputs for the policy benches and
    /// `examples/profile_step.rs`, not data to learn from.
    pub fn synthetic(c: &super::Config, b: usize, dev: Device) -> Result<(Observation, Tensor)> {
        let m = &c.model;
        let n = 4096;
        let f = |len: usize, s: f32| -> Vec<f32> { (0..len).map(|i| ((i as f32 * 0.618).fract() - 0.5) * s).collect() };
        Ok((
            Observation {
                points: Some(Tensor::from_vec(f(b * n * 6, 1.0), &[b, n, 6], dev)?),
                images: Some(Tensor::from_vec(f(b * m.cameras * 3 * m.image_size * m.image_size, 2.0), &[b, m.cameras, 3, m.image_size, m.image_size], dev)?),
                lang: Tensor::from_vec(f(b * m.text_dim, 0.1), &[b, m.text_dim], dev)?,
                proprio: Tensor::from_vec(f(b * m.proprio_dim, 1.0), &[b, m.proprio_dim], dev)?,
                goal: None,
            },
            Tensor::from_vec(f(b * m.horizon * m.action_dim, 1.0), &[b, m.horizon, m.action_dim], dev)?,
        ))
    }

    /// Frames per sample: `proprio` rows per `lang` row (1 for a single-step observation); an
    /// error when `proprio` is not a whole number of frames per sample.
    pub fn frames(&self) -> Result<usize> {
        let (rows, bsz) = (self.proprio.shape().first().copied().unwrap_or(0), self.lang.shape().first().copied().unwrap_or(0));
        if bsz == 0 || rows % bsz != 0 || rows == 0 {
            return Err(Error::shape(
                "observation",
                format!("expected proprio [B * frames, P] for lang [B, T] with B, frames >= 1; found proprio {:?}, lang {:?}", self.proprio.shape(), self.lang.shape()),
            ));
        }
        Ok(rows / bsz)
    }

    /// Errors (naming `model`) unless the observation holds one frame per sample.
    pub fn expect_single_frame(&self, model: &'static str) -> Result<()> {
        match self.frames()? {
            1 => Ok(()),
            c => Err(Error::invalid(
                model,
                format!("{model} takes one frame per sample, found a {c}-frame history (proprio {:?}, lang {:?}); only bc_transformer uses frame history", self.proprio.shape(), self.lang.shape()),
            )),
        }
    }

    /// Uploads host buffers of `size` samples with `frames` frames each (`Observation`'s history
    /// layout: sample-major, oldest frame first) to `device`: `points` holds `num_points` points
    /// of [`POINT_DIM`] channels per frame, `images` `views` CHW images of `image_size`^2 pixels
    /// per frame, `proprio` [`PROPRIO_DIM`] values per frame and `lang` one embedding per sample.
    #[allow(clippy::too_many_arguments)]
    pub fn from_host(
        size: usize,
        frames: usize,
        points: Vec<f32>,
        num_points: usize,
        images: Vec<f32>,
        views: usize,
        image_size: usize,
        lang: Vec<f32>,
        proprio: Vec<f32>,
        device: Device,
    ) -> Result<Observation> {
        let rows = size * frames;
        if size == 0 || lang.len() % size != 0 {
            return Err(Error::shape("observation", format!("expected {size} >= 1 language embeddings of equal width, found {} values", lang.len())));
        }
        let text_dim = lang.len() / size;
        Ok(Observation {
            points: Some(Tensor::from_vec(points, &[rows, num_points, POINT_DIM], device)?),
            images: Some(Tensor::from_vec(images, &[rows, views, 3, image_size, image_size], device)?),
            lang: Tensor::from_vec(lang, &[size, text_dim], device)?,
            proprio: Tensor::from_vec(proprio, &[rows, PROPRIO_DIM], device)?,
            goal: None,
        })
    }
}

/// One time step of a rollout on the host, already normalised: a fused cloud (`num_points` x
/// [`POINT_DIM`]), the views as CHW images, the proprioception ([`PROPRIO_DIM`]).
#[derive(Clone, Debug)]
pub struct Frame {
    /// Point cloud, point-major.
    pub points: Vec<f32>,
    /// The views, each `3 x S x S`.
    pub images: Vec<f32>,
    /// Proprioception.
    pub proprio: Vec<f32>,
}

/// The last `context` frames of an episode, the policy's view of time: at the episode start the
/// first frame fills the whole history (as the BC-Transformer's training windows are padded).
#[derive(Clone, Debug)]
pub struct History {
    context: usize,
    frames: VecDeque<Frame>,
}

impl History {
    /// An empty history of `context` frames (at least 1).
    pub fn new(context: usize) -> History {
        let context = context.max(1);
        History { context, frames: VecDeque::with_capacity(context) }
    }

    /// Appends the newest frame, dropping the oldest beyond the context.
    pub fn push(&mut self, frame: Frame) {
        while self.frames.len() + 1 < self.context {
            self.frames.push_back(frame.clone());
        }
        self.frames.push_back(frame);
        while self.frames.len() > self.context {
            self.frames.pop_front();
        }
    }

    /// The observation of the held frames (one sample; `views` images of `image_size`^2 pixels
    /// per frame) with the normalised instruction embedding `lang`.
    pub fn observation(&self, lang: &[f32], views: usize, image_size: usize, device: Device) -> Result<Observation> {
        let Some(first) = self.frames.front() else {
            return Err(Error::invalid("history", "no frame pushed yet; push the current frame before asking for an observation".to_string()));
        };
        let cat = |f: fn(&Frame) -> &Vec<f32>| self.frames.iter().flat_map(|fr| f(fr).iter().copied()).collect::<Vec<f32>>();
        let n = first.points.len() / POINT_DIM;
        Observation::from_host(1, self.frames.len(), cat(|f| &f.points), n, cat(|f| &f.images), views, image_size, lang.to_vec(), cat(|f| &f.proprio), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(i: f32) -> Frame {
        Frame { points: vec![i; 2 * POINT_DIM], images: vec![i; 3 * 4], proprio: vec![i; PROPRIO_DIM] }
    }

    #[test]
    fn history_pads_with_the_first_frame_and_keeps_the_newest() {
        let mut h = History::new(3);
        assert!(h.observation(&[0.0; 4], 1, 2, Device::Cpu).is_err());
        h.push(frame(1.0));
        let o = h.observation(&[0.5; 4], 1, 2, Device::Cpu).unwrap();
        assert_eq!(o.frames().unwrap(), 3);
        assert_eq!(o.proprio.to_vec_f32().unwrap(), vec![1.0; 3 * PROPRIO_DIM]);
        h.push(frame(2.0));
        h.push(frame(3.0));
        h.push(frame(4.0));
        let o = h.observation(&[0.5; 4], 1, 2, Device::Cpu).unwrap();
        let p = o.proprio.to_vec_f32().unwrap();
        assert_eq!([p[0], p[PROPRIO_DIM], p[2 * PROPRIO_DIM]], [2.0, 3.0, 4.0]);
        assert_eq!(o.points.unwrap().shape(), &[3, 2, POINT_DIM]);
        assert_eq!(o.images.unwrap().shape(), &[3, 1, 3, 2, 2]);
        assert_eq!(o.lang.shape(), &[1, 4]);
        // A one-frame history is the current frame alone.
        let mut one = History::new(1);
        one.push(frame(1.0));
        one.push(frame(2.0));
        assert_eq!(one.observation(&[0.0; 4], 1, 2, Device::Cpu).unwrap().proprio.to_vec_f32().unwrap(), vec![2.0; PROPRIO_DIM]);
    }
}
