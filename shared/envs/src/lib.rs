//! The four Safety-Gym tasks of the DVAC paper on real MuJoCo (through mujoco-rs).
//!
//! This crate owns the tasks' MJCF models, their layouts, reward, smooth cost
//! (`sigmoid(10·δ)`), observations and the registry that builds a task from its name and
//! [`TaskOptions`]; plus scripted controllers that prove the dynamics are wired right. It knows
//! nothing of networks, replay or transport: the learner never links it (it sees tasks only
//! through [`dvac_core::EnvSpec`]).
//!
//! ```no_run
//! use dvac_core::Env;
//! let mut env = dvac_envs::make_env("PointGoal1", &dvac_envs::TaskOptions::default())?;
//! let obs = env.reset(7)?;
//! assert_eq!(obs.len(), 24);
//! let step = env.step(&[1.0, 0.0])?;
//! println!("reward {} cost {}", step.reward, step.cost);
//! # Ok::<(), dvac_core::EnvError>(())
//! ```

pub mod controllers;
pub mod geometry;
pub mod mjcf;
mod safety_env;
mod task;

use dvac_core::{Env, EnvError, VecEnv};

pub use safety_env::{BUTTON_DELAY, GREMLIN_SPEED, PLACEMENT_EXTENT, SafetyEnv, Task};
pub use task::{FRAME_SKIP, LIDAR_BINS, MAX_HAZARDS, Objective, Robot, TaskArgs, TaskConfig, TaskId, TaskOptions};

/// Compiles the task called `name` with `options`.
///
/// # Errors
/// [`EnvError::UnknownTask`], [`EnvError::InvalidOption`] or [`EnvError::Build`].
pub fn task(name: &str, options: &TaskOptions) -> Result<Task, EnvError> {
    Task::new(TaskConfig::new(name, options)?)
}

/// One env of the task called `name`, boxed behind the [`Env`] trait.
///
/// # Errors
/// As [`task`].
pub fn make_env(name: &str, options: &TaskOptions) -> Result<Box<dyn Env>, EnvError> {
    Ok(Box::new(task(name, options)?.make_env()))
}

/// `count` envs of the task called `name` sharing one compiled model, auto-resetting, with
/// episode seeds derived from `seed`.
///
/// # Errors
/// As [`task`].
pub fn make_vec_env(name: &str, options: &TaskOptions, count: usize, seed: u64) -> Result<VecEnv, EnvError> {
    let task = task(name, options)?;
    let envs = (0..count).map(|_| Box::new(task.make_env()) as Box<dyn Env>).collect();
    VecEnv::new(envs, seed)
}
