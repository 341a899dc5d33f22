//! The DVAC-rs actor role.
//!
//! This crate owns what an actor process does: the cluster actor ([`remote::run`]: registration,
//! rollouts with the newest published policy, transports, weight sync, reconnects), stand-alone
//! rollouts with scripted or random policies ([`rollout::run`]) and the serial mode
//! ([`serial::run`]), in which one process both acts and trains with the `dvac-agent` learner.
//! It acts through `dvac-agent`'s policy-only `Policy` and collector; it builds no critics,
//! optimisers or replay to act, and links no evaluation or plotting code (that is `dvac-eval`).

pub mod remote;
pub mod rollout;
pub mod serial;
