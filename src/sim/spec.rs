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
