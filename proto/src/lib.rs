//! The DVAC-rs wire protocol, package `dvac.v1`.
//!
//! This crate owns the public contract between actors and the learner: `dvac/v1/learner.proto`
//! (every field documented there) and the prost messages and tonic client and server generated
//! from it at build time, without a system `protoc`.

pub mod codec;

/// Package `dvac.v1`: registration, the transition stream and the weight stream.
#[allow(missing_docs, clippy::all, clippy::pedantic, clippy::unwrap_used)]
pub mod v1 {
    tonic::include_proto!("dvac.v1");
}

/// The `.proto` source, for tools that want to serve or print the contract.
pub const LEARNER_PROTO: &str = include_str!("../dvac/v1/learner.proto");

/// The fully qualified gRPC service name, as the health service reports it.
pub const LEARNER_SERVICE: &str = "dvac.v1.Learner";
