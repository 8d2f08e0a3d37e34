//! The robot: a 7-joint arm with a parallel gripper built from primitives, and the
//! end-effector delta controller (damped least squares on `mj_jacSite`, joint position targets).

use super::math::{self, Mat3};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use std::fmt::Write as _;

/// Number of arm joints.
pub const ARM_DOF: usize = 7;
/// Arm joint names, base to wrist.
pub const ARM_JOINTS: [&str; ARM_DOF] =
    ["robot0_joint1", "robot0_joint2", "robot0_joint3", "robot0_joint4", "robot0_joint5", "robot0_joint6", "robot0_joint7"];
/// Finger joint names (each slides 0..0.05 m away from the centre).
pub const FINGER_JOINTS: [&str; 2] = ["gripper0_finger_l", "gripper0_finger_r"];
/// Largest position change per control step for an action component of 1 (m).
pub const MAX_DPOS: f64 = 0.05;
/// Largest rotation per control step for an action component of 1 (rad).
pub const MAX_DROT: f64 = 0.5;
/// Finger opening (per finger, m) when fully open.
pub const FINGER_OPEN: f64 = 0.05;
/// Finger target when fully closed: past zero so the fingers squeeze what they hold.
pub const FINGER_CLOSED_TARGET: f64 = -0.015;
/// A joint configuration near which the arm starts (hand above the counter front, pointing down).
pub const HOME_SEED: [f64; ARM_DOF] = [0.0, -0.35, 0.0, -1.9, 0.0, -0.9, 0.0];

/// Append the robot's MJCF (pedestal, arm, hand, fingers, eye-in-hand camera) to `x`.
pub fn write_robot(x: &mut String) {
    let [bx, by, bz] = super::spec::ROBOT_BASE_POS;
    let _ = writeln!(x, r#"<geom name="robot0_pedestal" type="cylinder" pos="{bx} {by} {}" size="0.09 {}" rgba="0.3 0.3 0.32 1"/>"#, bz / 2.0, bz / 2.0);
    let _ = writeln!(x, r#"<body name="robot0_base" pos="{bx} {by} {bz}">"#);
    let _ = writeln!(x, r#"<geom class="arm" type="cylinder" pos="0 0 0.05" size="0.08 0.05" rgba="0.3 0.3 0.32 1"/>"#);
    // (pos offset along z, axis, range, capsule length, radius) per link; gravcomp cancels
    // gravity so the position servos track without sag.
    let links: [(f64, &str, (f64, f64), f64, f64); ARM_DOF] = [
        (0.1, "0 0 1", (-2.9, 2.9), 0.2, 0.07),
        (0.25, "1 0 0", (-2.0, 1.3), 0.25, 0.06),
        (0.25, "0 0 1", (-2.9, 2.9), 0.25, 0.055),
        (0.25, "1 0 0", (-2.8, -0.05), 0.25, 0.05),
        (0.25, "0 0 1", (-2.9, 2.9), 0.25, 0.045),
        (0.25, "1 0 0", (-2.2, 2.2), 0.08, 0.04),
        (0.08, "0 0 1", (-3.0, 3.0), 0.02, 0.04),
    ];
    for (i, (dz, axis, (lo, hi), len, r)) in links.iter().enumerate() {
        let _ = writeln!(x, r#"<body name="robot0_link{}" pos="0 0 {dz}" gravcomp="1">"#, i + 1);
        let damping = if i < 4 { 60.0 } else { 20.0 };
        let _ = writeln!(x, r#"<joint name="{}" axis="{axis}" range="{lo} {hi}" class="arm" damping="{damping}"/>"#, ARM_JOINTS[i]);
        if i == 0 {
            let _ = writeln!(x, r#"<geom class="arm" type="cylinder" pos="0 0 0.1" size="{r} 0.1"/>"#);
        } else {
            let _ = writeln!(x, r#"<geom class="arm" type="capsule" fromto="0 0 0 0 0 {len}" size="{r}"/>"#);
        }
    }
    // Hand: palm slab thin along x so buttons can be pushed with the flat front of the fingers.
    let _ = writeln!(x, r#"<body name="gripper0_hand" pos="0 0 0.02" gravcomp="1">"#);
    let _ = writeln!(x, r#"<geom name="gripper0_palm" type="box" pos="0 0 0.03" size="0.015 0.045 0.02" rgba="0.25 0.25 0.28 1" density="600"/>"#);
    let _ = writeln!(x, r#"<site name="robot0_eef" pos="0 0 0.09" size="0.006" rgba="1 0 0 0.5"/>"#);
    let _ = writeln!(x, r#"<camera name="eye_in_hand" pos="0.05 0 0.0" xyaxes="0 1 0 1 0 0" fovy="75"/>"#);
    for (k, sgn) in [(0usize, 1.0f64), (1, -1.0)] {
        let _ = writeln!(x, r#"<body name="gripper0_finger{k}" pos="0 0 0.05" gravcomp="1">"#);
        let _ = writeln!(
            x,
            r#"<joint name="{}" type="slide" axis="0 {sgn} 0" range="0 {FINGER_OPEN}" damping="15" armature="0.01"/>"#,
            FINGER_JOINTS[k]
        );
        let _ = writeln!(x, r#"<geom name="gripper0_pad{k}" class="finger" type="box" pos="0 {:.4} 0.03" size="0.015 0.007 0.03"/>"#, sgn * 0.007);
        let _ = writeln!(x, "</body>");
    }
    let _ = writeln!(x, "</body>");
    for _ in 0..ARM_DOF {
        let _ = writeln!(x, "</body>");
    }
    let _ = writeln!(x, "</body>");
}

/// Append the actuators: one position servo per arm joint and per finger.
pub fn write_actuators(x: &mut String) {
    let _ = writeln!(x, "<actuator>");
    let kp = [2500.0, 2500.0, 2000.0, 2000.0, 800.0, 800.0, 500.0];
    for i in 0..ARM_DOF {
        let _ = writeln!(x, r#"<position name="{}_act" joint="{}" kp="{}" forcerange="-400 400"/>"#, ARM_JOINTS[i], ARM_JOINTS[i], kp[i]);
    }
    for j in FINGER_JOINTS {
        let _ = writeln!(
            x,
            r#"<position name="{j}_act" joint="{j}" kp="1000" ctrlrange="{FINGER_CLOSED_TARGET} {FINGER_OPEN}" forcerange="-40 40"/>"#
        );
    }
    let _ = writeln!(x, "</actuator>");
}

/// Indices the controller needs, resolved once per model.
#[derive(Clone, Debug)]
pub struct RobotIds {
    /// qpos address of each arm joint.
    pub arm_qpos: [usize; ARM_DOF],
    /// dof address of each arm joint.
    pub arm_dof: [usize; ARM_DOF],
    /// Joint limits of the arm.
    pub arm_range: [[f64; 2]; ARM_DOF],
    /// qpos address of each finger joint.
    pub finger_qpos: [usize; 2],
    /// End-effector site id.
    pub eef_site: usize,
    /// Finger pad geom ids.
    pub pad_geoms: [usize; 2],
    /// Actuator index of the first arm servo (the nine servos are contiguous).
    pub act0: usize,
}

impl RobotIds {
    /// Resolve names in `model`; `None` names the first missing element.
    pub fn resolve(model: &MjModel) -> Result<RobotIds, String> {
        let jid = |n: &str| model.name_to_id(MjtObjBase::mjOBJ_JOINT, n).ok_or_else(|| format!("joint {n}"));
        let mut arm_qpos = [0; ARM_DOF];
        let mut arm_dof = [0; ARM_DOF];
        let mut arm_range = [[0.0; 2]; ARM_DOF];
        for i in 0..ARM_DOF {
            let j = jid(ARM_JOINTS[i])?;
            arm_qpos[i] = model.jnt_qposadr()[j] as usize;
            arm_dof[i] = model.jnt_dofadr()[j] as usize;
            arm_range[i] = model.jnt_range()[j];
        }
        let mut finger_qpos = [0; 2];
        for k in 0..2 {
            finger_qpos[k] = model.jnt_qposadr()[jid(FINGER_JOINTS[k])?] as usize;
        }
        let eef_site = model.name_to_id(MjtObjBase::mjOBJ_SITE, "robot0_eef").ok_or("site robot0_eef")?;
        let g = |n: &str| model.name_to_id(MjtObjBase::mjOBJ_GEOM, n).ok_or_else(|| format!("geom {n}"));
        let pad_geoms = [g("gripper0_pad0")?, g("gripper0_pad1")?];
        let act0 = model
            .name_to_id(MjtObjBase::mjOBJ_ACTUATOR, &format!("{}_act", ARM_JOINTS[0]))
            .ok_or("actuator robot0_joint1_act")?;
        Ok(RobotIds { arm_qpos, arm_dof, arm_range, finger_qpos, eef_site, pad_geoms, act0 })
    }
}

/// Current end-effector position and rotation matrix (row-major).
pub fn eef_pose<M: ModelType>(data: &MjData<M>, ids: &RobotIds) -> ([f64; 3], Mat3) {
    (data.site_xpos()[ids.eef_site], data.site_xmat()[ids.eef_site])
}

/// One damped-least-squares step towards (`goal_pos`, `goal_rot`): returns joint targets.
/// A null-space pull towards `posture` keeps the redundant arm away from its limits.
pub fn dls_targets<M: ModelType>(
    data: &MjData<M>,
    ids: &RobotIds,
    goal_pos: [f64; 3],
    goal_rot: &Mat3,
    posture: &[f64; ARM_DOF],
) -> [f64; ARM_DOF] {
    let (pos, rot) = eef_pose(data, ids);
    let ep = math::sub(goal_pos, pos);
    let er = math::mat_to_axis_angle(&math::matmul(goal_rot, &math::transpose(&rot)));
    let e = [ep[0], ep[1], ep[2], er[0], er[1], er[2]];
    let (jacp, jacr) = data.jac_site(true, true, ids.eef_site);
    let nv = jacp.len() / 3;
    // J: 6 x 7 restricted to the arm dofs.
    let mut j = [[0.0f64; ARM_DOF]; 6];
    for r in 0..3 {
        for c in 0..ARM_DOF {
            j[r][c] = jacp[r * nv + ids.arm_dof[c]];
            j[r + 3][c] = jacr[r * nv + ids.arm_dof[c]];
        }
    }
    let lambda2 = 0.02f64 * 0.02;
    // A = J J^T + lambda^2 I; dq = J^T A^-1 e.
    let mut a = vec![0.0; 36];
    for r in 0..6 {
        for c in 0..6 {
            a[r * 6 + c] = (0..ARM_DOF).map(|k| j[r][k] * j[c][k]).sum::<f64>() + if r == c { lambda2 } else { 0.0 };
        }
    }
    let mut q = [0.0; ARM_DOF];
    for i in 0..ARM_DOF {
        q[i] = data.qpos()[ids.arm_qpos[i]];
    }
    let mut y = e.to_vec();
    let mut a_copy = a.clone();
    let mut dq = [0.0; ARM_DOF];
    if math::solve(&mut a_copy, &mut y, 6) {
        for c in 0..ARM_DOF {
            dq[c] = (0..6).map(|r| j[r][c] * y[r]).sum();
        }
    }
    // Null-space posture term: z - J^T A^-1 J z.
    let mut z = [0.0; ARM_DOF];
    for i in 0..ARM_DOF {
        z[i] = 0.05 * (posture[i] - q[i]);
    }
    let mut jz: Vec<f64> = (0..6).map(|r| (0..ARM_DOF).map(|k| j[r][k] * z[k]).sum()).collect();
    let mut a_copy = a;
    if math::solve(&mut a_copy, &mut jz, 6) {
        for c in 0..ARM_DOF {
            dq[c] += z[c] - (0..6).map(|r| j[r][c] * jz[r]).sum::<f64>();
        }
    }
    // Bound the step so a large error never produces a violent jump.
    let m = dq.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if m > 0.25 {
        for v in dq.iter_mut() {
            *v *= 0.25 / m;
        }
    }
    let mut t = [0.0; ARM_DOF];
    for i in 0..ARM_DOF {
        let [lo, hi] = ids.arm_range[i];
        t[i] = (q[i] + dq[i]).clamp(lo + 0.01, hi - 0.01);
    }
    t
}

/// Finger servo target for a gripper command in [-1 (open), +1 (closed)].
pub fn finger_target(g: f64) -> f64 {
    let g = g.clamp(-1.0, 1.0);
    let t = (g + 1.0) / 2.0;
    FINGER_OPEN + t * (FINGER_CLOSED_TARGET - FINGER_OPEN)
}

/// Gripper command that yields a per-finger opening of `q` metres (inverse of [`finger_target`]).
pub fn grip_for_opening(q: f64) -> f64 {
    let t = (q - FINGER_OPEN) / (FINGER_CLOSED_TARGET - FINGER_OPEN);
    (2.0 * t - 1.0).clamp(-1.0, 1.0)
}

/// Top-down hand orientation with yaw `psi`: hand z points down, hand x = (cos psi, sin psi, 0).
pub fn top_down(psi: f64) -> Mat3 {
    let (s, c) = psi.sin_cos();
    // Columns are the hand axes in world coordinates: x = (c, s, 0), y = (s, -c, 0), z = (0, 0, -1).
    [c, s, 0.0, s, -c, 0.0, 0.0, 0.0, -1.0]
}

/// Yaw of a top-down hand orientation (angle of the hand x axis in the world xy plane).
pub fn hand_yaw(rot: &Mat3) -> f64 {
    rot[3].atan2(rot[0])
}
