//! Scripted experts: per-task stage machines over privileged state (object and handle poses,
//! joint angles). Each stage tracks a (possibly moving) end-effector target with a top-down hand
//! of a given yaw; small Gaussian noise on the motion components makes demonstrations vary.

use super::env::Env;
use super::kitchen::{ObjectInfo, COUNTER_Z};
use super::math;
use super::rng::Rng;
use super::robot::{self, MAX_DPOS, MAX_DROT};
use super::tasks::TaskKind;
use super::{SimError, Split};
use std::f64::consts::FRAC_PI_2;
use mujoco_rs::prelude::*;
use std::rc::Rc;

type TargetFn = Rc<dyn Fn(&Env) -> ([f64; 3], f64)>;
type CondFn = Rc<dyn Fn(&Env) -> bool>;

/// Orientation tolerance (rad) of every [`Until::Reached`] stage.
const REACHED_ROT: f64 = 0.08;

/// Rotation (axis-angle) from the hand's orientation `r` to the top-down grasp at `yaw`.
fn rotation_error(r: &math::Mat3, yaw: f64) -> [f64; 3] {
    math::mat_to_axis_angle(&math::matmul(&robot::top_down(yaw), &math::transpose(r)))
}

#[derive(Clone)]
enum Until {
    /// Position within this distance (m) and orientation within [`REACHED_ROT`].
    Reached(f64),
    /// A fixed number of control steps.
    Steps(usize),
    /// A state predicate.
    Cond(CondFn),
}

#[derive(Clone)]
struct Stage {
    target: TargetFn,
    grip: f64,
    until: Until,
    max_steps: usize,
    /// When this predicate holds, jump back to the given stage (e.g. a lost grasp).
    retry: Option<(CondFn, usize)>,
    /// Evaluate the target once on entering the stage and keep it (retreats must not follow a
    /// part that the hand might nudge).
    freeze: bool,
}

impl Stage {
    /// The stage's target now: the `frozen` one for a freezing stage once it was evaluated,
    /// else its target function at `env`.
    fn target_now(&self, frozen: Option<([f64; 3], f64)>, env: &Env) -> ([f64; 3], f64) {
        match frozen {
            Some(f) if self.freeze => f,
            _ => (self.target)(env),
        }
    }
}

/// One step of the expert: the action it means and the action it executes (see [`Expert::actions`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertAction {
    /// The script's command without noise (what a demonstration records).
    pub clean: [f32; 7],
    /// The command with the expert's noise (what is sent to the robot).
    pub executed: [f32; 7],
}

/// A scripted expert for one episode. A clone continues from the same stage (see [`Expert::plan`]).
#[derive(Clone)]
pub struct Expert {
    stages: Vec<Stage>,
    idx: usize,
    steps_in_stage: usize,
    rng: Rng,
    noise: f64,
    retries: usize,
    frozen: Option<([f64; 3], f64)>,
    gain: f64,
    max_action: f64,
    approach: Approach,
    catch_up: bool,
    /// Stages finished by their own condition before any stage ran out of steps (see
    /// [`Expert::reached`]).
    reached: usize,
    /// Whether a stage has run out of its steps.
    timed_out: bool,
    /// The hand's closest approach so far to the target of stage `reached`.
    reach_dist: f64,
}

pub use super::spec::Approach;

/// Height gained per metre of horizontal distance by the [`Approach::Funnel`] target.
pub const FUNNEL_SLOPE: f64 = 1.5;

/// Default tracking gain of [`Expert::with_gain`].
pub const DEFAULT_GAIN: f64 = 0.8;

fn fixed(p: [f64; 3], yaw: f64) -> TargetFn {
    Rc::new(move |_| (p, yaw))
}

/// A target that follows site `site` (a moving part's) at offset `d`, hand yaw 0.
fn site_offset(site: &str, d: [f64; 3]) -> TargetFn {
    let site = site.to_string();
    Rc::new(move |e: &Env| (math::add(e.site_pos(&site), d), 0.0))
}

fn mv(target: TargetFn, grip: f64, tol: f64) -> Stage {
    Stage { target, grip, until: Until::Reached(tol), max_steps: 120, retry: None, freeze: false }
}

fn wait(target: TargetFn, grip: f64, n: usize) -> Stage {
    Stage { target, grip, until: Until::Steps(n), max_steps: n + 1, retry: None, freeze: false }
}

fn until(target: TargetFn, grip: f64, cond: CondFn, max_steps: usize) -> Stage {
    Stage { target, grip, until: Until::Cond(cond), max_steps, retry: None, freeze: false }
}

/// Grasp height above an object's bottom: the palm (4 cm above the grasp point) must clear the
/// object's top, and the fingertips (2 cm below) the support.
fn grasp_h(o: &ObjectInfo) -> f64 {
    (o.height - 0.022).max(0.024)
}

const OPEN: f64 = -1.0;
const CLOSE: f64 = 1.0;

/// Where an object is picked from or put: from above, or horizontally through a front opening.
#[derive(Clone, Copy)]
enum Access {
    Top,
    Front { front_y: f64 },
}

/// A vertical-axis rotating part grasped at a radius: doors, knobs, faucet handle, spout.
#[derive(Clone)]
struct Lever {
    joint: String,
    axis_xy: [f64; 2],
    /// Grasp point relative to the axis at joint angle 0 (xy) and its height.
    v0: [f64; 2],
    z: f64,
    /// World rotation about +z per unit joint angle (+1 or -1).
    s: f64,
    /// Hand yaw at joint angle 0.
    yaw0: f64,
    /// Whether the approach direction turns with the part (doors) or stays world -y.
    turn_approach: bool,
}

impl Lever {
    fn at(&self, th: f64) -> ([f64; 3], f64) {
        let a = self.s * th;
        let (sn, c) = a.sin_cos();
        let p = [
            self.axis_xy[0] + c * self.v0[0] - sn * self.v0[1],
            self.axis_xy[1] + sn * self.v0[0] + c * self.v0[1],
            self.z,
        ];
        (p, self.yaw0 + a)
    }
}

impl Expert {
    /// The expert for `env`'s task, built from the episode's initial state; `seed` drives the noise.
    pub fn new(env: &Env, seed: u64) -> Expert {
        let stages = build(env, Approach::Waypoints);
        Expert {
            stages,
            idx: 0,
            steps_in_stage: 0,
            rng: Rng::derive(seed, 0x6578_7074),
            noise: 0.04,
            retries: 0,
            frozen: None,
            gain: DEFAULT_GAIN,
            max_action: 1.0,
            approach: Approach::Waypoints,
            catch_up: false,
            reached: 0,
            timed_out: false,
            reach_dist: f64::INFINITY,
        }
    }

    /// Skip a waypoint the hand has already passed (default off): when the current stage is a
    /// move whose next stage is a move too, and the hand lies on the straight path between their
    /// targets (within the current stage's tolerance, at its orientation), the current stage is
    /// done. That path is what the expert itself drives after reaching the waypoint, so from such
    /// a state it continues as it would have. For labelling states another policy reached
    /// (DAgger): a policy that went straight for a drawer handle would otherwise be labelled
    /// "back up to the waypoint 7 cm above it" beside demos that close the gripper there.
    /// Demonstrations never need it (the expert passes its own waypoints).
    pub fn with_catch_up(mut self, on: bool) -> Expert {
        self.catch_up = on;
        self
    }

    /// Whether the hand (`p`, `r`) is on the path from the current stage's target to the next
    /// one's, both moves (see [`Expert::with_catch_up`]).
    fn on_path_to_next(&self, env: &Env, p: [f64; 3], r: &math::Mat3) -> bool {
        let (Some(a), Some(b)) = (self.stages.get(self.idx), self.stages.get(self.idx + 1)) else {
            return false;
        };
        let (Until::Reached(tol), Until::Reached(_)) = (&a.until, &b.until) else {
            return false;
        };
        if a.freeze || b.freeze {
            return false;
        }
        let ((ta, yaw), (tb, _)) = ((a.target)(env), (b.target)(env));
        math::norm(rotation_error(r, yaw)) < REACHED_ROT && segment_distance(p, ta, tb) < *tol
    }

    /// Set the tracking gain: the fraction of the remaining error to a stage's target that one
    /// step's command asks for (default 0.8). A lower gain slows the approach to every target,
    /// so the command is a smoother function of the state and demonstrations are longer.
    pub fn with_gain(mut self, gain: f64) -> Expert {
        self.gain = gain.clamp(0.01, 1.0);
        self
    }

    /// Cap every motion component of the command at this magnitude (default 1, the controller's
    /// limit: 5 cm and 0.5 rad per step).
    pub fn with_max_action(mut self, max_action: f64) -> Expert {
        self.max_action = max_action.clamp(0.01, 1.0);
        self
    }

    /// Rebuild the script for `env` with another [`Approach`] (the default is waypoints).
    pub fn with_approach(mut self, env: &Env, approach: Approach) -> Expert {
        if approach == self.approach {
            return self;
        }
        self.approach = approach;
        self.stages = build(env, approach);
        self.idx = 0;
        self.steps_in_stage = 0;
        self.frozen = None;
        (self.reached, self.timed_out, self.reach_dist) = (0, false, f64::INFINITY);
        self
    }

    /// Set the action noise (std of the motion components, in action units; default 0.04).
    pub fn with_noise(mut self, noise: f64) -> Expert {
        self.noise = noise.max(0.0);
        self
    }

    /// The hand's distance to the current stage's position target when that stage is the move
    /// onto a grasp: its gripper is not closed and the next stage closes it (`None` otherwise).
    /// `fpv collect --miss-grasp` closes the hand early there, on purpose.
    pub fn grasp_distance(&self, env: &Env) -> Option<f64> {
        let (st, next) = (self.stages.get(self.idx)?, self.stages.get(self.idx + 1)?);
        if st.grip >= CLOSE || next.grip < CLOSE || !matches!(st.until, Until::Reached(_)) {
            return None;
        }
        Some(math::norm(math::sub(st.target_now(self.frozen, env).0, env.eef_pose().0)))
    }

    /// Goes back from the move onto a grasp ([`Expert::grasp_distance`]) to the stage before it
    /// (the point above the handle), so that a hand that missed the grasp comes down onto it again
    /// rather than straight across; returns whether it went back.
    pub fn restart_grasp(&mut self, env: &Env) -> bool {
        if self.idx == 0 || self.grasp_distance(env).is_none() {
            return false;
        }
        self.idx -= 1;
        self.steps_in_stage = 0;
        self.frozen = None;
        true
    }

    /// Index of the current stage and the number of stages (for traces).
    pub fn progress(&self) -> (usize, usize) {
        (self.idx, self.stages.len())
    }

    /// How far the states seen so far got through the script honestly: the number of stages that
    /// finished by their own condition (target reached, steps waited, drawer open) before the
    /// first stage ran out of steps, and the hand's closest approach to the position target of
    /// the next stage (the first not reached; `None` when every stage was). [`Expert::progress`]
    /// alone cannot say this: a stage that runs out of steps hands over to the next one, so a
    /// shadow expert that watched a hand wander for 250 steps stands in stage 3 of a drawer
    /// script (120 + 120 + 8 steps) without the hand ever having been near the handle.
    pub fn reached(&self) -> (usize, Option<f64>) {
        (self.reached, (self.reached < self.stages.len()).then_some(self.reach_dist))
    }

    /// The current stage's target (position, hand yaw), for traces.
    pub fn current_target(&self, env: &Env) -> Option<([f64; 3], f64)> {
        self.stages.get(self.idx).map(|s| (s.target)(env))
    }

    /// Whether every stage has been executed.
    pub fn finished(&self) -> bool {
        self.idx >= self.stages.len()
    }

    /// The chunk of `steps` clean actions this expert would take from the current state, by
    /// looking ahead: a copy of it drives the episode without noise and `env` is restored
    /// afterwards (this expert is not advanced). Past the episode's end the last action repeats,
    /// as a training chunk that runs past a demo's end does. Labels for states that another policy
    /// visited (DAgger for a chunked policy): the next `steps` actions of one coherent plan, where
    /// asking at every step would give corrections along the other policy's path.
    pub fn plan(&self, env: &mut Env, steps: usize) -> Result<Vec<[f32; 7]>, SimError> {
        let snap = env.snapshot();
        // Restoring recomputes the kinematics from the state (after a step MuJoCo's are those of
        // the last substep's start), so the plan starts where the episode continues after it.
        env.restore(&snap)?;
        let mut ahead = self.clone();
        let mut out = Vec::with_capacity(steps);
        while out.len() < steps {
            let a = ahead.actions(env).clean;
            out.push(a);
            if env.step(&a).done {
                break;
            }
        }
        if let Some(&last) = out.last() {
            out.resize(steps, last);
        }
        env.restore(&snap)?;
        Ok(out)
    }

    /// The next 7-D action for the current state, noise included: what the expert executes.
    pub fn action(&mut self, env: &Env) -> [f32; 7] {
        self.actions(env).executed
    }

    /// The next action twice: `clean`, the script's own command, and `executed`, the same with the
    /// expert's Gaussian noise on the motion components. Demonstrations record the clean action
    /// and execute the noisy one (DART, Laskey et al. 2017): the data then shows how the expert
    /// recovers from perturbed states without teaching the policy the noise itself.
    pub fn actions(&mut self, env: &Env) -> ExpertAction {
        let (p, r) = env.eef_pose();
        // Advance through finished stages (several may finish at once).
        while self.idx < self.stages.len() {
            let st = &self.stages[self.idx];
            if let Some((cond, back)) = &st.retry {
                if cond(env) && self.retries < 3 {
                    self.retries += 1;
                    self.idx = *back;
                    self.steps_in_stage = 0;
                    self.frozen = None;
                    continue;
                }
            }
            if st.freeze && self.frozen.is_none() {
                self.frozen = Some((st.target)(env));
            }
            let (tp, yaw) = st.target_now(self.frozen, env);
            let done = match &st.until {
                Until::Reached(tol) => math::norm(math::sub(tp, p)) < *tol && math::norm(rotation_error(&r, yaw)) < REACHED_ROT,
                Until::Steps(n) => self.steps_in_stage >= *n,
                Until::Cond(c) => c(env),
            };
            let done = done || (self.catch_up && self.on_path_to_next(env, p, &r));
            if !self.timed_out && self.reached == self.idx {
                self.reach_dist = self.reach_dist.min(math::norm(math::sub(tp, p)));
                if done {
                    self.reached += 1;
                    self.reach_dist = f64::INFINITY;
                } else if self.steps_in_stage >= st.max_steps {
                    self.timed_out = true;
                }
            }
            if done || self.steps_in_stage >= st.max_steps {
                if self.idx + 1 < self.stages.len() {
                    self.frozen = None;
                }
                self.idx += 1;
                self.steps_in_stage = 0;
            } else {
                break;
            }
        }
        if self.timed_out {
            // The script moved on without that stage; keep measuring the hand against its target
            // (evaluated now: a frozen target is the one it would freeze to now).
            if let Some(s) = self.stages.get(self.reached) {
                self.reach_dist = self.reach_dist.min(math::norm(math::sub((s.target)(env).0, p)));
            }
        }
        let st = match self.stages.get(self.idx).or(self.stages.last()) {
            Some(s) => s,
            None => {
                let idle = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
                return ExpertAction { clean: idle, executed: idle };
            }
        };
        self.steps_in_stage += 1;
        let (tp, yaw) = st.target_now(self.frozen, env);
        let gain = self.gain;
        let dp = math::scale(math::sub(tp, p), gain / MAX_DPOS);
        let dr = math::scale(rotation_error(&r, yaw), gain / MAX_DROT);
        let (mut clean, mut executed) = ([0.0f32; 7], [0.0f32; 7]);
        let cap = self.max_action;
        for i in 0..3 {
            let (p, r) = (dp[i].clamp(-cap, cap), dr[i].clamp(-cap, cap));
            clean[i] = p as f32;
            clean[i + 3] = r as f32;
            executed[i] = (p + self.noise * self.rng.normal()).clamp(-1.0, 1.0) as f32;
            executed[i + 3] = (r + self.noise * self.rng.normal()).clamp(-1.0, 1.0) as f32;
        }
        clean[6] = st.grip as f32;
        executed[6] = st.grip as f32;
        ExpertAction { clean, executed }
    }
}

/// Distance from `p` to the segment from `a` to `b`.
fn segment_distance(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let (ab, ap) = (math::sub(b, a), math::sub(p, a));
    let len2 = math::dot(ab, ab);
    let t = if len2 > 0.0 { (math::dot(ab, ap) / len2).clamp(0.0, 1.0) } else { 0.0 };
    math::norm(math::sub(p, math::add(a, math::scale(ab, t))))
}

/// Stages that rise to a safe height above the current hand position first.
fn rise(env: &Env, z: f64, yaw: f64, grip: f64) -> Stage {
    let (p, _) = env.eef_pose();
    mv(fixed([p[0], p[1], p[2].max(z)], yaw), grip, 0.03)
}

fn pnp_stages(
    env: &Env,
    obj: &ObjectInfo,
    src: Access,
    dst: Access,
    place: [f64; 3],
    yaw_obj: f64,
    out: &mut Vec<Stage>,
) {
    let name = obj.name.clone();
    let gh = grasp_h(obj);
    let (o0, _) = env.object_pose(&name);
    let yaw = math::wrap(FRAC_PI_2 + yaw_obj);
    let follow = {
        let name = name.clone();
        move |dz: f64| -> TargetFn {
            let name = name.clone();
            Rc::new(move |e: &Env| {
                let (o, _) = e.object_pose(&name);
                ([o[0], o[1], o[2] + dz], yaw)
            })
        }
    };
    // Height at which the object's bottom travels: above every counter object (tallest 0.19 m).
    let carry_bottom = place[2].max(o0[2]).max(COUNTER_Z + 0.12) + 0.09;
    let bottom0 = o0[2];
    let lost = {
        let name = name.clone();
        Rc::new(move |e: &Env| {
            let (o, _) = e.object_pose(&name);
            let (p, _) = e.eef_pose();
            math::norm(math::sub([o[0], o[1], o[2] + gh], p)) > 0.05
        }) as CondFn
    };
    let start = out.len();
    let with_retry = |mut s: Stage| {
        s.retry = Some((lost.clone(), start));
        s
    };
    // Lateral moves happen in a lane in front of the fixtures (y = LANE) so the hand never cuts
    // through a microwave or coffee machine on its way.
    let cur: [f64; 3];
    match src {
        Access::Top => {
            let z_hi = (bottom0 + obj.height + 0.07).max(COUNTER_Z + 0.23);
            out.push(mv(fixed([o0[0], o0[1].min(LANE), z_hi], yaw), OPEN, 0.03));
            if o0[1] > LANE + 0.02 {
                out.push(mv(fixed([o0[0], o0[1], z_hi], yaw), OPEN, 0.02));
            }
            out.push(mv(follow(gh), OPEN, 0.006));
            out.push(wait(follow(gh), CLOSE, 10));
            let lift = carry_bottom.max(bottom0 + 0.09) + gh;
            out.push(mv(fixed([o0[0], o0[1], lift], yaw), CLOSE, 0.02));
            cur = [o0[0], o0[1], lift];
        }
        Access::Front { front_y } => {
            let ay = front_y - 0.12;
            out.push(mv(fixed([o0[0], ay, bottom0 + gh + 0.01], yaw), OPEN, 0.02));
            out.push(mv(follow(gh), OPEN, 0.006));
            out.push(wait(follow(gh), CLOSE, 10));
            out.push(mv(fixed([o0[0], o0[1], bottom0 + gh + 0.025], yaw), CLOSE, 0.01));
            out.push(mv(fixed([o0[0], ay, bottom0 + gh + 0.025], yaw), CLOSE, 0.02));
            cur = [o0[0], ay, bottom0 + gh + 0.025];
        }
    }
    match dst {
        Access::Top => {
            let cz = carry_bottom + gh;
            if cur[1] > LANE + 0.02 {
                out.push(with_retry(mv(fixed([cur[0], LANE, cz], yaw), CLOSE, 0.03)));
            }
            out.push(with_retry(mv(fixed([place[0], place[1].min(LANE), cz], yaw), CLOSE, 0.03)));
            if place[1] > LANE + 0.02 {
                out.push(with_retry(mv(fixed([place[0], place[1], cz], yaw), CLOSE, 0.02)));
            }
            out.push(with_retry(mv(fixed([place[0], place[1], place[2] + 0.012 + gh], yaw), CLOSE, 0.008)));
            out.push(wait(fixed([place[0], place[1], place[2] + 0.012 + gh], yaw), OPEN, 8));
            out.push(mv(fixed([place[0], place[1], place[2] + gh + 0.12], yaw), OPEN, 0.02));
        }
        Access::Front { front_y } => {
            let ay = front_y - 0.12;
            let zin = place[2] + 0.03 + gh;
            let zt = cur[2].max(zin);
            if cur[1] > LANE + 0.02 {
                out.push(with_retry(mv(fixed([cur[0], LANE, zt], yaw), CLOSE, 0.03)));
            }
            out.push(with_retry(mv(fixed([place[0], ay, zt], yaw), CLOSE, 0.02)));
            out.push(with_retry(mv(fixed([place[0], ay, zin], yaw), CLOSE, 0.02)));
            out.push(mv(fixed([place[0], place[1], zin], yaw), CLOSE, 0.01));
            out.push(mv(fixed([place[0], place[1], place[2] + 0.012 + gh], yaw), CLOSE, 0.008));
            out.push(wait(fixed([place[0], place[1], place[2] + 0.012 + gh], yaw), OPEN, 8));
            out.push(mv(fixed([place[0], ay, place[2] + 0.012 + gh], yaw), OPEN, 0.02));
        }
    }
}

/// y of the travel lane in front of the counter fixtures.
const LANE: f64 = 0.15;

/// Hand yaw at joint angle 0 for a part grasped across a bar pointing along -y: +-pi/2 are
/// equivalent grasps; take the one whose turn from `from` to `to` stays nearest the neutral yaw.
fn sym_yaw(from: f64, to: f64) -> f64 {
    let mid = 0.5 * (from + to);
    if (FRAC_PI_2 + mid).abs() <= (-FRAC_PI_2 + mid).abs() {
        FRAC_PI_2
    } else {
        -FRAC_PI_2
    }
}

/// Grasp a lever at its grip point, rotate it to `goal` (joint angle), release and lift.
fn lever_stages(lv: Lever, opening: f64, goal: f64, lead: f64, done_at: CondFn, out: &mut Vec<Stage>) {
    let g_open = robot::grip_for_opening(opening);
    let cur = {
        let lv = lv.clone();
        move |e: &Env| lv.at(e.joint_qpos(&lv.joint))
    };
    let above = {
        let cur = cur.clone();
        Rc::new(move |e: &Env| {
            let (p, y) = cur(e);
            ([p[0], p[1], p[2] + 0.07], y)
        }) as TargetFn
    };
    // Come in from the front (the part's outward side), level with the grip point plus a margin,
    // so the fingers never rise into a handle bar from below.
    let front = {
        let lv = lv.clone();
        Rc::new(move |e: &Env| {
            let th = e.joint_qpos(&lv.joint);
            let (p, y) = lv.at(th);
            let a = if lv.turn_approach { lv.s * th } else { 0.0 };
            let n = [0.1 * a.sin(), -0.1 * a.cos()];
            ([p[0] + n[0], p[1] + n[1], p[2] + 0.07], y)
        }) as TargetFn
    };
    let at = Rc::new(cur.clone()) as TargetFn;
    if !lv.turn_approach {
        // Reach the part's x in the travel lane first (never cut through a neighbouring fixture).
        let f = front.clone();
        out.push(mv(
            Rc::new(move |e: &Env| {
                let (p, y) = f(e);
                ([p[0], p[1].min(LANE), p[2].max(COUNTER_Z + 0.15)], y)
            }),
            g_open,
            0.04,
        ));
    }
    let start = out.len();
    out.push(mv(front.clone(), g_open, 0.03));
    out.push(mv(above.clone(), g_open, 0.015));
    out.push(mv(at.clone(), g_open, 0.006));
    out.push(wait(at, CLOSE, 8));
    let turn = {
        let lv = lv.clone();
        Rc::new(move |e: &Env| {
            let th = e.joint_qpos(&lv.joint);
            let tn = th + (goal - th).clamp(-lead, lead);
            lv.at(tn)
        }) as TargetFn
    };
    let lost = {
        let lv = lv.clone();
        Rc::new(move |e: &Env| {
            let (p, _) = lv.at(e.joint_qpos(&lv.joint));
            let (q, _) = e.eef_pose();
            math::norm(math::sub(p, q)) > 0.045
        }) as CondFn
    };
    let mut s = until(turn.clone(), CLOSE, done_at, 150);
    s.retry = Some((lost, start));
    out.push(s);
    // Keep leading the part while the fingers open: settling back onto the current pose would
    // let the compliant arm drag the part back.
    out.push(wait(turn, OPEN, 6));
    // Lift straight off the handle first (the bar slides out between the open fingers), then back off.
    let mut s = mv(above, OPEN, 0.02);
    s.freeze = true;
    out.push(s);
    let mut s = mv(front, OPEN, 0.03);
    s.freeze = true;
    out.push(s);
}

fn build(env: &Env, approach: Approach) -> Vec<Stage> {
    use TaskKind::*;
    let lay = env.layout().clone();
    let ep = env.episode().clone();
    let mut out = Vec::new();
    let kind = env.spec().kind;
    match kind {
        PnPCounterToCab | PnPCabToCounter | PnPCounterToSink | PnPSinkToCounter | PnPCounterToMicrowave
        | PnPMicrowaveToCounter | PnPStoveToCounter | PnPCounterToStove => {
            let obj = lay.objects[ep.object.unwrap_or(0)].clone();
            let (_, yaw_obj) = env.object_pose(&obj.name);
            let cab_front = lay.single_cab.interior.lo[1] - 0.02;
            let mw_front = lay.microwave.interior.lo[1] - 0.03;
            let (src, dst) = match kind {
                PnPCounterToCab => (Access::Top, Access::Front { front_y: cab_front }),
                PnPCabToCounter => (Access::Front { front_y: cab_front }, Access::Top),
                PnPCounterToMicrowave => (Access::Top, Access::Front { front_y: mw_front }),
                PnPMicrowaveToCounter => (Access::Front { front_y: mw_front }, Access::Top),
                _ => (Access::Top, Access::Top),
            };
            pnp_stages(env, &obj, src, dst, ep.place_at, yaw_obj, &mut out);
        }
        CoffeeSetupMug | CoffeeServeMug => {
            let mug = lay.mug.clone();
            let (_, yaw_obj) = env.object_pose("mug");
            let front = Access::Front { front_y: lay.coffee.holder_top[1] - 0.04 };
            let (src, dst) = if kind == CoffeeSetupMug { (Access::Top, front) } else { (front, Access::Top) };
            pnp_stages(env, &mug, src, dst, ep.place_at, yaw_obj, &mut out);
        }
        OpenSingleDoor | CloseSingleDoor | OpenDoubleDoor | CloseDoubleDoor => {
            let open = matches!(kind, OpenSingleDoor | OpenDoubleDoor);
            let doors = if matches!(kind, OpenSingleDoor | CloseSingleDoor) { &lay.single_cab.doors } else { &lay.double_cab.doors };
            for d in doors {
                let th = env.joint_qpos(&d.joint);
                let h = env.site_pos(&d.handle_site);
                let s = -d.side;
                let v = [h[0] - d.hinge_xy[0], h[1] - d.hinge_xy[1]];
                let (sn, c) = (-s * th).sin_cos();
                let v0 = [c * v[0] - sn * v[1], sn * v[0] + c * v[1]];
                let lv = Lever { joint: d.joint.clone(), axis_xy: d.hinge_xy, v0, z: h[2], s, yaw0: 0.0, turn_approach: true };
                // Overshoot the 90% threshold: a released door settles back a few degrees.
                let goal = if open { 1.0 * d.range } else { -0.05 };
                let (j, r) = (d.joint.clone(), d.range);
                let done: CondFn = if open {
                    Rc::new(move |e: &Env| e.joint_qpos(&j) > 0.965 * r)
                } else {
                    Rc::new(move |e: &Env| e.joint_qpos(&j) < 0.02 * r)
                };
                let (hy, dwr) = (d.hinge_xy[1], math::norm([v0[0], v0[1], 0.0]) + 0.08);
                if !open {
                    // An open door stands between the robot and its handle's outer side: pass in
                    // front of the free edge first.
                    let lv2 = lv.clone();
                    let mut s = mv(
                        Rc::new(move |e: &Env| {
                            let (p, y) = lv2.at(e.joint_qpos(&lv2.joint));
                            let a = lv2.s * e.joint_qpos(&lv2.joint);
                            ([p[0] + 0.1 * a.sin(), hy - dwr - 0.08, p[2] + 0.07], y)
                        }),
                        robot::grip_for_opening(0.028),
                        0.04,
                    );
                    s.freeze = true;
                    out.push(s);
                }
                lever_stages(lv, 0.028, goal, 0.12, done, &mut out);
                // Go round the free edge of the (now open) door before heading to the next one,
                // instead of sweeping through it.
                let mut s = mv(
                    Rc::new(move |e: &Env| {
                        let (p, r) = e.eef_pose();
                        ([p[0], p[1].min(hy - dwr - 0.08), p[2]], robot::hand_yaw(&r))
                    }),
                    OPEN,
                    0.03,
                );
                s.freeze = true;
                out.push(s);
                // Then slide along in front of the cabinet to its centre line at that safe depth.
                let cx = if matches!(kind, OpenSingleDoor | CloseSingleDoor) {
                    lay.single_cab.interior.center()[0]
                } else {
                    lay.double_cab.interior.center()[0]
                };
                let mut s = mv(
                    Rc::new(move |e: &Env| {
                        let (p, _) = e.eef_pose();
                        ([cx, p[1].min(hy - dwr - 0.08), p[2]], 0.0)
                    }),
                    OPEN,
                    0.03,
                );
                s.freeze = true;
                out.push(s);
            }
        }
        OpenDrawer | CloseDrawer => {
            let d = lay.drawers[ep.part].clone();
            let open = kind == OpenDrawer;
            let g_open = robot::grip_for_opening(0.028);
            let hs = d.handle_site.as_str();
            let at = site_offset(hs, [0.0, 0.0, 0.0]);
            let above = site_offset(hs, [0.0, 0.0, 0.07]);
            let pull = site_offset(hs, [0.0, if open { -0.06 } else { 0.06 }, 0.0]);
            let (j, tr) = (d.joint.clone(), d.travel);
            let done: CondFn = if open {
                Rc::new(move |e: &Env| e.joint_qpos(&j) > 0.95 * tr)
            } else {
                Rc::new(move |e: &Env| e.joint_qpos(&j) < 0.015 * tr)
            };
            if approach == Approach::Push && !open {
                // The closed hand in front of the handle, 7 cm above that first so that it comes
                // down in front of the open drawer, not onto it; then it pushes towards a point
                // 8 cm behind the (moving) handle until the drawer is shut, and backs off.
                let front = site_offset(hs, [0.0, -0.10, 0.0]);
                out.push(mv(site_offset(hs, [0.0, -0.10, 0.07]), CLOSE, 0.02));
                out.push(mv(front.clone(), CLOSE, 0.015));
                out.push(until(site_offset(hs, [0.0, 0.08, 0.0]), CLOSE, done, 150));
                out.push(mv(front, CLOSE, 0.02));
                return out;
            }
            match approach {
                Approach::Waypoints | Approach::Push => {
                    out.push(mv(above.clone(), g_open, 0.015));
                    out.push(mv(at.clone(), g_open, 0.006));
                }
                Approach::Funnel => {
                    let hs = d.handle_site.clone();
                    let funnel: TargetFn = Rc::new(move |e: &Env| {
                        let (p, (h, _)) = (e.site_pos(&hs), e.eef_pose());
                        let xy = ((h[0] - p[0]).powi(2) + (h[1] - p[1]).powi(2)).sqrt();
                        ([p[0], p[1], p[2] + (FUNNEL_SLOPE * xy).min(0.07)], 0.0)
                    });
                    out.push(mv(funnel, g_open, 0.006));
                }
            }
            out.push(wait(at.clone(), CLOSE, 8));
            out.push(until(pull, CLOSE, done, 120));
            out.push(wait(at, OPEN, 6));
            out.push(mv(above, OPEN, 0.02));
        }
        TurnOnStove | TurnOffStove => {
            let k = ep.part;
            let joint = format!("stove_knob{k}");
            let g = env.site_pos(&format!("stove_knob{k}_grip"));
            let on = kind == TurnOnStove;
            let goal = if on { 0.8 } else { -0.1 };
            let yaw0 = sym_yaw(env.joint_qpos(&joint), goal);
            let lv = Lever { joint: joint.clone(), axis_xy: [g[0], g[1]], v0: [0.0, 0.0], z: g[2] + 0.008, s: 1.0, yaw0, turn_approach: false };
            let done: CondFn = if on {
                Rc::new(move |e: &Env| e.joint_qpos(&joint) > 0.6)
            } else {
                Rc::new(move |e: &Env| e.joint_qpos(&joint) < 0.1)
            };
            out.push(rise(env, COUNTER_Z + 0.15, 0.0, OPEN));
            lever_stages(lv, 0.022, goal, 0.25, done, &mut out);
        }
        TurnOnSinkFaucet | TurnOffSinkFaucet | TurnSinkSpout => {
            let (joint, axis, r) = if kind == TurnSinkSpout {
                ("sink_spout", lay.sink.spout_axis, 0.11)
            } else {
                ("sink_handle", lay.sink.handle_axis, 0.08)
            };
            let g = env.site_pos(&format!("{joint}_grip"));
            let (goal, done): (f64, CondFn) = match kind {
                TurnOnSinkFaucet => (0.75, Rc::new(|e: &Env| e.joint_qpos("sink_handle") > 0.6)),
                TurnOffSinkFaucet => (-0.08, Rc::new(|e: &Env| e.joint_qpos("sink_handle") < 0.05)),
                _ => {
                    let d = ep.direction;
                    (0.75 * d, Rc::new(move |e: &Env| e.joint_qpos("sink_spout") * d > 0.65))
                }
            };
            let yaw0 = sym_yaw(env.joint_qpos(joint), goal);
            let lv = Lever { joint: joint.into(), axis_xy: axis, v0: [0.0, -r], z: g[2], s: 1.0, yaw0, turn_approach: false };
            out.push(rise(env, g[2] + 0.08, yaw0, OPEN));
            lever_stages(lv, 0.025, goal, 0.15, done, &mut out);
        }
        TurnOnMicrowave | TurnOffMicrowave | CoffeePressButton => {
            // Push with the flat front of the closed fingers (hand x points into the panel).
            let on = kind != TurnOffMicrowave;
            let (site, slot) = match kind {
                TurnOnMicrowave => ("microwave_start_btn", super::env::UD_MICROWAVE_ON),
                TurnOffMicrowave => ("microwave_stop_btn", super::env::UD_MICROWAVE_ON),
                _ => ("coffee_button_btn", super::env::UD_COFFEE_ON),
            };
            let b = env.site_pos(site);
            out.push(mv(fixed([b[0], b[1] - 0.09, b[2]], FRAC_PI_2), CLOSE, 0.01));
            let pressed: CondFn = Rc::new(move |e: &Env| (e.data().userdata()[slot] > 0.5) == on);
            out.push(until(fixed([b[0], b[1] - 0.015 + 0.009, b[2]], FRAC_PI_2), CLOSE, pressed, 40));
            out.push(mv(fixed([b[0], b[1] - 0.14, b[2]], FRAC_PI_2), CLOSE, 0.02));
        }
    }
    out
}

/// Outcome of one expert episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExpertOutcome {
    /// Whether the task succeeded within its horizon.
    pub success: bool,
    /// Control steps taken (up to success or the horizon).
    pub steps: usize,
}

/// Run the scripted expert on `task` for one episode from `seed` in `split`.
pub fn run_expert_episode(task: &str, seed: u64, split: Split) -> Result<ExpertOutcome, SimError> {
    let mut env = Env::new(task, seed, split)?;
    let mut ex = Expert::new(&env, seed);
    // FPV_EXPERT_TRACE=1 prints one line per control step (debugging the scripts).
    let trace = std::env::var_os("FPV_EXPERT_TRACE").is_some();
    if trace {
        eprintln!("{task} seed {seed} {split}: {} (style {})", env.instruction(), env.layout().style);
    }
    loop {
        let a = ex.action(&env);
        if trace {
            let (p, r) = env.eef_pose();
            let (i, n) = ex.progress();
            let tg = ex.current_target(&env);
            eprintln!(
                "t={:3} stage {i}/{n} eef=({:.3},{:.3},{:.3}) yaw={:.2} target={:?} grip={:.3} a={:?}",
                env.t(), p[0], p[1], p[2], robot::hand_yaw(&r), tg.map(|(q, y)| ([(q[0] * 1000.0).round() / 1000.0, (q[1] * 1000.0).round() / 1000.0, (q[2] * 1000.0).round() / 1000.0], (y * 100.0).round() / 100.0)),
                env.proprio().gripper_qpos[0], a
            );
            if let Some(o) = env.target_object() {
                let (p, y) = env.object_pose(&o.name);
                eprintln!("    {} at ({:.3},{:.3},{:.3}) yaw {:.2} h {:.3}", o.name, p[0], p[1], p[2], y, o.height);
            }
            if let Ok(js) = std::env::var("FPV_TRACE_JOINTS") {
                let v: Vec<String> = js.split(',').map(|j| format!("{j}={:.3}", env.joint_qpos(j))).collect();
                eprintln!("    {}", v.join(" "));
            }
            if std::env::var_os("FPV_EXPERT_TRACE_CONTACTS").is_some() {
                let m = env.model();
                for g in ["gripper0_pad0", "gripper0_pad1", "gripper0_palm"] {
                    if let Some(id) = m.name_to_id(MjtObjBase::mjOBJ_GEOM, g) {
                        eprintln!("    {g} at {:?}", env.data().geom_xpos()[id]);
                    }
                }
                eprintln!("    btn {:.4} q={:?} ctrl={:?}", env.joint_qpos("microwave_start"), env.proprio().joint_pos, &env.data().ctrl()[..7]);
                let m = env.model();
                for c in env.data().contact() {
                    let n = |g: i32| {
                        let b = m.geom_bodyid()[g as usize] as usize;
                        format!("{}/{}", m.id_to_name(MjtObjBase::mjOBJ_BODY, b).unwrap_or("?"), m.id_to_name(MjtObjBase::mjOBJ_GEOM, g as usize).unwrap_or("-"))
                    };
                    eprintln!("    contact {} <-> {} dist {:.4}", n(c.geom[0]), n(c.geom[1]), c.dist);
                }
            }
        }
        let r = env.step(&a);
        if r.done {
            return Ok(ExpertOutcome { success: r.success, steps: env.t() });
        }
    }
}
