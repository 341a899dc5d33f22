//! The HTTP/2 settings of the gRPC transport, the same on both ends.
//!
//! HTTP/2's default flow-control window (64 KiB per stream) is smaller than one transition
//! batch of 256 transitions (56 KiB for obs 24) plus its successor, so with the defaults a
//! sender stalls for a window update after nearly every message. Larger windows let
//! `max_batches_in_flight` batches travel back to back (measured in `make bench-transport`).

use std::time::Duration;

use tonic::transport::Endpoint;

/// Per-stream flow-control window, bytes.
pub const STREAM_WINDOW: u32 = 8 << 20;
/// Per-connection flow-control window, bytes.
pub const CONNECTION_WINDOW: u32 = 16 << 20;

/// An endpoint for the learner at `url` with the transport's settings.
///
/// # Errors
/// When `url` is not a valid URI.
pub fn endpoint(url: &str) -> Result<Endpoint, tonic::transport::Error> {
    Ok(Endpoint::from_shared(url.to_owned())?
        .connect_timeout(Duration::from_secs(3))
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW))
}

/// A server builder with the transport's settings.
pub fn server() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
}
