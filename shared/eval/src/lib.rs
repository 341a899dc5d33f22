//! DVAC-rs offline tools: what is done with a checkpoint after (or beside) training.
//!
//! This crate owns the evaluation of one universal policy over a λ grid ([`frontier`]: evaluate,
//! search, write), the λ searches of §IV-D run from a checkpoint's state sample or online while
//! acting ([`search`]), the critics' calibration against what followed ([`calibration`]), the
//! plots of frontiers and training curves ([`plot`]), and the paper's Figure 3 from `make
//! paper`'s runs ([`paper`]). It acts through
//! `dvac-agent`'s policy-only [`Policy`](dvac_agent::Policy) and cost model and walks envs
//! through its collector; it never builds a learner, and nothing in a training cluster links it:
//! the deployed actor stays free of plotting and font crates, and the cluster launcher runs the
//! `dvac-eval` binary as a separate process.
//!
//! It lives under `shared/` because both roles' users reach for it (the learner's launcher
//! evaluates the final checkpoint with it; actor-side experiments evaluate and search with it)
//! while neither role's deployed process may carry it.

pub mod calibration;
pub mod frontier;
pub mod paper;
pub mod plot;
pub mod search;
mod serve;
pub mod watch;
