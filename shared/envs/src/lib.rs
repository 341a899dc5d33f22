//! The DVAC paper's tasks on real MuJoCo (through mujoco-rs): the four Safety-Gym tasks and
//! JackalNav, the simulated Jackal navigation task of its Table II ([`jackal`]).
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
pub mod jackal;
pub mod mjcf;
mod model;
mod safety_env;
mod task;

use std::sync::Arc;

use dvac_core::{Env, EnvError, EnvSpec, VecEnv};
use mujoco_rs::prelude::MjModel;

pub use jackal::{JackalEnv, JackalTask};
pub use safety_env::{BUTTON_DELAY, GREMLIN_SPEED, PLACEMENT_EXTENT, SafetyEnv, SafetyTask};
pub use task::{FRAME_SKIP, LIDAR_BINS, MAX_HAZARDS, Objective, Robot, TaskArgs, TaskConfig, TaskId, TaskOptions};

/// A compiled task of the registry: the model and spec that any number of its envs share.
#[derive(Clone, Debug)]
pub enum Task {
    /// One of the four Safety-Gym tasks.
    SafetyGym(SafetyTask),
    /// JackalNav.
    Jackal(JackalTask),
}

impl Task {
    /// Compiles the task of `config`.
    ///
    /// # Errors
    /// [`EnvError::Build`] if MuJoCo refuses the model.
    pub fn new(config: TaskConfig) -> Result<Self, EnvError> {
        Ok(if config.id.is_safety_gym() {
            Task::SafetyGym(SafetyTask::new(config)?)
        } else {
            Task::Jackal(JackalTask::new(config)?)
        })
    }

    /// The task's validated configuration.
    pub fn config(&self) -> &TaskConfig {
        match self {
            Task::SafetyGym(t) => t.config(),
            Task::Jackal(t) => t.config(),
        }
    }

    /// The spec every env of this task has.
    pub fn spec(&self) -> &EnvSpec {
        match self {
            Task::SafetyGym(t) => t.spec(),
            Task::Jackal(t) => t.spec(),
        }
    }

    /// The compiled MuJoCo model (shared, read-only), e.g. to time raw `mj_step`.
    pub fn model(&self) -> &Arc<MjModel> {
        match self {
            Task::SafetyGym(t) => t.model(),
            Task::Jackal(t) => t.model(),
        }
    }

    /// A new env of this task; call [`Env::reset`] before stepping it.
    pub fn make_env(&self) -> Box<dyn Env> {
        match self {
            Task::SafetyGym(t) => Box::new(t.make_env()),
            Task::Jackal(t) => Box::new(t.make_env()),
        }
    }
}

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
    Ok(task(name, options)?.make_env())
}

/// `count` envs of the task called `name` sharing one compiled model, auto-resetting, with
/// episode seeds derived from `seed`.
///
/// # Errors
/// As [`task`].
pub fn make_vec_env(name: &str, options: &TaskOptions, count: usize, seed: u64) -> Result<VecEnv, EnvError> {
    let task = task(name, options)?;
    let envs = (0..count).map(|_| task.make_env()).collect();
    VecEnv::new(envs, seed)
}
