//! What the actor and the learner share on the wire and in telemetry.
//!
//! This crate owns the transport-level contract both roles use: the batch layout and the one
//! validation every batch passes ([`batch`]), the one transport-kind type ([`TransportKind`]), the
//! bearer token ([`auth`]), the iceoryx2 shared-memory channel for batches on
//! one host ([`shm`]), the gRPC HTTP/2 settings and the in-place transition stream ([`grpc`]),
//! the λ prior's wire forms both ways ([`wire`]), and the `/metrics` endpoint and signal handling
//! every process shares ([`telemetry`]). It knows nothing of MuJoCo or of the networks (of the
//! algorithm crate it uses only the prior type).

pub mod auth;
pub mod batch;
pub mod grpc;
mod kind;
pub mod shm;
pub mod telemetry;
pub mod wire;

pub use kind::{TransportKind, UnknownTransport};
