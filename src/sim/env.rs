//! `Env`: one episode of one task in one generated kitchen. Steps 7-D end-effector delta actions
//! at 20 Hz over 500 Hz physics and evaluates the task's success predicate.

use super::kitchen::{self, Aabb, Kitchen, Layout, ObjectInfo, COUNTER_Z};
use super::math::{self, Mat3};
use super::rng::Rng;
use super::robot::{self, RobotIds, ARM_DOF};
use super::tasks::{self, TaskKind, TaskSpec};
use super::{SimError, Split};
use mujoco_rs::prelude::*;

/// MuJoCo data owning its model, as held by [`Env`].
pub type SimData = MjData<Box<MjModel>>;

/// Physics substeps per control step (500 Hz / 20 Hz).
pub const SUBSTEPS: usize = 25;
/// Control rate (Hz).
pub const CONTROL_HZ: f64 = 20.0;
/// Controller re-linearisations per control step (every 5 substeps).
const IK_EVERY: usize = 5;
/// userdata slot of the latched coffee machine state.
pub const UD_COFFEE_ON: usize = 0;
/// userdata slot of the latched microwave state.
pub const UD_MICROWAVE_ON: usize = 1;
/// State components saved by [`Env::state`] (everything MuJoCo integrates, incl. userdata).
pub const STATE_SPEC: u32 = MjtState::mjSTATE_INTEGRATION as u32;

/// Result of one control step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepResult {
    /// The task's success predicate holds after this step.
    pub success: bool,
    /// The episode is over (success or horizon reached).
    pub done: bool,
}

/// Proprioception, robomimic naming.
#[derive(Clone, Debug, PartialEq)]
pub struct Proprio {
    /// End-effector position (world frame, m).
    pub eef_pos: [f64; 3],
    /// End-effector orientation (w, x, y, z).
    pub eef_quat: [f64; 4],
    /// Finger joint positions (m from the centre each).
    pub gripper_qpos: [f64; 2],
    /// Arm joint positions (rad).
    pub joint_pos: Vec<f64>,
}

/// Per-episode choices made at reset (which object, which burner, ...).
#[derive(Clone, Debug)]
pub struct Episode {
    /// Index of the manipulated object in `layout.objects` (or usize::MAX for the mug / none).
    pub object: Option<usize>,
    /// Index of the fixture part involved (drawer, burner/knob, door set), when relevant.
    pub part: usize,
    /// +1 / -1 for direction-dependent tasks (spout left = -1, right = +1).
    pub direction: f64,
    /// Target region for pick-and-place.
    pub region: Option<Aabb>,
    /// Where the expert should put the object down (bottom centre).
    pub place_at: [f64; 3],
}

/// A saved point of an episode ([`Env::snapshot`]).
#[derive(Clone, Debug)]
pub struct Snapshot {
    state: Vec<f64>,
    t: usize,
    success_latched: bool,
}

/// One episode of a task.
pub struct Env {
    spec: &'static TaskSpec,
    seed: u64,
    split: Split,
    kitchen: Kitchen,
    data: SimData,
    ids: RobotIds,
    episode: Episode,
    instruction: String,
    t: usize,
    posture: [f64; ARM_DOF],
    success_latched: bool,
    /// [`Env::new_shifted`]'s rotation of the named part.
    part_shift: usize,
}

fn jnt(model: &MjModel, name: &str) -> Result<usize, SimError> {
    model
        .name_to_id(MjtObjBase::mjOBJ_JOINT, name)
        .ok_or_else(|| SimError::Model(format!("generated kitchen lacks joint '{name}'")))
}

impl Env {
    /// Build the kitchen for `seed`/`split`, compile it, and reset `task` with randomised initial state.
    pub fn new(task: &str, seed: u64, split: Split) -> Result<Env, SimError> {
        Env::new_shifted(task, seed, split, 0)
    }

    /// [`Env::new`], with the part the instruction names rotated by `part_shift` among the
    /// task's choices: the drawer (left/right) of OpenDrawer and CloseDrawer, the burner of
    /// TurnOnStove and TurnOffStove, the direction of TurnSinkSpout; other tasks ignore it. The
    /// kitchen is the same, so demos collected with shifts 0 and 1 of one seed show the same
    /// scene with different instructions (`fpv collect --part-shift`); 0 is [`Env::new`].
    pub fn new_shifted(task: &str, seed: u64, split: Split, part_shift: usize) -> Result<Env, SimError> {
        Env::new_with_appearance(task, seed, split, part_shift, split)
    }

    /// [`Env::new_shifted`] in the kitchen of [`kitchen::generate_with_appearance`]: `split`'s
    /// layout in `appearance`'s colours and object sizes (a diagnostic, `fpv eval --appearance`).
    /// The robot's home pose and the task's draws (which part, which object) depend on the seed and
    /// the task only, as in `split`'s own kitchen.
    pub fn new_with_appearance(task: &str, seed: u64, split: Split, part_shift: usize, appearance: Split) -> Result<Env, SimError> {
        let spec = tasks::task_by_name(task)?;
        let kitchen = kitchen::generate_with_appearance(seed, split, appearance);
        let model = MjModel::from_xml_string(&kitchen.mjcf).map_err(|e| SimError::Model(e.to_string()))?;
        let data = MjData::new(Box::new(model));
        let ids = RobotIds::resolve(data.model()).map_err(|n| SimError::Model(format!("robot lacks {n}")))?;
        let mut env = Env {
            spec,
            seed,
            split,
            kitchen,
            data,
            ids,
            episode: Episode { object: None, part: 0, direction: 1.0, region: None, place_at: [0.0; 3] },
            instruction: String::new(),
            t: 0,
            posture: robot::HOME_SEED,
            success_latched: false,
            part_shift,
        };
        env.reset()?;
        Ok(env)
    }

    fn reset(&mut self) -> Result<(), SimError> {
        let mut rng = Rng::derive(self.seed, 0x7461_736B ^ (self.spec.kind as u64) << 8);
        self.data.reset();
        // Home: hand above the counter front, pointing down, small random offset.
        let home = [rng.range(-0.03, 0.03), rng.range(0.05, 0.1), rng.range(1.10, 1.15)];
        self.set_arm_ik(home, &robot::top_down(0.0))?;
        let q = self.arm_q();
        self.posture = q;
        self.init_task(&mut rng)?;
        self.data.forward();
        // Servos hold the start configuration; fingers open.
        let act0 = self.ids.act0;
        {
            let ctrl = self.data.ctrl_mut();
            for i in 0..ARM_DOF {
                ctrl[act0 + i] = q[i];
            }
            ctrl[act0 + ARM_DOF] = robot::FINGER_OPEN;
            ctrl[act0 + ARM_DOF + 1] = robot::FINGER_OPEN;
        }
        for k in 0..2 {
            let a = self.ids.finger_qpos[k];
            self.data.qpos_mut()[a] = robot::FINGER_OPEN;
        }
        // Let objects settle onto their supports before the first observation.
        for _ in 0..100 {
            self.substep();
        }
        self.t = 0;
        self.success_latched = false;
        Ok(())
    }

    /// Kinematic IK (no dynamics) used only to place the arm at reset.
    fn set_arm_ik(&mut self, pos: [f64; 3], rot: &Mat3) -> Result<(), SimError> {
        for i in 0..ARM_DOF {
            let a = self.ids.arm_qpos[i];
            self.data.qpos_mut()[a] = robot::HOME_SEED[i];
        }
        for _ in 0..200 {
            self.data.forward();
            let t = robot::dls_targets(&self.data, &self.ids, pos, rot, &robot::HOME_SEED);
            for i in 0..ARM_DOF {
                let a = self.ids.arm_qpos[i];
                self.data.qpos_mut()[a] = t[i];
            }
        }
        self.data.forward();
        let (p, _) = robot::eef_pose(&self.data, &self.ids);
        if math::norm(math::sub(p, pos)) > 0.01 {
            return Err(SimError::Model(format!("home pose {pos:?} unreachable (got {p:?})")));
        }
        Ok(())
    }

    fn arm_q(&self) -> [f64; ARM_DOF] {
        let mut q = [0.0; ARM_DOF];
        for i in 0..ARM_DOF {
            q[i] = self.data.qpos()[self.ids.arm_qpos[i]];
        }
        q
    }

    /// qpos value of joint `name` (0 when missing, which the generator never produces).
    pub fn joint_qpos(&self, name: &str) -> f64 {
        match jnt(self.data.model(), name) {
            Ok(j) => self.data.qpos()[self.data.model().jnt_qposadr()[j] as usize],
            Err(_) => 0.0,
        }
    }

    fn set_joint(&mut self, name: &str, v: f64) -> Result<(), SimError> {
        let j = jnt(self.data.model(), name)?;
        let a = self.data.model().jnt_qposadr()[j] as usize;
        self.data.qpos_mut()[a] = v;
        Ok(())
    }

    /// Place a free object's bottom centre at `p` with yaw `yaw`.
    fn place_object(&mut self, name: &str, p: [f64; 3], yaw: f64) -> Result<(), SimError> {
        let j = jnt(self.data.model(), &format!("{name}_joint"))?;
        let a = self.data.model().jnt_qposadr()[j] as usize;
        let q = math::yaw_quat(yaw);
        let qp = self.data.qpos_mut();
        qp[a..a + 3].copy_from_slice(&[p[0], p[1], p[2] + 0.002]);
        qp[a + 3..a + 7].copy_from_slice(&q);
        Ok(())
    }

    /// World position of a site.
    pub fn site_pos(&self, name: &str) -> [f64; 3] {
        match self.data.model().name_to_id(MjtObjBase::mjOBJ_SITE, name) {
            Some(id) => self.data.site_xpos()[id],
            None => [0.0; 3],
        }
    }

    /// Bottom-centre position and yaw of a free object (body origin).
    pub fn object_pose(&self, name: &str) -> ([f64; 3], f64) {
        match self.data.model().name_to_id(MjtObjBase::mjOBJ_BODY, name) {
            Some(id) => (self.data.xpos()[id], math::quat_yaw(self.data.xquat()[id])),
            None => ([0.0; 3], 0.0),
        }
    }

    /// Whether a finger pad touches any geom of body `name`.
    pub fn in_gripper(&self, name: &str) -> bool {
        let Some(bid) = self.data.model().name_to_id(MjtObjBase::mjOBJ_BODY, name) else { return false };
        let gb = self.data.model().geom_bodyid();
        self.data.contact().iter().any(|c| {
            let (g1, g2) = (c.geom[0] as usize, c.geom[1] as usize);
            let pad = |g: usize| self.ids.pad_geoms.contains(&g);
            (pad(g1) && gb[g2] as usize == bid) || (pad(g2) && gb[g1] as usize == bid)
        })
    }

    fn free_counter_x(rng: &mut Rng, taken: &mut Vec<f64>, lo: f64, hi: f64) -> f64 {
        for _ in 0..200 {
            let x = rng.range(lo, hi);
            if taken.iter().all(|t| (t - x).abs() > 0.15) {
                taken.push(x);
                return x;
            }
        }
        let x = rng.range(lo, hi);
        taken.push(x);
        x
    }

    /// Which of `n` parts the instruction names: the scene seed's draw, rotated by `part_shift`.
    fn named_part(&self, rng: &mut Rng, n: usize) -> usize {
        (rng.below(n) + self.part_shift) % n
    }

    fn init_task(&mut self, rng: &mut Rng) -> Result<(), SimError> {
        use TaskKind::*;
        let lay = self.kitchen.layout.clone();
        let obj = lay.objects[0].clone();
        let yaw = rng.range(-0.3, 0.3);
        let mut taken: Vec<f64> = Vec::new();
        let mut ep = Episode { object: None, part: 0, direction: 1.0, region: None, place_at: [0.0; 3] };
        let near = |rng: &mut Rng, x: f64| (x + rng.range(-0.1, 0.1)).clamp(-0.55, 0.55);
        let single = &lay.single_cab;
        let kind = self.spec.kind;
        // Doors of the single cabinet start open for cabinet pick-and-place (RoboCasa does too).
        let open_single = matches!(kind, PnPCounterToCab | PnPCabToCounter);
        let open_mw = matches!(kind, PnPCounterToMicrowave | PnPMicrowaveToCounter);
        if open_single {
            let d = &single.doors[0];
            self.set_joint(&d.joint.clone(), rng.range(0.93, 0.98) * d.range)?;
        }
        if open_mw {
            self.set_joint(&lay.microwave.door.joint.clone(), rng.range(0.88, 0.95) * lay.microwave.door.range)?;
        }
        let cab_x = single.interior.center()[0];
        let mw_x = lay.microwave.interior.center()[0];
        // Keep counter objects clear of the swept area of an open microwave door.
        if open_mw {
            taken.push(lay.microwave.door.hinge_xy[0] - 0.05 * lay.microwave.door.side);
        }
        let sink_c = lay.sink.basin.center();
        let instr;
        match kind {
            PnPCounterToCab | PnPCounterToSink | PnPCounterToMicrowave | PnPCounterToStove => {
                let (fx, region, place) = match kind {
                    PnPCounterToCab => (cab_x, single.interior, [cab_x + rng.range(-0.04, 0.04), 0.47, single.interior.lo[2]]),
                    PnPCounterToSink => {
                        let r = lay.sink.basin;
                        (sink_c[0], r, [sink_c[0] + rng.range(-0.05, 0.05), 0.31, r.lo[2] + 0.01])
                    }
                    PnPCounterToMicrowave => {
                        let r = lay.microwave.interior;
                        (mw_x, r, [mw_x + rng.range(-0.03, 0.03), 0.42, r.lo[2] + 0.01])
                    }
                    _ => {
                        let b = lay.stove.burners[1 + rng.below(2)];
                        (b[0], lay.stove.top, [b[0], b[1], b[2]])
                    }
                };
                // Keep distractors off the approach path to the destination as well.
                taken.push(fx);
                let ox = { let v = near(rng, fx); taken.push(v); v };
                self.place_object(&obj.name, [ox, rng.range(0.09, 0.13), COUNTER_Z], yaw)?;
                ep.object = Some(0);
                ep.region = Some(region);
                ep.place_at = place;
                let dest = match kind {
                    PnPCounterToCab => "the cabinet",
                    PnPCounterToSink => "the sink",
                    PnPCounterToMicrowave => "the microwave",
                    _ => "the stove",
                };
                instr = format!("pick the {} from the counter and place it in {dest}", obj.description());
                let instr2 = if kind == PnPCounterToStove { instr.replace("in the stove", "on the stove") } else { instr.clone() };
                self.instruction = instr2;
            }
            PnPCabToCounter | PnPSinkToCounter | PnPMicrowaveToCounter | PnPStoveToCounter => {
                let (src, from) = match kind {
                    PnPCabToCounter => ([cab_x + rng.range(-0.04, 0.04), rng.range(0.44, 0.5), single.interior.lo[2]], "the cabinet"),
                    PnPSinkToCounter => ([sink_c[0] + rng.range(-0.06, 0.06), rng.range(0.29, 0.33), lay.sink.basin.lo[2] + 0.01], "the sink"),
                    PnPMicrowaveToCounter => ([mw_x + rng.range(-0.03, 0.03), rng.range(0.4, 0.45), lay.microwave.interior.lo[2] + 0.01], "the microwave"),
                    _ => {
                        let b = lay.stove.burners[1 + rng.below(2)];
                        ([b[0], b[1], b[2]], "the stove")
                    }
                };
                taken.push(src[0]);
                self.place_object(&obj.name, src, yaw)?;
                let tx = { let v = near(rng, src[0]); taken.push(v); v };
                ep.object = Some(0);
                ep.region = Some(lay.counter);
                ep.place_at = [tx, 0.12, COUNTER_Z];
                instr = format!("pick the {} from {from} and place it on the counter", obj.description());
                self.instruction = instr;
            }
            OpenSingleDoor | CloseSingleDoor | OpenDoubleDoor | CloseDoubleDoor => {
                let double = matches!(kind, OpenDoubleDoor | CloseDoubleDoor);
                let open = matches!(kind, OpenSingleDoor | OpenDoubleDoor);
                let doors = if double { &lay.double_cab.doors } else { &single.doors };
                for d in doors {
                    let v = if open { rng.range(0.0, 0.03) } else { rng.range(0.6, 0.9) } * d.range;
                    self.set_joint(&d.joint.clone(), v)?;
                }
                let verb = if open { "open" } else { "close" };
                self.instruction =
                    if double { format!("{verb} the cabinet doors") } else { format!("{verb} the cabinet door") };
            }
            OpenDrawer | CloseDrawer => {
                let k = self.named_part(rng, lay.drawers.len());
                ep.part = k;
                let d = &lay.drawers[k];
                let open = kind == OpenDrawer;
                let v = if open { rng.range(0.0, 0.02) } else { rng.range(0.6, 0.95) * d.travel };
                self.set_joint(&d.joint.clone(), v)?;
                let verb = if open { "open" } else { "close" };
                self.instruction = format!("{verb} the {} drawer", d.side_name);
            }
            TurnOnStove | TurnOffStove => {
                let k = self.named_part(rng, 4);
                ep.part = k;
                let on = kind == TurnOnStove;
                for i in 0..4 {
                    // Other knobs get random states so the named burner matters.
                    let v = if i == k {
                        if on { rng.range(-0.05, 0.05) } else { rng.range(0.7, 1.1) }
                    } else if rng.below(3) == 0 {
                        rng.range(0.7, 1.1)
                    } else {
                        0.0
                    };
                    self.set_joint(&format!("stove_knob{i}"), v)?;
                }
                let verb = if on { "turn on" } else { "turn off" };
                self.instruction = format!("{verb} the {} burner of the stove", lay.stove.burner_names[k]);
            }
            TurnOnSinkFaucet | TurnOffSinkFaucet => {
                let on = kind == TurnOnSinkFaucet;
                self.set_joint("sink_handle", if on { rng.range(-0.05, 0.05) } else { rng.range(0.7, 1.0) })?;
                self.set_joint("sink_spout", rng.range(-0.2, 0.2))?;
                self.instruction = if on { "turn on the sink faucet".into() } else { "turn off the sink faucet".into() };
            }
            TurnSinkSpout => {
                ep.direction = if self.named_part(rng, 2) == 0 { -1.0 } else { 1.0 };
                self.set_joint("sink_spout", rng.range(-0.15, 0.15))?;
                let dir = if ep.direction < 0.0 { "left" } else { "right" };
                self.instruction = format!("turn the sink spout to the {dir}");
            }
            CoffeePressButton => {
                let h = lay.coffee.holder_top;
                self.place_object("mug", [h[0], h[1], h[2]], rng.range(-0.3, 0.3))?;
                self.instruction = "press the button on the coffee machine to serve coffee".into();
            }
            TurnOnMicrowave | TurnOffMicrowave => {
                let on = kind == TurnOnMicrowave;
                self.data.userdata_mut()[UD_MICROWAVE_ON] = if on { 0.0 } else { 1.0 };
                self.instruction = if on { "press the start button on the microwave".into() } else { "press the stop button on the microwave".into() };
            }
            CoffeeSetupMug => {
                let cx = lay.coffee.holder_top[0];
                let mx = { let v = near(rng, cx); taken.push(v); v };
                self.place_object("mug", [mx, rng.range(0.09, 0.13), COUNTER_Z], rng.range(-0.3, 0.3))?;
                ep.place_at = lay.coffee.holder_top;
                self.instruction = "pick the mug from the counter and place it under the coffee machine dispenser".into();
            }
            CoffeeServeMug => {
                let h = lay.coffee.holder_top;
                taken.push(h[0]);
                self.place_object("mug", [h[0], h[1], h[2]], rng.range(-0.3, 0.3))?;
                let tx = { let v = near(rng, h[0]); taken.push(v); v };
                ep.place_at = [tx, 0.12, COUNTER_Z];
                ep.region = Some(lay.counter);
                self.instruction = "pick the mug from under the coffee machine dispenser and place it on the counter".into();
            }
        }
        // Distractors on the counter strip, away from the manipulated things.
        let first = if ep.object.is_some() { 1 } else { 0 };
        let mug_used = matches!(kind, CoffeePressButton | CoffeeSetupMug | CoffeeServeMug);
        let mut names: Vec<String> = lay.objects[first..].iter().map(|o| o.name.clone()).collect();
        if !mug_used {
            names.push("mug".into());
        }
        for n in names {
            let x = Self::free_counter_x(rng, &mut taken, -0.72, 0.72);
            self.place_object(&n, [x, rng.range(0.08, 0.14), COUNTER_Z], rng.range(-0.3, 0.3))?;
        }
        self.episode = ep;
        Ok(())
    }

    /// One physics substep plus the latching of push-button appliance states.
    fn substep(&mut self) {
        self.data.step();
        let start = self.joint_qpos("microwave_start");
        let stop = self.joint_qpos("microwave_stop");
        let coffee = self.joint_qpos("coffee_button");
        let ud = self.data.userdata_mut();
        if start > tasks::BUTTON_PRESSED {
            ud[UD_MICROWAVE_ON] = 1.0;
        }
        if stop > tasks::BUTTON_PRESSED {
            ud[UD_MICROWAVE_ON] = 0.0;
        }
        if coffee > tasks::BUTTON_PRESSED {
            ud[UD_COFFEE_ON] = 1.0;
        }
    }

    /// Apply one 7-D action (each component clipped to [-1, 1]) for one control step (25 substeps).
    /// Non-finite components count as 0.
    pub fn step(&mut self, action: &[f32; 7]) -> StepResult {
        let a: Vec<f64> = action.iter().map(|v| if v.is_finite() { (*v as f64).clamp(-1.0, 1.0) } else { 0.0 }).collect();
        let (pos, rot) = robot::eef_pose(&self.data, &self.ids);
        let goal_pos = math::add(pos, [a[0] * robot::MAX_DPOS, a[1] * robot::MAX_DPOS, a[2] * robot::MAX_DPOS]);
        let drot = math::axis_angle_to_mat([a[3] * robot::MAX_DROT, a[4] * robot::MAX_DROT, a[5] * robot::MAX_DROT]);
        let goal_rot = math::matmul(&drot, &rot);
        let ft = robot::finger_target(a[6]);
        let act0 = self.ids.act0;
        for s in 0..SUBSTEPS {
            if s % IK_EVERY == 0 {
                let t = robot::dls_targets(&self.data, &self.ids, goal_pos, &goal_rot, &self.posture);
                let ctrl = self.data.ctrl_mut();
                ctrl[act0..act0 + ARM_DOF].copy_from_slice(&t);
                ctrl[act0 + ARM_DOF] = ft;
                ctrl[act0 + ARM_DOF + 1] = ft;
            }
            self.substep();
        }
        self.t += 1;
        let success = self.check_success();
        if success {
            self.success_latched = true;
        }
        StepResult { success, done: success || self.t >= self.spec.horizon }
    }

    /// Whether the task's success predicate holds in the current state.
    pub fn check_success(&self) -> bool {
        use TaskKind::*;
        let lay = &self.kitchen.layout;
        let frac = |j: &str, range: f64| self.joint_qpos(j) / range;
        match self.spec.kind {
            PnPCounterToCab | PnPCabToCounter | PnPCounterToSink | PnPSinkToCounter | PnPCounterToMicrowave
            | PnPMicrowaveToCounter | PnPStoveToCounter | PnPCounterToStove => {
                let o = &lay.objects[self.episode.object.unwrap_or(0)];
                let (p, _) = self.object_pose(&o.name);
                let c = [p[0], p[1], p[2] + 0.5 * o.height.min(0.06)];
                self.episode.region.map(|r| r.contains(c)).unwrap_or(false) && !self.in_gripper(&o.name)
            }
            OpenSingleDoor | OpenDoubleDoor | CloseSingleDoor | CloseDoubleDoor => {
                let doors = if matches!(self.spec.kind, OpenSingleDoor | CloseSingleDoor) {
                    &lay.single_cab.doors
                } else {
                    &lay.double_cab.doors
                };
                let open = matches!(self.spec.kind, OpenSingleDoor | OpenDoubleDoor);
                doors.iter().all(|d| {
                    let f = frac(&d.joint, d.range);
                    if open { f > tasks::OPEN_FRAC } else { f < tasks::CLOSED_FRAC }
                })
            }
            OpenDrawer | CloseDrawer => {
                let d = &lay.drawers[self.episode.part];
                let f = frac(&d.joint, d.travel);
                if self.spec.kind == OpenDrawer { f > tasks::OPEN_FRAC } else { f < tasks::CLOSED_FRAC }
            }
            TurnOnStove => self.joint_qpos(&format!("stove_knob{}", self.episode.part)) > tasks::KNOB_ON,
            TurnOffStove => self.joint_qpos(&format!("stove_knob{}", self.episode.part)) < tasks::KNOB_ON,
            TurnOnSinkFaucet => self.joint_qpos("sink_handle") > tasks::FAUCET_ON,
            TurnOffSinkFaucet => self.joint_qpos("sink_handle") < tasks::FAUCET_OFF,
            TurnSinkSpout => self.joint_qpos("sink_spout") * self.episode.direction > tasks::SPOUT_TURNED,
            CoffeePressButton => self.data.userdata()[UD_COFFEE_ON] > 0.5,
            TurnOnMicrowave | TurnOffMicrowave => {
                let on = self.data.userdata()[UD_MICROWAVE_ON] > 0.5;
                let btn = if self.spec.kind == TurnOnMicrowave { "microwave_start_btn" } else { "microwave_stop_btn" };
                // RoboCasa also requires the gripper to have let go of the button.
                let far = math::norm(math::sub(self.proprio().eef_pos, self.site_pos(btn))) > 0.08;
                (on == (self.spec.kind == TurnOnMicrowave)) && far
            }
            CoffeeSetupMug => {
                let (p, _) = self.object_pose("mug");
                let h = lay.coffee.holder_top;
                let dxy = ((p[0] - h[0]).powi(2) + (p[1] - h[1]).powi(2)).sqrt();
                dxy < 0.03 && (p[2] - h[2]).abs() < 0.015 && !self.in_gripper("mug")
            }
            CoffeeServeMug => {
                let (p, _) = self.object_pose("mug");
                let c = [p[0], p[1], p[2] + 0.03];
                lay.counter.contains(c) && !self.in_gripper("mug")
            }
        }
    }

    /// Language instruction of this episode.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// Proprioception (end-effector pose, fingers, arm joints).
    pub fn proprio(&self) -> Proprio {
        let (p, r) = robot::eef_pose(&self.data, &self.ids);
        Proprio {
            eef_pos: p,
            eef_quat: math::mat_to_quat(&r),
            gripper_qpos: [self.data.qpos()[self.ids.finger_qpos[0]], self.data.qpos()[self.ids.finger_qpos[1]]],
            joint_pos: self.arm_q().to_vec(),
        }
    }

    /// Full MuJoCo state (mjSTATE_INTEGRATION, includes latched appliance states) for replay.
    pub fn state(&self) -> Vec<f64> {
        self.data.state(STATE_SPEC).into_vec()
    }

    /// Restore a state from [`Env::state`]; the length must match this model's state size.
    pub fn set_state(&mut self, state: &[f64]) -> Result<(), SimError> {
        let n = self.data.model().state_size(STATE_SPEC);
        if state.len() != n {
            return Err(SimError::State { expected: n, found: state.len() });
        }
        self.data.set_state(state, STATE_SPEC).map_err(|e| SimError::Model(e.to_string()))?;
        self.data.forward();
        Ok(())
    }

    /// Everything that [`Env::step`] changes: the MuJoCo state, the step count and the latched
    /// success. [`Env::restore`] returns to it (e.g. after looking ahead with the expert).
    pub fn snapshot(&self) -> Snapshot {
        Snapshot { state: self.state(), t: self.t, success_latched: self.success_latched }
    }

    /// Returns to a [`Env::snapshot`] of this episode.
    pub fn restore(&mut self, snap: &Snapshot) -> Result<(), SimError> {
        self.set_state(&snap.state)?;
        self.t = snap.t;
        self.success_latched = snap.success_latched;
        Ok(())
    }

    /// The generated MJCF of this kitchen.
    pub fn mjcf(&self) -> &str {
        &self.kitchen.mjcf
    }

    /// The kitchen layout (fixture positions, objects).
    pub fn layout(&self) -> &Layout {
        &self.kitchen.layout
    }

    /// Per-episode choices (manipulated object, part, direction, target region).
    pub fn episode(&self) -> &Episode {
        &self.episode
    }

    /// The manipulated object's description, when the task has one.
    pub fn target_object(&self) -> Option<&ObjectInfo> {
        self.episode.object.map(|i| &self.kitchen.layout.objects[i])
    }

    /// The task being run.
    pub fn spec(&self) -> &'static TaskSpec {
        self.spec
    }

    /// The seed this episode was built from.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The split this kitchen was drawn from.
    pub fn split(&self) -> Split {
        self.split
    }

    /// Control steps taken so far.
    pub fn t(&self) -> usize {
        self.t
    }

    /// Whether success has held at any step of this episode.
    pub fn succeeded(&self) -> bool {
        self.success_latched
    }

    /// The compiled MuJoCo model (for rendering).
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The MuJoCo data (for rendering and observations).
    pub fn data(&self) -> &SimData {
        &self.data
    }

    /// Mutable MuJoCo data: the renderer's `sync_data` needs it. Changing the state here
    /// bypasses the controller; call `forward()` after edits.
    pub fn data_mut(&mut self) -> &mut SimData {
        &mut self.data
    }

    /// End-effector position and rotation matrix (row-major).
    pub fn eef_pose(&self) -> ([f64; 3], [f64; 9]) {
        robot::eef_pose(&self.data, &self.ids)
    }
}
