//! A policy at work in an episode: [`Agent`] owns what a rollout must keep between control steps
//! (the frame history, the normalised instruction) and turns one raw observation of the kitchen
//! into the actions to execute, with the same observation pipeline the training batches use
//! (`data::dataset`: the proprioception layout, the point frame, the image reduction and the
//! normaliser). A rollout therefore only steps the environment: `reset()` at the episode start,
//! `act()` at every observation.

use super::observation::{Frame, History};
use super::policy::Policy;
use crate::data::dataset::{image_to_chw, proprio_vector, to_point_frame, Normalizer};
use crate::data::{ACTION_DIM, POINT_DIM};
use crate::{Device, Error, Result};

/// One view as rendered: `height` x `width` RGB bytes, row-major.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    /// Pixels, 3 bytes each.
    pub rgb: &'a [u8],
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// What the kitchen shows at one control step, before any normalisation.
#[derive(Clone, Debug)]
pub struct RawObservation<'a> {
    /// The fused cloud in the robot base frame, [`POINT_DIM`] channels per point.
    pub points: Vec<f32>,
    /// The camera views in the stored order.
    pub views: Vec<View<'a>>,
    /// Hand position (world, m).
    pub eef_pos: [f32; 3],
    /// Hand orientation (w, x, y, z).
    pub eef_quat: [f32; 4],
    /// Finger joints (m).
    pub gripper_qpos: [f32; 2],
}

/// A policy acting in one episode at a time.
pub struct Agent<'a> {
    policy: &'a Policy,
    norm: &'a Normalizer,
    lang: Vec<f32>,
    history: History,
    device: Device,
}

impl<'a> Agent<'a> {
    /// An agent for `policy` (whose data statistics are `norm`) following the instruction whose
    /// frozen text embedding is `instruction`, running on `device`.
    pub fn new(policy: &'a Policy, norm: &'a Normalizer, instruction: &[f32], device: Device) -> Result<Agent<'a>> {
        let lang = norm.normalize_lang(instruction).map_err(|e| Error::invalid("agent", e.to_string()))?;
        Ok(Agent { policy, norm, lang, history: History::new(policy.context()), device })
    }

    /// Forgets the frames of the previous episode (the next `act` fills the history anew).
    pub fn reset(&mut self) {
        self.history = History::new(self.policy.context());
    }

    /// The actions to execute after `obs`: one sampled chunk ([`Policy::actions_per_call`]
    /// actions), in the environment's units, each component clamped to [-1, 1].
    pub fn act<R: rand::Rng + ?Sized>(&mut self, obs: RawObservation<'_>, rng: &mut R) -> Result<Vec<[f32; ACTION_DIM]>> {
        let m = &self.policy.cfg().model;
        let s = m.image_size;
        if obs.points.len() % POINT_DIM != 0 {
            return Err(Error::invalid("agent", format!("a cloud of points with {POINT_DIM} channels each, found {} values", obs.points.len())));
        }
        let mut images = Vec::with_capacity(obs.views.len() * 3 * s * s);
        for v in &obs.views {
            images.extend(image_to_chw(v.rgb, v.height, v.width, s).map_err(|e| Error::invalid("agent", e.to_string()))?);
        }
        let mut proprio = proprio_vector(&obs.eef_pos, &obs.eef_quat, &obs.gripper_qpos);
        let mut points = obs.points;
        to_point_frame(&mut points, m.point_frame, &obs.eef_pos);
        self.norm.normalize_proprio(&mut proprio);
        self.history.push(Frame { points, images, proprio });
        let observation = self.history.observation(&self.lang, obs.views.len(), s, self.device)?;
        let chunk = self.policy.sample(&observation, rng)?.to_vec_f32()?;
        Ok(chunk
            .chunks_exact(m.action_dim)
            .map(|a| {
                let mut a = a.to_vec();
                self.norm.denormalize_action(&mut a);
                std::array::from_fn(|k| a[k].clamp(-1.0, 1.0))
            })
            .collect())
    }
}
