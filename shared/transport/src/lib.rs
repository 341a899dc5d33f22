//! What the actor and the learner share on the wire.
//!
//! This crate owns the transport-level contract both roles use: the iceoryx2 shared-memory
//! channel for transition batches on one host ([`shm`]). It knows nothing of MuJoCo or of the
//! networks.

pub mod batch;
pub mod shm;
pub mod telemetry;
