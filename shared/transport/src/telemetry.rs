//! The `/metrics` endpoint every process serves, and the few metric helpers both roles share.

use std::future::Future;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus::{Encoder, Registry, TextEncoder};

/// Logs to stderr through `tracing` (stdout is kept for JSON lines), filtered by `RUST_LOG`
/// (default `info`), coloured only on a terminal.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// Prometheus text of everything in `registry`.
pub fn render(registry: &Registry) -> String {
    let mut out = Vec::new();
    let encoder = TextEncoder::new();
    if let Err(e) = encoder.encode(&registry.gather(), &mut out) {
        return format!("# metrics could not be encoded: {e}\n");
    }
    String::from_utf8(out).unwrap_or_else(|e| format!("# metrics are not UTF-8: {e}\n"))
}

async fn metrics(State(registry): State<Registry>) -> impl IntoResponse {
    (StatusCode::OK, [(header::CONTENT_TYPE, prometheus::TEXT_FORMAT)], render(&registry))
}

/// A registry with the standard `process_*` collector (CPU seconds, resident memory, open
/// file descriptors) already in it.
pub fn registry() -> Registry {
    let registry = Registry::new();
    // Only fails when registered twice, which cannot happen on a fresh registry.
    let _ = registry.register(Box::new(prometheus::process_collector::ProcessCollector::for_self()));
    registry
}

/// Serves `GET /metrics` (Prometheus text format) and `GET /healthz` on `listener` until
/// `shutdown` resolves.
///
/// # Errors
/// The server's I/O error.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    registry: Registry,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app =
        Router::new().route("/metrics", get(metrics)).route("/healthz", get(|| async { "ok\n" })).with_state(registry);
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}

/// Bucket bounds `start · factor^k` for `count` buckets (a fixed, valid argument set never
/// fails; invalid ones fall back to Prometheus's default buckets).
pub fn exponential(start: f64, factor: f64, count: usize) -> Vec<f64> {
    prometheus::exponential_buckets(start, factor, count).unwrap_or_else(|_| prometheus::DEFAULT_BUCKETS.to_vec())
}

/// A future that resolves on SIGTERM or SIGINT (Ctrl-C). The handlers are installed when this
/// is called, not when it is first polled.
///
/// # Errors
/// When the signal handlers cannot be installed.
pub fn shutdown_signal() -> std::io::Result<impl Future<Output = ()> + Send + 'static> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    Ok(async move {
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM received"),
            _ = int.recv() => tracing::info!("SIGINT received"),
        }
    })
}

/// Registers a freshly built metric in `registry` and returns it. For the fixed, valid metric
/// definitions of our processes, registered once on a fresh registry, neither step can fail;
/// a failure is a programming error and panics with the reason.
pub fn register<M: prometheus::core::Collector + Clone + 'static>(
    registry: &Registry,
    metric: prometheus::Result<M>,
) -> M {
    #[allow(clippy::expect_used)]
    let metric = metric.expect("metric definitions are valid");
    #[allow(clippy::expect_used)]
    registry.register(Box::new(metric.clone())).expect("each metric is registered once");
    metric
}

/// The exit of a binary's `main`: success, or the error with its whole cause chain on one
/// line of stderr (`name: a: b: c`, whitespace collapsed — a supervisor's log or a terminal
/// shows the key or file at fault at a glance; never a backtrace) and exit status 1.
pub fn exit_code<E: std::fmt::Display>(name: &str, result: Result<(), E>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            // `{:#}` of an anyhow error joins its causes with ": ".
            let chain = format!("{error:#}");
            eprintln!("{name}: {}", chain.split_whitespace().collect::<Vec<_>>().join(" "));
            std::process::ExitCode::FAILURE
        }
    }
}
