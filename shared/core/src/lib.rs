//! The environment contract that every DVAC-rs role shares.
//!
//! This crate owns the Gymnasium-style [`Env`] trait, the [`EnvSpec`] that describes a task to
//! configs, the wire protocol and the learner, the per-step [`Step`] record, action validation,
//! seed derivation and the auto-resetting [`VecEnv`]. It must stay free of MuJoCo, networks and
//! transport: the learner links it without linking a physics engine, and the analytic test tasks
//! implement the same trait as the MuJoCo ones.

pub mod analytic;
mod dims;
mod env;
mod seed;
mod vec_env;

pub use dims::{TASK_DIMS, task_dims, task_names};
pub use env::{ActionBounds, Env, EnvError, EnvSpec, ObsBlock, Step, StepInfo, clip_action, validate_spec};
pub use seed::{SeedStream, derive_seed};
pub use vec_env::{EpisodeSummary, VecEnv, VecStep};
