//! `dvac-actor run`: the actor process of a training cluster.
//!
//! It needs only the learner's address. It registers (actor id, a fresh run id, its env spec),
//! receives the run config, builds E envs, and loops: batched policy inference with each env's
//! own λ (drawn per episode from the prior), env steps, transitions into batches, batches to the
//! learner over shared memory (same host, when offered) or gRPC, newest weights applied as they
//! arrive. At most `max_batches_in_flight` batches are unacknowledged; an unacknowledged batch is
//! kept and re-sent after a reconnect, so a learner restart loses nothing the actor produced
//! after the last acknowledgement. When the learner goes away the actor backs off
//! exponentially (capped) and re-registers; SIGTERM ends it with exit code 0.

use std::collections::VecDeque;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc as std_mpsc};
use std::time::{Duration, Instant};

use dvac_agent::collect::{Acting, Collector};
use dvac_agent::nets::LogStdBounds;
use dvac_agent::{ActMode, Policy, PolicyShape};
use dvac_core::EnvSpec;
use dvac_envs::TaskOptions;
use dvac_proto::v1::learner_client::LearnerClient;
use dvac_proto::v1::{BatchAck, PolicyWeights, RegisterRequest, RunConfig, WeightsRequest};
use dvac_transport::batch::{self, BatchBuilder, Episode, PackedBatch, RejectReason, SHM_ACCEPTED, SHM_ACCEPTED_STOP};
use dvac_transport::shm::{ShmAck, ShmClient, ShmError};
use dvac_transport::{TransportKind, telemetry, wire};
use prometheus::{Gauge, Histogram, HistogramOpts, IntCounter, IntGauge, Registry};
use rand::Rng;
use serde::Serialize;
use tokio::net::TcpListener;
use tokio::runtime::Handle;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

/// How to reach the learner and behave.
#[derive(Clone, Debug)]
pub struct ActorConfig {
    /// The learner's gRPC address, e.g. `http://127.0.0.1:50051`.
    pub learner: String,
    /// This actor's id (1 to 4294967295: it names the actor's seed stream), stable across
    /// restarts of the same slot.
    pub actor_id: u64,
    /// Transport preference.
    pub transport: TransportKind,
    /// First reconnect delay.
    pub backoff_initial: Duration,
    /// Largest reconnect delay.
    pub backoff_max: Duration,
    /// A full window with no acknowledgement for this long means the learner is lost.
    pub ack_timeout: Duration,
    /// The learner's bearer token, sent with every call.
    pub auth_token: Option<dvac_transport::auth::Secret>,
    /// How to check an `https://` learner's certificate (system roots when `None`).
    pub tls: Option<dvac_transport::grpc::ClientTls>,
}

impl ActorConfig {
    /// Defaults for `learner` and `actor_id`: back-off 100 ms doubling to 5 s, ack timeout 30 s.
    pub fn new(learner: impl Into<String>, actor_id: u64) -> Self {
        Self {
            learner: learner.into(),
            actor_id,
            transport: TransportKind::Shm,
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_secs(5),
            ack_timeout: Duration::from_secs(30),
            auth_token: None,
            tls: None,
        }
    }
}

/// The actor's summary line when it stops.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ActorReport {
    /// Always `"done"`.
    pub actor: &'static str,
    /// The actor id.
    pub actor_id: u64,
    /// This process's run id.
    pub run_id: u64,
    /// Why it stopped: `"budget"` (the learner said stop) or `"signal"`.
    pub reason: &'static str,
    /// Transport of the last session.
    pub transport: String,
    /// Env steps taken (all envs).
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Batches the learner acknowledged.
    pub batches_acked: u64,
    /// Transitions in those batches.
    pub transitions_acked: u64,
    /// Policy version acted with at the end.
    pub policy_version: u64,
    /// Re-registrations after losing the learner.
    pub reconnects: u64,
    /// Median time from the learner publishing a version to this actor acting with it, ms
    /// (`None` before any timed version; across hosts it includes their clocks' offset).
    pub weights_latency_p50_ms: Option<f64>,
    /// The 99th percentile of the same.
    pub weights_latency_p99_ms: Option<f64>,
}

/// The publication-to-acting latencies of the versions an actor applied, for its summary.
#[derive(Default)]
struct Latencies {
    ms: Vec<f64>,
    last: f64,
}

impl Latencies {
    /// At most this many are kept (the first ones: one per applied version, so hours of run).
    const KEPT: usize = 1 << 16;

    /// Records a version published at `published_unix_ms` and applied now. A publication
    /// stamped later than this host's clock (clocks apart) counts as 0.
    fn record(&mut self, published_unix_ms: u64) {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX));
        let ms = now.saturating_sub(published_unix_ms) as f64;
        if self.ms.len() < Self::KEPT {
            self.ms.push(ms);
        }
        self.last = ms;
    }

    fn last_s(&self) -> f64 {
        self.last / 1000.0
    }

    /// The `q` quantile (nearest rank) of the kept latencies, ms.
    fn quantile_ms(&self, q: f64) -> Option<f64> {
        if self.ms.is_empty() {
            return None;
        }
        let mut sorted = self.ms.clone();
        sorted.sort_by(f64::total_cmp);
        let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
        Some(sorted[rank - 1])
    }
}

/// Why the actor failed for good.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The run config from the learner cannot be used.
    #[error("the learner's run config is unusable: {0}")]
    RunConfig(String),
    /// The envs could not be built or failed.
    #[error(transparent)]
    Env(#[from] dvac_core::EnvError),
    /// The agent could not be built or act.
    #[error(transparent)]
    Agent(#[from] dvac_agent::AgentError),
    /// The rollout thread panicked.
    #[error("the rollout thread panicked")]
    Panicked,
    /// Invalid learner address.
    #[error("invalid learner address `{0}`")]
    Address(String),
}

/// The actor's metrics.
#[derive(Clone)]
pub struct ActorMetrics {
    /// Registry served on `/metrics`.
    pub registry: Registry,
    env_steps: IntCounter,
    env_steps_per_s: Gauge,
    episodes: IntCounter,
    lambda: Histogram,
    policy_version: IntGauge,
    send_queue: IntGauge,
    batches_sent: IntCounter,
    batches_acked: IntCounter,
    transitions_acked: IntCounter,
    reconnects: IntCounter,
    weights_refused: IntCounter,
    weights_latency: Histogram,
}

impl ActorMetrics {
    /// Creates and registers every actor metric.
    pub fn new() -> Self {
        let registry = telemetry::registry();
        let counter = |name: &str, help: &str| telemetry::register(&registry, IntCounter::new(name, help));
        let int_gauge = |name: &str, help: &str| telemetry::register(&registry, IntGauge::new(name, help));
        let env_steps_per_s = telemetry::register(
            &registry,
            Gauge::new("dvac_actor_env_steps_per_second", "Env steps per second (last 5 s)."),
        );
        let lambda = telemetry::register(
            &registry,
            Histogram::with_opts(
                HistogramOpts::new("dvac_actor_lambda", "λ drawn per episode.")
                    .buckets(vec![0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0]),
            ),
        );
        let weights_latency = telemetry::register(
            &registry,
            Histogram::with_opts(
                HistogramOpts::new(
                    "dvac_actor_weights_latency_seconds",
                    "From the learner publishing a policy version to this actor acting with it.",
                )
                .buckets(vec![0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0]),
            ),
        );
        Self {
            env_steps: counter("dvac_actor_env_steps_total", "Env steps taken (all envs)."),
            env_steps_per_s,
            episodes: counter("dvac_actor_episodes_total", "Episodes finished."),
            lambda,
            policy_version: int_gauge("dvac_actor_policy_version", "Policy version the actor acts with."),
            send_queue: int_gauge("dvac_actor_send_queue", "Batches sent and not yet acknowledged."),
            batches_sent: counter("dvac_actor_batches_sent_total", "Transition batches sent (re-sends included)."),
            batches_acked: counter("dvac_actor_batches_acked_total", "Transition batches the learner acknowledged."),
            transitions_acked: counter(
                "dvac_actor_transitions_acked_total",
                "Transitions in batches the learner acknowledged.",
            ),
            reconnects: counter("dvac_actor_reconnects_total", "Re-registrations after losing the learner."),
            weights_refused: counter("dvac_actor_weights_refused_total", "Weight messages that failed to load."),
            weights_latency,
            registry,
        }
    }
}

impl Default for ActorMetrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Runs the actor until the learner says the budget is reached or `shutdown` resolves;
/// `/metrics` is served on `metrics`.
///
/// # Errors
/// [`ActorError`] for failures that reconnecting cannot fix (bad run config, env failure).
pub async fn run(
    config: ActorConfig,
    metrics: TcpListener,
    shutdown: impl Future<Output = ()>,
) -> Result<ActorReport, ActorError> {
    Endpoint::from_shared(config.learner.clone()).map_err(|_| ActorError::Address(config.learner.clone()))?;
    if let Some(token) = &config.auth_token
        && tonic::metadata::MetadataValue::try_from(token.bearer()).is_err()
    {
        return Err(ActorError::RunConfig("the auth token holds characters a header cannot carry".into()));
    }
    let m = ActorMetrics::new();
    let (stop_metrics_tx, stop_metrics_rx) = watch::channel(false);
    let metrics_task = tokio::spawn(telemetry::serve_metrics(metrics, m.registry.clone(), async move {
        let mut rx = stop_metrics_rx;
        let _ = rx.wait_for(|&v| v).await;
    }));
    let stop = Arc::new(AtomicBool::new(false));
    let handle = Handle::current();
    let (thread_stop, thread_metrics) = (Arc::clone(&stop), m.clone());
    let mut rollout =
        tokio::task::spawn_blocking(move || Rollout::new(config, handle, thread_stop, thread_metrics).run());
    let result = tokio::select! {
        r = &mut rollout => r,
        () = shutdown => {
            stop.store(true, Ordering::Release);
            rollout.await
        }
    };
    let _ = stop_metrics_tx.send(true);
    let _ = tokio::time::timeout(Duration::from_secs(2), metrics_task).await;
    result.map_err(|_| ActorError::Panicked)?
}

/// How a session ended.
enum End {
    /// The learner's budget is reached.
    Budget,
    /// Shutdown was requested.
    Signal,
}

/// Why a session broke (the actor reconnects).
#[derive(Debug)]
struct Lost(String);

/// Where batches go. Both send the batch the unacknowledged queue holds: shared memory copies its
/// payload into the loaned sample, gRPC encodes it from the queue's reference.
enum Sink {
    Grpc { tx: mpsc::Sender<Arc<PackedBatch>>, acks: std_mpsc::Receiver<Result<BatchAck, tonic::Status>> },
    Shm { client: ShmClient, acks: Vec<ShmAck> },
}

/// A normalised acknowledgement.
struct Acked {
    sequence: u64,
    stop: bool,
}

impl Sink {
    fn send(&mut self, batch: &Arc<PackedBatch>) -> Result<(), Lost> {
        match self {
            Sink::Grpc { tx, .. } => {
                tx.blocking_send(Arc::clone(batch)).map_err(|_| Lost("the gRPC transition stream closed".into()))
            }
            Sink::Shm { client, .. } => {
                client.send(&batch.header, &batch.payload).map_err(|e| Lost(format!("shared memory: {e}")))
            }
        }
    }

    /// Acknowledgements that arrived, waiting up to `wait` for the first one.
    fn poll(&mut self, wait: Duration, out: &mut Vec<Acked>) -> Result<(), Lost> {
        match self {
            Sink::Grpc { acks, .. } => {
                let mut take = |r: Result<BatchAck, tonic::Status>| match r {
                    Ok(a) => {
                        out.push(Acked { sequence: a.sequence, stop: a.stop });
                        Ok(())
                    }
                    Err(status) => Err(Lost(format!("the learner refused a batch: {}", status.message()))),
                };
                if !wait.is_zero() {
                    match acks.recv_timeout(wait) {
                        Ok(r) => take(r)?,
                        Err(std_mpsc::RecvTimeoutError::Timeout) => return Ok(()),
                        Err(std_mpsc::RecvTimeoutError::Disconnected) => {
                            return Err(Lost("the gRPC ack stream ended".into()));
                        }
                    }
                }
                loop {
                    match acks.try_recv() {
                        Ok(r) => take(r)?,
                        Err(std_mpsc::TryRecvError::Empty) => return Ok(()),
                        Err(std_mpsc::TryRecvError::Disconnected) => {
                            return Err(Lost("the gRPC ack stream ended".into()));
                        }
                    }
                }
            }
            Sink::Shm { client, acks, .. } => {
                let deadline = Instant::now() + wait;
                // While the learner's limiter holds the window shut, an ack is milliseconds away:
                // back off from 50 µs to 1 ms between looks rather than wake 20,000 times a second
                // on the cores the learner trains on.
                let mut nap = Duration::from_micros(50);
                loop {
                    acks.clear();
                    client.poll_acks(acks).map_err(|e| Lost(format!("shared memory: {e}")))?;
                    for a in acks.iter() {
                        match a.status {
                            SHM_ACCEPTED | SHM_ACCEPTED_STOP => {
                                out.push(Acked { sequence: a.sequence, stop: a.status == SHM_ACCEPTED_STOP })
                            }
                            code => {
                                let reason = RejectReason::from_shm_status(code).map_or("unknown", RejectReason::label);
                                return Err(Lost(format!("the learner refused batch {}: {reason}", a.sequence)));
                            }
                        }
                    }
                    if !out.is_empty() || Instant::now() >= deadline {
                        if client.unanswered() > 0 {
                            return Err(Lost("the learner dropped batches unanswered".into()));
                        }
                        return Ok(());
                    }
                    std::thread::sleep(nap.min(deadline.saturating_duration_since(Instant::now())));
                    nap = (nap * 2).min(Duration::from_millis(1));
                }
            }
        }
    }

    fn server_alive(&self) -> bool {
        match self {
            Sink::Grpc { .. } => true,
            Sink::Shm { client, .. } => client.server_connected(),
        }
    }

    fn label(&self) -> &'static str {
        match self {
            Sink::Grpc { .. } => "grpc",
            Sink::Shm { .. } => "shm",
        }
    }
}

/// One registration's connections. Dropping it aborts its tasks (first, before the sink).
struct Session {
    /// Held for its `Drop`.
    _tasks: Tasks,
    config: RunConfig,
    sink: Sink,
    weights: watch::Receiver<Option<Arc<PolicyWeights>>>,
    weights_lost: Arc<AtomicBool>,
}

/// A registration's background tasks (the weight stream, gRPC's acks), aborted when dropped.
/// A tokio `JoinHandle` dropped alone leaves its task running: a registration that failed
/// half-way (say, at the shared-memory connect) used to leave its weight stream open on the
/// learner, one more per retry, until the learner refused new streams.
struct Tasks(Vec<tokio::task::JoinHandle<()>>);

impl Drop for Tasks {
    fn drop(&mut self) {
        for t in &self.0 {
            t.abort();
        }
    }
}

/// The envs, policy and λ state that persist across sessions.
struct World {
    run_config: RunConfig,
    spec: EnvSpec,
    /// The envs, each env's λ and the prior they draw from.
    collector: Collector,
    /// The newest policy the learner published; `None` until the first arrives.
    policy: Option<Policy>,
    /// The network shape the run config names, which every published policy must have.
    shape: PolicyShape,
    version: u64,
}

impl World {
    fn build(config: &RunConfig) -> Result<Self, ActorError> {
        let bad = |s: String| ActorError::RunConfig(s);
        let options: TaskOptions = toml::from_str(&config.task_options_toml)
            .map_err(|e| bad(format!("task_options_toml: {}", e.message())))?;
        let envs = config.envs as usize;
        if envs == 0 || envs > 1024 {
            return Err(bad(format!("envs = {envs}")));
        }
        let env = dvac_envs::make_vec_env(&config.task, &options, envs, config.seed)?;
        let spec = env.spec().clone();
        if spec.obs_dim() != config.obs_dim as usize || spec.act_dim() != config.act_dim as usize {
            return Err(bad(format!(
                "the learner's networks take obs {} / act {}, the task has obs {} / act {}",
                config.obs_dim,
                config.act_dim,
                spec.obs_dim(),
                spec.act_dim()
            )));
        }
        let prior = wire::prior_from_wire(&config.lambda_prior.unwrap_or_default()).map_err(|e| bad(e.to_string()))?;
        let bounds = LogStdBounds { min: config.log_std_min, max: config.log_std_max };
        if !(bounds.min.is_finite() && bounds.max.is_finite() && bounds.min < bounds.max) {
            return Err(bad(format!("log_std bounds [{}, {}]", bounds.min, bounds.max)));
        }
        if config.hidden.is_empty() || config.hidden.iter().any(|&h| h == 0 || h > 65_536) {
            return Err(bad(format!("hidden {:?}: one or more layers of 1..=65536 units", config.hidden)));
        }
        let shape = PolicyShape {
            obs_dim: spec.obs_dim(),
            act_dim: spec.act_dim(),
            hidden: config.hidden.iter().map(|&h| h as usize).collect(),
            bounds,
        };
        let collector = Collector::new(env, prior, config.seed)?;
        Ok(Self { run_config: config.clone(), spec, collector, policy: None, shape, version: 0 })
    }
}

struct Rollout {
    config: ActorConfig,
    handle: Handle,
    stop: Arc<AtomicBool>,
    metrics: ActorMetrics,
    run_id: u64,
    world: Option<World>,
    unacked: VecDeque<Arc<PackedBatch>>,
    env_steps: u64,
    episodes: u64,
    acked: u64,
    transitions_acked: u64,
    reconnects: u64,
    transport: String,
    weights_latency: Latencies,
}

impl Rollout {
    fn new(config: ActorConfig, handle: Handle, stop: Arc<AtomicBool>, metrics: ActorMetrics) -> Self {
        Self {
            config,
            handle,
            stop,
            metrics,
            run_id: rand::random::<u64>().max(1),
            world: None,
            unacked: VecDeque::new(),
            env_steps: 0,
            episodes: 0,
            acked: 0,
            transitions_acked: 0,
            reconnects: 0,
            weights_latency: Latencies::default(),
            transport: String::new(),
        }
    }

    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }

    /// Sleeps `d`, waking early on shutdown.
    fn nap(&self, d: Duration) {
        let end = Instant::now() + d;
        while !self.stopping() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(20).min(end - Instant::now()));
        }
    }

    fn report(&self, reason: &'static str) -> ActorReport {
        ActorReport {
            actor: "done",
            actor_id: self.config.actor_id,
            run_id: self.run_id,
            reason,
            transport: self.transport.clone(),
            env_steps: self.env_steps,
            episodes: self.episodes,
            batches_acked: self.acked,
            transitions_acked: self.transitions_acked,
            policy_version: self.world.as_ref().map_or(0, |w| w.version),
            reconnects: self.reconnects,
            weights_latency_p50_ms: self.weights_latency.quantile_ms(0.5),
            weights_latency_p99_ms: self.weights_latency.quantile_ms(0.99),
        }
    }

    fn run(mut self) -> Result<ActorReport, ActorError> {
        let mut backoff = self.config.backoff_initial;
        let mut first = true;
        while !self.stopping() {
            if !first {
                self.reconnects += 1;
                self.metrics.reconnects.inc();
                // Jitter so that actors of a restarted learner do not reconnect in lockstep.
                let jitter = rand::rng().random_range(0.5..1.0);
                self.nap(backoff.mul_f64(jitter));
                backoff = (backoff * 2).min(self.config.backoff_max);
                if self.stopping() {
                    break;
                }
            }
            first = false;
            let session = match self.open_session() {
                Ok(session) => session,
                Err(Lost(why)) => {
                    tracing::warn!(actor = self.config.actor_id, %why, "learner unreachable; backing off");
                    continue;
                }
            };
            let mut session = session;
            if self.world.as_ref().is_none_or(|w| w.run_config != session.config) {
                self.world = Some(World::build(&session.config)?);
                tracing::info!(actor = self.config.actor_id, task = %session.config.task, envs = session.config.envs,
                    "envs built");
            }
            self.transport = session.sink.label().to_owned();
            backoff = self.config.backoff_initial;
            match self.act(&mut session) {
                Ok(End::Budget) => return Ok(self.report("budget")),
                Ok(End::Signal) => break,
                Err(Lost(why)) => tracing::warn!(actor = self.config.actor_id, %why, "lost the learner; reconnecting"),
            }
        }
        Ok(self.report("signal"))
    }

    fn open_session(&self) -> Result<Session, Lost> {
        let lost = |what: &str, e: &dyn std::fmt::Display| Lost(format!("{what}: {e}"));
        let endpoint = dvac_transport::grpc::endpoint_tls(&self.config.learner, self.config.tls.as_ref())
            .map_err(|e| lost("address", &e))?;
        let channel: Channel = self.handle.block_on(endpoint.connect()).map_err(|e| lost("connect", &e))?;
        let bearer = match &self.config.auth_token {
            Some(token) => Some(
                tonic::metadata::MetadataValue::try_from(token.bearer())
                    .map_err(|_| Lost("the auth token is not a valid header value".into()))?,
            ),
            None => None,
        };
        let attach = move |mut request: tonic::Request<()>| {
            if let Some(value) = &bearer {
                request.metadata_mut().insert(dvac_transport::auth::METADATA_KEY, value.clone());
            }
            Ok(request)
        };
        // The transition stream's own client encodes packed batches in place (same wire).
        let mut transitions = tonic::client::Grpc::new(InterceptedService::new(channel.clone(), attach.clone()));
        let mut client = LearnerClient::with_interceptor(channel, attach).max_decoding_message_size(256 << 20);
        let transports = match self.config.transport {
            TransportKind::Shm => TransportKind::ALL.iter().map(|k| k.wire()).collect(),
            TransportKind::Grpc => vec![TransportKind::Grpc.wire()],
        };
        let request = RegisterRequest {
            actor_id: self.config.actor_id,
            run_id: self.run_id,
            env: self.world.as_ref().map(|w| wire::spec_to_wire(&w.spec)),
            transports,
            hostname: nix::unistd::gethostname().ok().and_then(|h| h.into_string().ok()).unwrap_or_default(),
        };
        let response = self.handle.block_on(client.register(request)).map_err(|s| lost("register", &s.message()))?;
        let response = response.into_inner();
        let config = response.config.ok_or_else(|| Lost("the learner sent no run config".into()))?;
        let max_in_flight = config.max_batches_in_flight.max(1) as usize;

        let (weights_tx, weights) = watch::channel(None);
        let weights_lost = Arc::new(AtomicBool::new(false));
        let have = self.world.as_ref().map_or(0, |w| w.version);
        let request = WeightsRequest { actor_id: self.config.actor_id, run_id: self.run_id, have_version: have };
        let mut stream =
            self.handle.block_on(client.weights(request)).map_err(|s| lost("weights", &s.message()))?.into_inner();
        let flag = Arc::clone(&weights_lost);
        let weights_task = self.handle.spawn(async move {
            loop {
                match stream.message().await {
                    Ok(Some(w)) => {
                        if weights_tx.send(Some(Arc::new(w))).is_err() {
                            break;
                        }
                    }
                    Ok(None) | Err(_) => {
                        flag.store(true, Ordering::Release);
                        break;
                    }
                }
            }
        });
        let mut tasks = Tasks(vec![weights_task]);

        let offered = TransportKind::try_from(response.transport).map_err(|e| lost("register", &e))?;
        let sink = if offered == TransportKind::Shm && self.config.transport == TransportKind::Shm {
            let floats = batch::shm_len(
                config.batch_transitions as usize,
                config.obs_dim as usize,
                config.act_dim as usize,
                config.batch_transitions as usize,
                batch::Trajectories::of(config.trajectories),
            );
            let client = ShmClient::connect(&response.shm_service, max_in_flight, floats)
                .map_err(|e: ShmError| lost("shared memory", &e))?;
            Sink::Shm { client, acks: Vec::new() }
        } else {
            let (tx, rx) = mpsc::channel::<Arc<PackedBatch>>(max_in_flight);
            let mut acks_stream = self
                .handle
                .block_on(dvac_transport::grpc::stream_transitions(&mut transitions, ReceiverStream::new(rx)))
                .map_err(|s| lost("transition stream", &s.message()))?
                .into_inner();
            let (ack_tx, acks) = std_mpsc::channel();
            tasks.0.push(self.handle.spawn(async move {
                loop {
                    match acks_stream.message().await {
                        Ok(Some(ack)) => {
                            if ack_tx.send(Ok(ack)).is_err() {
                                break;
                            }
                        }
                        Ok(None) => break,
                        Err(status) => {
                            let _ = ack_tx.send(Err(status));
                            break;
                        }
                    }
                }
            }));
            Sink::Grpc { tx, acks }
        };
        tracing::info!(actor = self.config.actor_id, run = self.run_id, transport = sink.label(), "registered");
        Ok(Session { _tasks: tasks, config, sink, weights, weights_lost })
    }

    /// Applies acknowledgements to the unacknowledged queue; returns whether the learner said stop.
    fn settle(&mut self, acks: &[Acked]) -> Result<bool, Lost> {
        let mut stop = false;
        for ack in acks {
            // Matched by sequence: over shared memory an ack can be collected one poll after
            // the ack of a later batch.
            match self.unacked.iter().position(|b| b.sequence() == ack.sequence) {
                Some(i) => {
                    if let Some(batch) = self.unacked.remove(i) {
                        self.transitions_acked += batch.count() as u64;
                        self.metrics.transitions_acked.inc_by(batch.count() as u64);
                    }
                }
                None => return Err(Lost(format!("ack for sequence {}, which is not in flight", ack.sequence))),
            }
            self.acked += 1;
            self.metrics.batches_acked.inc();
            stop |= ack.stop;
        }
        self.metrics.send_queue.set(self.unacked.len() as i64);
        Ok(stop)
    }

    /// Waits until the window has room (or the learner said stop).
    fn make_room(&mut self, session: &mut Session, max_in_flight: usize) -> Result<bool, Lost> {
        let start = Instant::now();
        let mut acks = Vec::new();
        while self.unacked.len() >= max_in_flight {
            if self.stopping() {
                return Ok(false);
            }
            acks.clear();
            session.sink.poll(Duration::from_millis(50), &mut acks)?;
            if self.settle(&acks)? {
                return Ok(true);
            }
            if acks.is_empty() && start.elapsed() > Duration::from_secs(1) && !session.sink.server_alive() {
                return Err(Lost("the shared-memory server is gone".into()));
            }
            if start.elapsed() > self.config.ack_timeout {
                return Err(Lost(format!("no acknowledgement for {:?}", self.config.ack_timeout)));
            }
        }
        Ok(false)
    }

    /// Sends `batch` once the window has room; `Some` when the session ends instead.
    fn ship(
        &mut self,
        session: &mut Session,
        batch: Arc<PackedBatch>,
        max_in_flight: usize,
    ) -> Result<Option<End>, Lost> {
        if self.make_room(session, max_in_flight)? {
            return Ok(Some(End::Budget));
        }
        if self.stopping() {
            return Ok(Some(End::Signal));
        }
        session.sink.send(&batch)?;
        self.metrics.batches_sent.inc();
        self.unacked.push_back(batch);
        self.metrics.send_queue.set(self.unacked.len() as i64);
        Ok(None)
    }

    fn act(&mut self, session: &mut Session) -> Result<End, Lost> {
        let actor_id = self.config.actor_id;
        let run_id = self.run_id;
        let max_in_flight = session.config.max_batches_in_flight.max(1) as usize;
        let batch_size = session.config.batch_transitions.max(1) as usize;
        let warmup = session.config.warmup_steps;
        // Re-send what the previous session left unacknowledged, renumbered from 0.
        let mut next_sequence = 0u64;
        for b in &mut self.unacked {
            // In place once the previous session's stream has let go of it (a copy before).
            Arc::make_mut(b).set_sequence(next_sequence);
            next_sequence += 1;
            session.sink.send(b)?;
            self.metrics.batches_sent.inc();
        }
        let Some(world) = self.world.as_mut() else { return Err(Lost("no envs".into())) };
        let (o, a, n) = (world.spec.obs_dim(), world.spec.act_dim(), world.collector.len());
        // Whole lockstep steps per batch, so that every batch fills its layout exactly.
        let traj = batch::Trajectories::of(session.config.trajectories);
        let mut builder = BatchBuilder::with_trajectories(o, a, (batch_size / n.max(1)).max(1) * n, traj);
        let mut acks = Vec::new();
        let mut rate_start = (Instant::now(), self.env_steps);
        loop {
            if self.stop.load(Ordering::Acquire) {
                return Ok(End::Signal);
            }
            if session.weights_lost.load(Ordering::Acquire) {
                return Err(Lost("the weight stream ended".into()));
            }
            // With trajectories every batch is acted by one policy version: what was acted
            // with the old one goes out before the new one acts. (DVAC's loop never looks.)
            let held = self.world.as_ref().map(|w| w.version);
            if traj.present() && !builder.is_empty() && session.weights.borrow().as_ref().map(|w| w.version) > held {
                let version = held.unwrap_or_default();
                let batch = Arc::new(builder.take(actor_id, run_id, next_sequence, version));
                next_sequence += 1;
                if let Some(end) = self.ship(session, batch, max_in_flight)? {
                    return Ok(end);
                }
            }
            let world = self.world.as_mut().ok_or_else(|| Lost("no envs".into()))?;
            if session.weights.has_changed().unwrap_or(false) {
                let newest = session.weights.borrow_and_update().clone();
                if let Some(w) = newest
                    && w.version > world.version
                {
                    // The baselines' one λ, or DVAC's curriculum as far as it has opened, comes
                    // with the weights; episodes started from now on draw from it.
                    let prior = wire::prior_from_weights(w.lambda, w.lambda_max, world.collector.prior())
                        .map_err(|e| format!("weights' prior: {e}"));
                    let loaded = prior.and_then(|prior| {
                        Policy::from_safetensors(&w.safetensors, world.shape.clone())
                            .map(|policy| (policy, prior))
                            .map_err(|e| e.to_string())
                    });
                    match loaded {
                        Ok((policy, prior)) => {
                            world.policy = Some(policy);
                            world.version = w.version;
                            self.metrics.policy_version.set(w.version as i64);
                            if let Some(published) = w.published_unix_ms {
                                self.weights_latency.record(published);
                                self.metrics.weights_latency.observe(self.weights_latency.last_s());
                            }
                            if let Some(prior) = prior {
                                world.collector.set_prior(prior);
                            }
                        }
                        Err(e) => {
                            self.metrics.weights_refused.inc();
                            tracing::warn!(version = w.version, error = %e, "weights refused");
                        }
                    }
                }
            }
            let acting = match &world.policy {
                Some(policy) if self.env_steps >= warmup && traj.present() => Acting::Logged(policy),
                Some(policy) if self.env_steps >= warmup => Acting::Policy(policy, ActMode::Sample),
                _ => Acting::Random,
            };
            let step = world.collector.step(acting).map_err(|e| Lost(format!("acting failed: {e}")))?;
            let bad = |e: batch::RowWidthError| Lost(format!("acting produced a bad transition: {e}"));
            for (i, row) in step.rows().enumerate() {
                if traj.present() {
                    let log_prob = step.log_prob(i).ok_or_else(|| Lost("acting gave no log-probability".into()))?;
                    builder.push_traced(&row, i as u32, log_prob).map_err(bad)?;
                } else {
                    builder.push(&row).map_err(bad)?;
                }
            }
            for e in step.finished() {
                let lambda = e.lambda();
                builder.push_episode(Episode {
                    env_index: e.summary.env_index as u32,
                    lambda: lambda as f32,
                    reward_sum: e.summary.reward_sum,
                    cost_sum: e.summary.cost_sum,
                    indicator_cost_sum: e.summary.cost_indicator_sum,
                    length: e.summary.length,
                    goals: e.summary.goals_reached,
                    terminated: e.summary.terminated,
                });
                self.episodes += 1;
                self.metrics.episodes.inc();
                self.metrics.lambda.observe(lambda);
            }
            self.env_steps += n as u64;
            self.metrics.env_steps.inc_by(n as u64);
            let version = world.version;
            if rate_start.0.elapsed() > Duration::from_secs(5) {
                let rate = (self.env_steps - rate_start.1) as f64 / rate_start.0.elapsed().as_secs_f64();
                self.metrics.env_steps_per_s.set(rate);
                rate_start = (Instant::now(), self.env_steps);
            }

            if builder.is_full() {
                let batch = Arc::new(builder.take(actor_id, run_id, next_sequence, version));
                next_sequence += 1;
                if let Some(end) = self.ship(session, batch, max_in_flight)? {
                    return Ok(end);
                }
            }
            acks.clear();
            session.sink.poll(Duration::ZERO, &mut acks)?;
            if self.settle(&acks)? {
                return Ok(End::Budget);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    #[test]
    fn dropping_a_registrations_tasks_ends_them_where_dropping_a_handle_does_not() {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
        // Each task holds a sender until it ends: its channel closes when the task is gone.
        let spawn = || {
            let (tx, rx) = tokio::sync::mpsc::channel::<()>(1);
            let task = rt.spawn(async move {
                let _held = tx;
                std::future::pending::<()>().await;
            });
            (task, rx)
        };
        let recv = |mut rx: tokio::sync::mpsc::Receiver<()>, wait: Duration| {
            rt.block_on(async move { tokio::time::timeout(wait, rx.recv()).await })
        };
        let (task, rx) = spawn();
        drop(task);
        assert!(recv(rx, Duration::from_millis(200)).is_err(), "a dropped JoinHandle leaves its task running");
        let (task, rx) = spawn();
        drop(super::Tasks(vec![task]));
        assert_eq!(recv(rx, Duration::from_secs(5)).expect("closed in time"), None, "Tasks aborts on drop");
    }

    #[test]
    fn latencies_give_nearest_rank_quantiles_and_never_go_negative() {
        let mut l = super::Latencies::default();
        assert_eq!(l.quantile_ms(0.5), None);
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).expect("clock").as_millis() as u64;
        // Stamped in the future (clocks apart): 0, not a wrapped-around figure.
        l.record(now + 60_000);
        assert_eq!(l.quantile_ms(0.5), Some(0.0));
        l.ms = vec![40.0, 10.0, 30.0, 20.0];
        assert_eq!(l.quantile_ms(0.5), Some(20.0));
        assert_eq!(l.quantile_ms(0.99), Some(40.0));
        l.record(now.saturating_sub(250));
        assert!((0.25..1.0).contains(&l.last_s()), "{}", l.last_s());
    }
}
