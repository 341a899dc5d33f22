//! The one transport-kind type: what the wire's `dvac.v1.Transport` names, what metrics label
//! and what the actor's and the cluster's `--transport` flags take.

use dvac_proto::v1::Transport as WireTransport;

/// A way transitions reach the learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// iceoryx2 shared memory, same host only. As an actor's choice: shared memory where the
    /// learner offers it, gRPC otherwise (`auto` is accepted as another name for it).
    #[value(alias = "auto")]
    Shm,
    /// gRPC `StreamTransitions`.
    Grpc,
}

impl TransportKind {
    /// Both kinds, in the order an actor prefers them.
    pub const ALL: [TransportKind; 2] = [TransportKind::Shm, TransportKind::Grpc];

    /// The metric label and flag value (`shm`, `grpc`).
    pub fn label(self) -> &'static str {
        match self {
            TransportKind::Shm => "shm",
            TransportKind::Grpc => "grpc",
        }
    }

    /// Its `dvac.v1.Transport` value as the generated message fields carry it.
    pub fn wire(self) -> i32 {
        WireTransport::from(self) as i32
    }
}

impl std::fmt::Display for TransportKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.label())
    }
}

impl From<TransportKind> for WireTransport {
    fn from(kind: TransportKind) -> Self {
        match kind {
            TransportKind::Shm => WireTransport::Shm,
            TransportKind::Grpc => WireTransport::Grpc,
        }
    }
}

/// A `dvac.v1.Transport` value that names no transport (unspecified or unknown).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("transport value {0} names no transport (1 = shm, 2 = grpc)")]
pub struct UnknownTransport(pub i32);

impl TryFrom<i32> for TransportKind {
    type Error = UnknownTransport;

    fn try_from(value: i32) -> Result<Self, Self::Error> {
        match WireTransport::try_from(value) {
            Ok(WireTransport::Shm) => Ok(TransportKind::Shm),
            Ok(WireTransport::Grpc) => Ok(TransportKind::Grpc),
            Ok(WireTransport::Unspecified) | Err(_) => Err(UnknownTransport(value)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_round_trip_through_the_wire_and_refuse_the_rest() {
        for kind in TransportKind::ALL {
            assert_eq!(TransportKind::try_from(kind.wire()), Ok(kind));
        }
        assert_eq!(TransportKind::try_from(0), Err(UnknownTransport(0)), "unspecified is no transport");
        assert_eq!(TransportKind::try_from(7), Err(UnknownTransport(7)));
        assert_eq!(TransportKind::Grpc.to_string(), "grpc");
    }
}
