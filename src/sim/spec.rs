//! What the kitchen hands the rest of the library, compiled with or without the `sim` feature:
//! the camera set, the width of a stored point and of an action. `data` and everything after it
//! read these from here (the layering runs `sim -> data -> model`), so a build without MuJoCo still
//! knows the observation's shape.

/// Camera names of the kitchen, in the order they are stored and fed to the policy.
pub const CAMERA_NAMES: [&str; 3] = ["left_agentview", "right_agentview", "eye_in_hand"];

/// Width of one action: delta position (3), delta axis-angle (3), gripper (1).
pub const ACTION_DIM: usize = 7;

/// Channels per point of a stored point cloud: xyz in the robot base frame, then rgb in [0, 1].
pub const POINT_DIM: usize = 6;

/// Where the robot base (the frame of the stored point clouds) stands in the world, unrotated:
/// a point `p` of a cloud is at world `p + ROBOT_BASE_POS`. Proprioception is in world
/// coordinates, so the hand is at `eef_pos - ROBOT_BASE_POS` in a cloud's frame.
pub const ROBOT_BASE_POS: [f64; 3] = [0.0, -0.2, 0.8];

/// How the expert approaches a part it grasps (`fpv collect --expert-approach`; Drawer tasks only
/// so far, every other task always uses waypoints). Here, not in `sim::expert`, because demo files
/// (`data::ExpertRecord`) and study plans name it in every build.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Approach {
    /// A waypoint above the part, then straight down once within its tolerance: the command
    /// jumps at that switch, so what the expert does 2 cm from the waypoint depends on a hidden
    /// stage (the demos before 2026-12-16 evening).
    #[default]
    Waypoints,
    /// One stage whose target is the part raised by `sim::expert::FUNNEL_SLOPE` times the hand's horizontal
    /// distance from it (at most the waypoint height): the command is one continuous function of
    /// the hand's position, so a hand a few cm off sideways stays above the part and is led in,
    /// rather than descending beside it.
    Funnel,
    /// CloseDrawer only (every other task as [`Approach::Waypoints`]): no grasp. The closed hand
    /// goes to a point 10 cm in front of the handle at its height (by way of a point 7 cm above
    /// that) and pushes the drawer home. A hand a few cm off the handle in any direction still
    /// meets the drawer front, where the grasp needs the fingers around the 18 mm bar within 6 mm.
    Push,
}

impl Approach {
    /// The names `fpv collect --expert-approach` takes, in declaration order.
    pub const NAMES: [&'static str; 3] = ["waypoints", "funnel", "push"];

    /// The approach of a name in [`Approach::NAMES`].
    pub fn parse(s: &str) -> anyhow::Result<Approach> {
        match s {
            "waypoints" => Ok(Approach::Waypoints),
            "funnel" => Ok(Approach::Funnel),
            "push" => Ok(Approach::Push),
            _ => anyhow::bail!("expected one of {:?}, found {s:?}", Approach::NAMES),
        }
    }

    /// Its name in [`Approach::NAMES`].
    pub fn name(self) -> &'static str {
        match self {
            Approach::Waypoints => "waypoints",
            Approach::Funnel => "funnel",
            Approach::Push => "push",
        }
    }
}
