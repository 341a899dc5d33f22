//! The DVAC-rs learner service.
//!
//! This crate owns the central process of a training cluster: the `dvac.v1.Learner` gRPC
//! service ([`service`]), the iceoryx2 shared-memory ingest ([`shm_ingest`]), the actor
//! registry, replay buffer (the trust-region baselines: their rollout or per-env replay) and
//! limiter ([`state`]), the training loop on its own thread with weight publication and
//! checkpoints, for DVAC and the SAC baselines or for CPO and OffTRC ([`trainer`]), the
//! Prometheus metrics ([`metrics`]) and the local cluster launcher ([`cluster`]).
//!
//! [`Learner::start`] takes already-bound listeners, so tests can start a learner in-process
//! on port 0; [`run`] adds a shutdown future and is what the binary calls.

pub mod cluster;
pub mod config;
pub mod metrics;
pub mod progress;
pub mod service;
pub mod shm_ingest;
pub mod soak;
pub mod state;
pub mod trainer;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dvac_agent::{Dvac, Replay, TrustAgent, checkpoint};
use dvac_proto::v1::learner_server::LearnerServer;
use serde::Serialize;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_stream::wrappers::TcpListenerStream;

use crate::config::LearnerConfig;
use crate::progress::ProgressLog;
use crate::service::LearnerService;
use crate::state::{Counters, Shared};
use crate::trainer::{Agent, TrainerOutcome};

/// Why the learner could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// The task is unknown.
    #[error("unknown task `{task}`; known tasks: {known}")]
    UnknownTask {
        /// The name asked for.
        task: String,
        /// The names there are.
        known: String,
    },
    /// The agent could not be built.
    #[error(transparent)]
    Agent(#[from] dvac_agent::AgentError),
    /// The checkpoint to resume from is unusable.
    #[error("cannot resume from {dir}: {source}")]
    Resume {
        /// The checkpoint directory.
        dir: PathBuf,
        /// Why.
        source: Box<checkpoint::CheckpointError>,
    },
    /// The shared-memory service could not be opened.
    #[error(transparent)]
    Shm(#[from] dvac_transport::shm::ShmError),
    /// A listener failed.
    #[error("listener: {0}")]
    Io(#[from] std::io::Error),
    /// The stored replay snapshot is unusable.
    #[error("cannot restore the replay from {path}: {reason}")]
    Replay {
        /// The snapshot file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The TLS certificate or key is unusable.
    #[error(transparent)]
    Tls(#[from] dvac_transport::grpc::TlsError),
    /// The training log (`service.progress_log`) cannot be created.
    #[error("cannot create the training log {path}: {source}")]
    ProgressLog {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A thread panicked.
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
    /// Training stopped on an error.
    #[error("training failed: {0}")]
    Training(String),
}

/// The learner's summary when it stops.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LearnerReport {
    /// Always `"done"`.
    pub learner: &'static str,
    /// Env steps over the whole run (including before a resume).
    pub env_steps: u64,
    /// Episodes reported.
    pub episodes: u64,
    /// Updates applied (whole run).
    pub updates: u64,
    /// Newest policy version.
    pub policy_version: u64,
    /// Transitions in the replay at the end.
    pub replay: usize,
    /// The last checkpoint.
    pub checkpoint: Option<PathBuf>,
    /// Where the metrics were served.
    pub metrics: String,
    /// Whether the env-step budget was reached.
    pub budget_reached: bool,
    /// Transitions accepted from each actor id.
    pub per_actor_transitions: Vec<(u64, u64)>,
    /// Seconds from this process's first update to its last.
    pub training_seconds: f64,
    /// Updates applied by this process.
    pub updates_here: u64,
}

/// A progress snapshot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Status {
    /// Env steps inserted (whole run).
    pub env_steps: u64,
    /// The budget (0: none).
    pub budget: u64,
    /// Updates (whole run).
    pub updates: u64,
    /// Episodes reported.
    pub episodes: u64,
    /// Mean reward sum of recent episodes.
    pub reward_sum: f64,
    /// Mean cost sum of recent episodes.
    pub cost_sum: f64,
    /// Newest policy version.
    pub policy_version: u64,
    /// Mean lag of the actors' latest batches, in versions.
    pub lag: f64,
    /// Connected actors.
    pub actors: usize,
}

/// What a learner resumed from: the checkpoint, its counters, and the rows of the replay it
/// restored (0 without `service.persist_replay`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Resumed {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// Updates the checkpoint holds.
    pub updates: u64,
    /// Env steps the checkpoint counted (with a persisted replay: the rows it had inserted).
    pub env_steps: u64,
    /// Rows of the replay restored.
    pub replay: usize,
}

/// A running learner.
pub struct Learner {
    shared: Arc<Shared>,
    trainer: Option<std::thread::JoinHandle<TrainerOutcome>>,
    shm: Option<std::thread::JoinHandle<()>>,
    shm_stop: Arc<AtomicBool>,
    grpc: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    metrics_server: tokio::task::JoinHandle<std::io::Result<()>>,
    gauges: tokio::task::JoinHandle<()>,
    shutdown: watch::Sender<bool>,
    grpc_addr: SocketAddr,
    metrics_addr: SocketAddr,
    base_updates: u64,
    resumed: Option<Resumed>,
}

pub(crate) async fn wait_true(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|&v| v).await;
}

/// Resumes from the newest checkpoint under the config's checkpoint directory, or starts fresh;
/// with `service.persist_replay` also returns the replay stored beside it.
fn build_agent(config: &LearnerConfig, obs: usize, act: usize) -> Result<Built, LearnerError> {
    if config.agent.algorithm.traits().trust_region() {
        let (agent, counters, from) = restore_or_new_trust(config, obs, act)?;
        let resumed = from.map(|checkpoint| Resumed {
            checkpoint,
            updates: agent.updates(),
            env_steps: counters.env_steps,
            replay: 0,
        });
        return Ok(Built { agent: Agent::TrustRegion(Box::new(agent)), counters, replay: None, resumed });
    }
    let (mut agent, counters, replay, from) = restore_or_new(config, obs, act)?;
    agent.set_threads(config.service.learner_threads)?;
    let resumed = from.map(|checkpoint| Resumed {
        checkpoint,
        updates: agent.updates(),
        env_steps: counters.env_steps,
        replay: replay.as_ref().map_or(0, Replay::len),
    });
    Ok(Built { agent: Agent::ActorCritic(Box::new(agent)), counters, replay, resumed })
}

/// The agent a learner starts with, fresh or resumed.
struct Built {
    agent: Agent,
    counters: Counters,
    replay: Option<Replay>,
    resumed: Option<Resumed>,
}

/// The newest checkpoint under the checkpoint directory, if any, checked against this run
/// (dimensions, networks, algorithm, task).
fn resumable(config: &LearnerConfig, obs: usize, act: usize) -> Result<Option<PathBuf>, LearnerError> {
    let dir = &config.service.checkpoint_dir;
    let resume_error = |source| LearnerError::Resume { dir: dir.clone(), source: Box::new(source) };
    let Some(path) = checkpoint::latest(dir).map_err(resume_error)? else { return Ok(None) };
    let manifest = checkpoint::read_manifest(&path).map_err(resume_error)?;
    checkpoint::check_compatible(&manifest, &config.agent, obs, act).map_err(resume_error)?;
    checkpoint::check_task(&path, &config.run.task).map_err(resume_error)?;
    Ok(Some(path))
}

/// The counters a checkpoint's manifest carries.
fn counters_of(manifest: &checkpoint::Manifest) -> Counters {
    let get = |k: &str| manifest.counters.get(k).copied().unwrap_or(0);
    Counters {
        env_steps: get(trainer::ENV_STEPS),
        episodes: get(trainer::EPISODES),
        policy_version: get(trainer::POLICY_VERSION),
    }
}

fn restore_or_new_trust(
    config: &LearnerConfig,
    obs: usize,
    act: usize,
) -> Result<(TrustAgent, Counters, Option<PathBuf>), LearnerError> {
    let horizon = config.run.horizon;
    match resumable(config, obs, act)? {
        Some(path) => {
            let (agent, manifest) = checkpoint::load_trust(&path, horizon).map_err(|source| LearnerError::Resume {
                dir: config.service.checkpoint_dir.clone(),
                source: Box::new(source),
            })?;
            let counters = counters_of(&manifest);
            tracing::info!(path = %path.display(), updates = agent.updates(), env_steps = counters.env_steps,
                policy_version = counters.policy_version, "resuming from checkpoint");
            Ok((agent, counters, Some(path)))
        }
        None => Ok((TrustAgent::new(config.agent.clone(), obs, act, horizon)?, Counters::default(), None)),
    }
}

fn restore_or_new(
    config: &LearnerConfig,
    obs: usize,
    act: usize,
) -> Result<(Dvac, Counters, Option<Replay>, Option<PathBuf>), LearnerError> {
    let dir = &config.service.checkpoint_dir;
    let resume_error = |source| LearnerError::Resume { dir: dir.clone(), source: Box::new(source) };
    match resumable(config, obs, act)? {
        Some(path) => {
            let (agent, manifest) = checkpoint::load(&path).map_err(resume_error)?;
            let counters = counters_of(&manifest);
            let snapshot = path.join(checkpoint::REPLAY_FILE);
            let replay = if config.service.persist_replay && snapshot.is_file() {
                let bytes = std::fs::read(&snapshot)?;
                let replay = Replay::from_safetensors(&bytes, obs, act, config.agent.replay_capacity)
                    .map_err(|e| LearnerError::Replay { path: snapshot.clone(), reason: e.to_string() })?;
                Some(replay)
            } else {
                None
            };
            tracing::info!(path = %path.display(), updates = agent.updates(), env_steps = counters.env_steps,
                policy_version = counters.policy_version, replay = replay.as_ref().map_or(0, Replay::len),
                "resuming from checkpoint");
            Ok((agent, counters, replay, Some(path)))
        }
        None => Ok((Dvac::new(config.agent.clone(), obs, act)?, Counters::default(), None, None)),
    }
}

impl Learner {
    /// Starts every part of the learner on the given listeners: gRPC (with the health service)
    /// on `grpc`, `/metrics` on `metrics`, the shared-memory ingest when enabled, and the
    /// training thread. Resumes from the checkpoint directory when it holds a checkpoint.
    ///
    /// # Errors
    /// [`LearnerError`] for an unknown task, an unusable checkpoint or a shared-memory failure.
    pub async fn start(config: LearnerConfig, grpc: TcpListener, metrics: TcpListener) -> Result<Self, LearnerError> {
        let (obs, act) = dvac_core::task_dims(&config.run.task).ok_or_else(|| LearnerError::UnknownTask {
            task: config.run.task.clone(),
            known: dvac_core::task_names(),
        })?;
        let Built { agent, counters, replay, resumed } = build_agent(&config, obs, act)?;
        let base_updates = agent.updates();
        let mut progress = match &config.service.progress_log {
            Some(path) => Some(
                ProgressLog::create(path, config.service.eval_curve.as_deref())
                    .map_err(|source| LearnerError::ProgressLog { path: path.clone(), source })?,
            ),
            None => None,
        };
        let started = Instant::now();
        let learner_run_id = rand::random::<u64>().max(1);
        let shared = Arc::new(Shared::new(config, obs, act, counters, learner_run_id));
        // Actors registering before the first publication act with the agent's prior too.
        shared.set_acting_prior(agent.acting_prior());
        if let Some(replay) = replay {
            shared.restore_replay(replay);
        }
        shared.metrics.updates.inc_by(base_updates);
        shared.metrics.env_steps.inc_by(counters.env_steps);
        shared.metrics.episodes.inc_by(counters.episodes);

        let shm_stop = Arc::new(AtomicBool::new(false));
        let shm = if shared.config.service.shared_memory {
            Some(shm_ingest::start(Arc::clone(&shared), Arc::clone(&shm_stop))?)
        } else {
            None
        };
        let (shutdown, shutdown_rx) = watch::channel(false);

        let grpc_addr = grpc.local_addr()?;
        let metrics_addr = metrics.local_addr()?;
        let service = LearnerService::new(Arc::clone(&shared), shm.is_some(), shutdown_rx.clone());
        let max_bytes = shared.config.service.max_message_bytes;
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_serving::<LearnerServer<LearnerService>>().await;
        // Keepalive at half the actor timeout: an actor cut off by the network loses its
        // connection, and with it its streams, within the timeout, and is declared gone.
        let keepalive = Duration::from_secs_f64(shared.config.service.actor_timeout_s / 2.0);
        let server = dvac_transport::grpc::server(shared.config.service.tls().as_ref(), keepalive)?
            .add_service(health_service)
            .add_service(tonic::service::interceptor::InterceptedService::new(
                LearnerServer::new(service).max_decoding_message_size(max_bytes),
                service::authenticator(Arc::clone(&shared)),
            ))
            .serve_with_incoming_shutdown(TcpListenerStream::new(grpc), wait_true(shutdown_rx.clone()));
        let grpc = tokio::spawn(server);
        let metrics_server = tokio::spawn(dvac_transport::telemetry::serve_metrics(
            metrics,
            shared.metrics.registry.clone(),
            wait_true(shutdown_rx),
        ));

        // Gauges that are states rather than events, refreshed every second, with a line of the
        // training log; a status line every 30 s for the logs. The log's last line comes after
        // the trainer has stopped, so it holds the final counts.
        let gauges_shared = Arc::clone(&shared);
        let mut gauges_stop = shutdown.subscribe();
        let gauges = tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            let mut n = 0u64;
            let updates = |s: &Shared| base_updates + s.updates_here();
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = gauges_stop.wait_for(|&v| v) => break,
                }
                if let Some(log) = &mut progress {
                    log.write(&gauges_shared, updates(&gauges_shared), started.elapsed().as_secs_f64());
                }
                gauges_shared.reap();
                let actors = gauges_shared.connected_actors();
                n += 1;
                if n.is_multiple_of(30) {
                    let c = gauges_shared.counters();
                    let recent = gauges_shared.recent();
                    tracing::info!(
                        env_steps = c.env_steps,
                        updates = gauges_shared.metrics.updates.get(),
                        policy_version = c.policy_version,
                        actors,
                        reward = recent.reward_sum,
                        cost = recent.cost_sum,
                        "status"
                    );
                }
            }
            if let Some(log) = &mut progress {
                log.write(&gauges_shared, updates(&gauges_shared), started.elapsed().as_secs_f64());
            }
        });
        let trainer_shared = Arc::clone(&shared);
        let trainer = std::thread::Builder::new()
            .name("dvac-trainer".into())
            .spawn(move || trainer::run(&trainer_shared, agent))?;
        tracing::info!(grpc = %grpc_addr, metrics = %metrics_addr, shm = shm.is_some(),
            task = %shared.config.run.task, "learner started");
        Ok(Self {
            shared,
            trainer: Some(trainer),
            shm,
            shm_stop,
            grpc,
            metrics_server,
            gauges,
            shutdown,
            grpc_addr,
            metrics_addr,
            base_updates,
            resumed,
        })
    }

    /// What this learner resumed from, if it did.
    pub fn resumed(&self) -> Option<&Resumed> {
        self.resumed.as_ref()
    }

    /// The shared state (for tests and the launcher).
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }

    /// The gRPC address.
    pub fn grpc_addr(&self) -> SocketAddr {
        self.grpc_addr
    }

    /// The metrics address.
    pub fn metrics_addr(&self) -> SocketAddr {
        self.metrics_addr
    }

    /// A progress snapshot.
    pub fn status(&self) -> Status {
        let counters = self.shared.counters();
        let recent = self.shared.recent();
        Status {
            env_steps: counters.env_steps,
            budget: self.shared.config.run.env_steps,
            updates: self.base_updates + self.shared.updates_here(),
            episodes: counters.episodes,
            reward_sum: recent.reward_sum,
            cost_sum: recent.cost_sum,
            policy_version: counters.policy_version,
            lag: self.shared.mean_lag(),
            actors: self.shared.connected_actors(),
        }
    }

    /// Resolves when the run is complete: the budget is reached, training caught up with it,
    /// and the actors have closed their streams (or 10 s have passed). Never resolves without a
    /// budget.
    pub async fn finished(&self) {
        let mut done_since: Option<Instant> = None;
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if !self.shared.training_done() {
                done_since = None;
                continue;
            }
            let since = *done_since.get_or_insert_with(Instant::now);
            let streams_open = self.shared.open_streams() > 0;
            if !streams_open || since.elapsed() > Duration::from_secs(10) {
                return;
            }
        }
    }

    /// Stops training (final checkpoint and weights), the ingest and the servers.
    ///
    /// # Errors
    /// A panicked thread or a training error.
    pub async fn shutdown(mut self) -> Result<LearnerReport, LearnerError> {
        self.shared.stop();
        let outcome = match self.trainer.take() {
            Some(handle) => tokio::task::spawn_blocking(move || handle.join())
                .await
                .map_err(|_| LearnerError::Panicked("trainer"))?
                .map_err(|_| LearnerError::Panicked("trainer"))?,
            None => return Err(LearnerError::Panicked("trainer")),
        };
        self.shm_stop.store(true, Ordering::Release);
        if let Some(handle) = self.shm.take() {
            tokio::task::spawn_blocking(move || handle.join())
                .await
                .map_err(|_| LearnerError::Panicked("shm ingest"))?
                .map_err(|_| LearnerError::Panicked("shm ingest"))?;
        }
        let _ = self.shutdown.send(true);
        for (name, task) in [("grpc", &mut self.grpc)] {
            if tokio::time::timeout(Duration::from_secs(5), &mut *task).await.is_err() {
                tracing::warn!(server = name, "server did not stop within 5 s; aborted");
                task.abort();
            }
        }
        if tokio::time::timeout(Duration::from_secs(5), &mut self.metrics_server).await.is_err() {
            self.metrics_server.abort();
        }
        // The training log's final line.
        if tokio::time::timeout(Duration::from_secs(5), &mut self.gauges).await.is_err() {
            self.gauges.abort();
        }
        let counters = self.shared.counters();
        let report = LearnerReport {
            learner: "done",
            env_steps: counters.env_steps,
            episodes: counters.episodes,
            updates: outcome.updates,
            policy_version: counters.policy_version,
            replay: self.shared.replay_len(),
            checkpoint: outcome.checkpoint,
            metrics: format!("http://{}/metrics", self.metrics_addr),
            budget_reached: self.shared.budget_reached(),
            per_actor_transitions: self.shared.per_actor_transitions(),
            training_seconds: self.shared.training_seconds(),
            updates_here: self.shared.updates_here(),
        };
        match outcome.error {
            Some(e) => Err(LearnerError::Training(e)),
            None => Ok(report),
        }
    }
}

/// Runs a learner until `shutdown` resolves or the run completes, then stops it cleanly;
/// `on_started` sees it once it serves (e.g. to print its addresses).
///
/// # Errors
/// As [`Learner::start`] and [`Learner::shutdown`].
pub async fn run(
    config: LearnerConfig,
    grpc: TcpListener,
    metrics: TcpListener,
    shutdown: impl Future<Output = ()>,
    on_started: impl FnOnce(&Learner),
) -> Result<LearnerReport, LearnerError> {
    let learner = Learner::start(config, grpc, metrics).await?;
    on_started(&learner);
    tokio::select! {
        () = shutdown => tracing::info!("shutdown requested"),
        () = learner.finished() => tracing::info!("budget reached and trained"),
    }
    learner.shutdown().await
}
