//! The environment contract that every DVAC-rs role shares.
//!
//! This crate owns the Gymnasium-style [`Env`] trait, the [`EnvSpec`] that describes a task to
//! configs, the wire protocol and the learner, the per-step [`Step`] record, action validation,
//! the named seed streams ([`Stream`]), the auto-resetting [`VecEnv`] and the one row type of a
//! transition ([`Transition`]) that flows from the collector to the replay. It must stay free
//! of MuJoCo, networks and transport: the learner links it without linking a physics engine,
//! and the analytic test tasks implement the same trait as the MuJoCo ones.

pub mod analytic;
mod dims;
mod env;
mod seed;
mod transition;
mod vec_env;

pub use dims::{TASK_DIMS, task_dims, task_names};
pub use env::{ActionBounds, Env, EnvError, EnvSpec, ObsBlock, Step, StepInfo, clip_action, validate_spec};
pub use seed::{SeedStream, Stream, derive_seed};
pub use transition::Transition;
pub use vec_env::{EpisodeSummary, VecEnv, VecStep};
