//! The MuJoCo kitchen simulator: scene generator, robot and controller, the 24 tasks, scripted
//! experts (DESIGN.md section 5). Behind the `sim` cargo feature, except [`spec`]: the camera set
//! and the point and action widths, which `data` and the model need in every build.
//!
//! Typical use (with the `sim` feature):
//! ```ignore
//! use fpvnet::sim::{Env, Split, Expert};
//! let mut env = Env::new("OpenDrawer", 0, Split::Train).unwrap();
//! let mut expert = Expert::new(&env, 0);
//! loop {
//!     let a = expert.action(&env);
//!     if env.step(&a).done { break; }
//! }
//! println!("{}: success {}", env.instruction(), env.succeeded());
//! ```

pub mod spec;
pub use spec::{ACTION_DIM, CAMERA_NAMES, POINT_DIM};

#[cfg(feature = "sim")]
pub use error::{SimError, Split};
#[cfg(feature = "sim")]
pub use env::{Env, Episode, Proprio, SimData, Snapshot, StepResult, CONTROL_HZ, SUBSTEPS};
#[cfg(feature = "sim")]
pub use expert::{run_expert_episode, Expert, ExpertAction, ExpertOutcome};
#[cfg(feature = "sim")]
pub use kitchen::{generate, Kitchen, Layout};
#[cfg(feature = "sim")]
pub use rng::Rng;
#[cfg(feature = "sim")]
pub use tasks::{all_tasks, task_by_name, tasks_in_group, TaskKind, TaskSpec};

#[cfg(feature = "sim")]
pub mod camera;
#[cfg(feature = "sim")]
pub mod env;
#[cfg(feature = "sim")]
mod error;
#[cfg(feature = "sim")]
pub mod expert;
#[cfg(feature = "sim")]
pub mod kitchen;
#[cfg(feature = "sim")]
mod math;
#[cfg(feature = "sim")]
pub mod pointcloud;
#[cfg(feature = "sim")]
pub mod rng;
#[cfg(feature = "sim")]
pub mod robot;
#[cfg(feature = "sim")]
pub mod tasks;
#[cfg(all(test, feature = "sim"))]
mod tests;
