//! The MuJoCo kitchen simulator: scene generator, robot and controller, the 24 tasks, scripted
//! experts (DESIGN.md section 5). Behind the `sim` cargo feature.
//!
//! Typical use:
//! ```no_run
//! use fpvnet::sim::{Env, Split, Expert};
//! let mut env = Env::new("OpenDrawer", 0, Split::Train).unwrap();
//! let mut expert = Expert::new(&env, 0);
//! loop {
//!     let a = expert.action(&env);
//!     if env.step(&a).done { break; }
//! }
//! println!("{}: success {}", env.instruction(), env.succeeded());
//! ```

pub mod camera;
pub mod env;
mod error;
pub mod expert;
pub mod kitchen;
mod math;
pub mod pointcloud;
pub mod rng;
pub mod robot;
pub mod tasks;
#[cfg(test)]
mod tests;

pub use error::{SimError, Split};
pub use env::{Env, Episode, Proprio, SimData, StepResult, CONTROL_HZ, SUBSTEPS};
pub use expert::{run_expert_episode, Expert, ExpertAction, ExpertOutcome};
pub use kitchen::{generate, Kitchen, Layout};
pub use rng::Rng;
pub use tasks::{all_tasks, task_by_name, tasks_in_group, TaskKind, TaskSpec};
