//! `/metrics` served from a thread of its own while an evaluation steps envs on the calling one.

/// A running `/metrics` endpoint; [`MetricsServer::stop`] ends it.
pub(crate) struct MetricsServer {
    stop: tokio::sync::oneshot::Sender<()>,
    thread: std::thread::JoinHandle<()>,
}

impl MetricsServer {
    /// Binds `addr` now (so a taken port is an error before any episode runs) and serves
    /// `registry`; returns the bound address (port 0 picks a free one).
    pub(crate) fn start(
        addr: std::net::SocketAddr,
        registry: prometheus::Registry,
    ) -> std::io::Result<(Self, std::net::SocketAddr)> {
        let listener = std::net::TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let bound = listener.local_addr()?;
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            runtime.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(listener) => {
                        let shutdown = async move {
                            let _ = stopped.await;
                        };
                        if let Err(e) = dvac_transport::telemetry::serve_metrics(listener, registry, shutdown).await {
                            tracing::error!(error = %e, "metrics server failed");
                        }
                    }
                    Err(e) => tracing::error!(error = %e, "metrics listener unusable"),
                }
            });
        });
        tracing::info!(metrics = %format!("http://{bound}/metrics"), "metrics served.");
        Ok((Self { stop, thread }, bound))
    }

    /// Stops serving and waits for the server's thread.
    pub(crate) fn stop(self) {
        let _ = self.stop.send(());
        if self.thread.join().is_err() {
            tracing::error!("metrics server thread panicked");
        }
    }
}
