//! The HTTP/2 settings of the gRPC transport, the same on both ends, its optional TLS (rustls
//! through tonic), and the actor's transition stream, which encodes [`PackedBatch`]es in place
//! ([`stream_transitions`]).
//!
//! HTTP/2's default flow-control window (64 KiB per stream) is smaller than one transition
//! batch of 256 transitions (56 KiB for obs 24) plus its successor, so with the defaults a
//! sender stalls for a window update after nearly every message. Larger windows let
//! `max_batches_in_flight` batches travel back to back (measured in `make bench-transport`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use dvac_proto::codec::TypedDecoder;
use dvac_proto::v1::BatchAck;
use tonic::Status;
use tonic::client::GrpcService;
use tonic::codec::{Codec, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::codegen::{Body, Bytes, GrpcMethod, StdError, tokio_stream};
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

use crate::batch::PackedBatch;

/// TLS set-up failures, each naming the file or setting at fault.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file could not be read.
    #[error("cannot read {what} {path}: {reason}")]
    Read {
        /// Which file (certificate, key, CA).
        what: &'static str,
        /// Its path.
        path: PathBuf,
        /// The I/O error.
        reason: String,
    },
    /// A PEM file holds no usable block.
    #[error("{what} {path} holds no PEM `{label}` block")]
    NotPem {
        /// Which file.
        what: &'static str,
        /// Its path.
        path: PathBuf,
        /// The block expected (`CERTIFICATE`, `PRIVATE KEY`).
        label: &'static str,
    },
    /// rustls refused the configuration (e.g. a key that does not match the certificate).
    #[error("TLS configuration refused: {0}")]
    Config(String),
    /// TLS options for a plain `http://` URL, or the reverse.
    #[error("{0}")]
    Scheme(String),
}

fn read_pem(what: &'static str, path: &Path, label: &'static str) -> Result<Vec<u8>, TlsError> {
    let bytes =
        std::fs::read(path).map_err(|e| TlsError::Read { what, path: path.to_owned(), reason: e.to_string() })?;
    let text = String::from_utf8_lossy(&bytes);
    // `BEGIN PRIVATE KEY`, `BEGIN RSA PRIVATE KEY` and `BEGIN EC PRIVATE KEY` all end so.
    if !text.lines().any(|l| l.starts_with("-----BEGIN ") && l.ends_with(&format!("{label}-----"))) {
        return Err(TlsError::NotPem { what, path: path.to_owned(), label });
    }
    Ok(bytes)
}

/// The learner's TLS identity: a PEM certificate chain and its PEM private key.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServerTls {
    /// Certificate chain, leaf first.
    pub cert: PathBuf,
    /// Private key.
    pub key: PathBuf,
}

impl ServerTls {
    /// The tonic configuration, with both files read and checked.
    ///
    /// # Errors
    /// [`TlsError`] naming the unreadable or non-PEM file.
    pub fn config(&self) -> Result<ServerTlsConfig, TlsError> {
        let cert = read_pem("TLS certificate", &self.cert, "CERTIFICATE")?;
        let key = read_pem("TLS key", &self.key, "PRIVATE KEY")?;
        Ok(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
    }
}

/// How an actor checks the learner's certificate.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ClientTls {
    /// A PEM CA certificate to trust (e.g. the learner's self-signed one); without it the
    /// system's roots are used.
    pub ca: Option<PathBuf>,
    /// The name the certificate must carry (default: the URL's host).
    pub domain: Option<String>,
}

impl ClientTls {
    fn config(&self) -> Result<ClientTlsConfig, TlsError> {
        let mut config = ClientTlsConfig::new();
        config = match &self.ca {
            Some(path) => config.ca_certificate(Certificate::from_pem(read_pem("TLS CA", path, "CERTIFICATE")?)),
            None => config.with_native_roots(),
        };
        if let Some(domain) = &self.domain {
            config = config.domain_name(domain.clone());
        }
        Ok(config)
    }
}

/// Why an endpoint could not be built.
#[derive(Debug, thiserror::Error)]
pub enum EndpointError {
    /// Not a valid URI.
    #[error("invalid learner address: {0}")]
    Uri(#[from] tonic::transport::Error),
    /// TLS set-up.
    #[error(transparent)]
    Tls(#[from] TlsError),
}

/// An endpoint for the learner at `url` with the transport's settings; an `https://` URL
/// speaks TLS checked by `tls` (the system roots when `tls` is `None`).
///
/// # Errors
/// An invalid URI, TLS options for an `http://` URL, or unusable TLS files.
pub fn endpoint_tls(url: &str, tls: Option<&ClientTls>) -> Result<Endpoint, EndpointError> {
    let endpoint = endpoint(url)?;
    let https = match endpoint.uri().scheme_str() {
        Some("https") => true,
        Some("http") => false,
        _ => return Err(TlsError::Scheme(format!("{url} is not an http:// or https:// URL")).into()),
    };
    match (https, tls) {
        (true, tls) => {
            let config = tls.cloned().unwrap_or_default().config()?;
            Ok(endpoint.tls_config(config).map_err(|e| TlsError::Config(e.to_string()))?)
        }
        (false, Some(_)) => Err(TlsError::Scheme(format!("TLS options given but {url} is not an https:// URL")).into()),
        (false, None) => Ok(endpoint),
    }
}

/// Per-stream flow-control window, bytes.
pub const STREAM_WINDOW: u32 = 8 << 20;
/// Per-connection flow-control window, bytes.
pub const CONNECTION_WINDOW: u32 = 16 << 20;

/// How often a client pings the learner over HTTP/2, and how long it waits for the answer
/// before it drops the connection: a learner behind a partition is noticed within twice this,
/// not when TCP gives up (minutes).
pub const CLIENT_KEEPALIVE: Duration = Duration::from_secs(5);

/// An endpoint for the learner at `url` with the transport's settings.
///
/// # Errors
/// When `url` is not a valid URI.
pub fn endpoint(url: &str) -> Result<Endpoint, tonic::transport::Error> {
    Ok(Endpoint::from_shared(url.to_owned())?
        .connect_timeout(Duration::from_secs(3))
        .http2_keep_alive_interval(CLIENT_KEEPALIVE)
        .keep_alive_timeout(CLIENT_KEEPALIVE)
        .keep_alive_while_idle(true)
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW))
}

/// A server builder with the transport's settings, speaking TLS with `tls` when given. It pings
/// every connection over HTTP/2 every `keepalive` and closes one whose answer takes longer
/// than that: a peer cut off by the network (its connection half open, which TCP alone notices
/// only after minutes) is dropped within twice `keepalive`, and its streams end with it.
///
/// # Errors
/// [`TlsError`] for unreadable, non-PEM or mismatched certificate and key.
pub fn server(tls: Option<&ServerTls>, keepalive: Duration) -> Result<tonic::transport::Server, TlsError> {
    let builder = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(keepalive))
        .http2_keepalive_timeout(Some(keepalive))
        .tcp_nodelay(true)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW);
    match tls {
        Some(tls) => builder.tls_config(tls.config()?).map_err(|e| TlsError::Config(e.to_string())),
        None => Ok(builder),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tls_files_are_checked_and_named() {
        let dir = std::env::temp_dir().join(format!("dvac-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("tmp");
        let not_pem = dir.join("cert.pem");
        std::fs::write(&not_pem, "hello").expect("write");
        let tls = ServerTls { cert: not_pem.clone(), key: dir.join("missing.pem") };
        let e = server(Some(&tls), Duration::from_secs(5)).expect_err("not PEM");
        assert!(e.to_string().contains("cert.pem") && e.to_string().contains("CERTIFICATE"), "{e}");
        std::fs::write(&not_pem, "-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n").expect("write");
        let e = server(Some(&tls), Duration::from_secs(5)).expect_err("missing key");
        assert!(e.to_string().contains("missing.pem"), "{e}");
        let e = endpoint_tls("http://127.0.0.1:1", Some(&ClientTls::default())).expect_err("http with TLS");
        assert!(e.to_string().contains("https"), "{e}");
        assert!(endpoint_tls("http://127.0.0.1:1", None).is_ok());
        let e = endpoint_tls("not-a-url", None).expect_err("no scheme");
        assert!(e.to_string().contains("http://"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Encodes a [`PackedBatch`] shared with the sender's unacknowledged queue as the
/// `dvac.v1.TransitionBatch` it is ([`PackedBatch::encode_proto`]): the stream carries a
/// reference count, not a copy of the batch.
#[derive(Clone, Copy, Debug, Default)]
pub struct PackedEncoder;

impl Encoder for PackedEncoder {
    type Item = Arc<PackedBatch>;
    type Error = Status;

    fn encode(&mut self, item: Arc<PackedBatch>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.reserve(item.encoded_len());
        item.encode_proto(dst);
        Ok(())
    }
}

/// The client codec of `StreamTransitions`: [`PackedEncoder`] out, acknowledgements in (decoded
/// as the generated client decodes them, decode errors typed).
#[derive(Clone, Copy, Debug, Default)]
pub struct TransitionsCodec;

impl Codec for TransitionsCodec {
    type Encode = Arc<PackedBatch>;
    type Decode = BatchAck;
    type Encoder = PackedEncoder;
    type Decoder = TypedDecoder<BatchAck>;

    fn encoder(&mut self) -> PackedEncoder {
        PackedEncoder
    }

    fn decoder(&mut self) -> TypedDecoder<BatchAck> {
        TypedDecoder::default()
    }
}

/// Opens `dvac.v1.Learner/StreamTransitions` on `grpc` (a channel, with any interceptor), sending
/// `batches` as they come; the learner sees the same messages the generated client would send.
///
/// # Errors
/// The status the call ended with, or UNKNOWN when the channel was not ready.
pub async fn stream_transitions<T, S>(
    grpc: &mut tonic::client::Grpc<T>,
    batches: S,
) -> Result<tonic::Response<tonic::Streaming<BatchAck>>, Status>
where
    T: GrpcService<tonic::body::Body>,
    T::Error: Into<StdError>,
    T::ResponseBody: Body<Data = Bytes> + Send + 'static,
    <T::ResponseBody as Body>::Error: Into<StdError> + Send,
    S: tokio_stream::Stream<Item = Arc<PackedBatch>> + Send + 'static,
{
    grpc.ready().await.map_err(|e| Status::unknown(format!("the channel is not ready: {}", e.into())))?;
    let mut request = tonic::Request::new(batches);
    request.extensions_mut().insert(GrpcMethod::new("dvac.v1.Learner", "StreamTransitions"));
    grpc.streaming(request, PathAndQuery::from_static("/dvac.v1.Learner/StreamTransitions"), TransitionsCodec).await
}
