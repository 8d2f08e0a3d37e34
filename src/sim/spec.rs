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
