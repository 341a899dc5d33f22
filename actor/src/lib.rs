//! The DVAC-rs actor role.
//!
//! This crate owns everything an actor process does with environments: building them from a task
//! name and options, stepping E of them with a batched policy, and reporting finished episodes.
//! Today it runs stand-alone rollouts with scripted or random policies ([`rollout::run`]); the
//! learner connection, λ per episode and weight sync arrive with the distributed runtime. It
//! never trains: networks and replay belong to the learner.

pub mod rollout;
