//! The DVAC-rs actor role.
//!
//! This crate owns everything an actor process does with environments: building them from a task
//! name and options, stepping E of them with a batched policy, and reporting finished episodes.
//! Today it runs stand-alone rollouts with scripted or random policies ([`rollout::run`]) and
//! the serial mode ([`serial::run`]), in which one process both acts and trains with the
//! `dvac-agent` learner; the learner connection and weight sync arrive with the distributed
//! runtime.

pub mod eval;
pub mod plot;
pub mod remote;
pub mod rollout;
pub mod search;
pub mod serial;
