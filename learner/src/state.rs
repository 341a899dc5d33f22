//! The learner's shared state: the actor registry, the replay buffer, the samples-per-insert
//! limiter and the one ingest path every transport's batches go through.
//!
//! Ingest is two-phase: [`Shared::check`] refuses a batch that is malformed or not from the
//! actor's current registration (nothing is stored), then the transport waits until
//! [`Shared::may_insert`] admits it (flow control: actors are slowed, nothing is dropped), then
//! [`Shared::commit`] re-checks the identity under the lock and inserts the whole batch.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use dvac_agent::replay::Columns;
use dvac_agent::{LambdaPrior, Pace, Replay};
use dvac_proto::v1::PolicyWeights;
use dvac_transport::TransportKind;
use dvac_transport::batch::{self, BatchView, Reject, RejectReason, Shape};
use tokio::sync::{Notify, watch};

use crate::config::LearnerConfig;
use crate::metrics::{Metrics, lambda_bucket};

/// What a registration was.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Registration {
    /// An actor id not seen before (or whose slot was reused).
    New,
    /// A known id under a new run id: the actor restarted; its open episodes were dropped.
    Restart,
    /// A known id under its current run id: the actor reconnected.
    Reconnect,
}

impl Registration {
    /// The `outcome` label of `dvac_registrations_total`.
    pub fn label(self) -> &'static str {
        match self {
            Registration::New => "new",
            Registration::Restart => "restart",
            Registration::Reconnect => "reconnect",
        }
    }
}

/// Why a registration was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RegisterError {
    /// `service.max_actors` live actors are connected.
    #[error("{max} actors are connected, the configured maximum (service.max_actors)")]
    TooManyActors {
        /// The limit.
        max: usize,
    },
}

/// The kinds of gRPC streams `service.max_streams` limits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StreamKind {
    /// `StreamTransitions`.
    Transitions = 0,
    /// `Weights`.
    Weights = 1,
}

impl StreamKind {
    /// The metric label.
    pub fn label(self) -> &'static str {
        match self {
            StreamKind::Transitions => "transitions",
            StreamKind::Weights => "weights",
        }
    }
}

/// A taken stream slot; dropping it frees the slot.
pub struct StreamSlot {
    shared: Arc<Shared>,
    kind: StreamKind,
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.shared.streams[self.kind as usize].fetch_sub(1, Ordering::AcqRel);
        self.shared.metrics.open_streams.with_label_values(&[self.kind.label()]).dec();
    }
}

/// One registered actor.
#[derive(Clone, Debug)]
pub struct ActorEntry {
    /// Current run id.
    pub run_id: u64,
    /// Sequence number the next batch must carry.
    pub next_sequence: u64,
    /// Policy version of its latest batch.
    pub acting_version: u64,
    /// When it last registered or delivered a batch.
    pub last_seen: Instant,
    /// Open gRPC transition streams.
    pub open_streams: u32,
    /// Transitions accepted from it (all runs).
    pub transitions: u64,
    /// Transitions accepted from its current run.
    pub run_transitions: u64,
    /// Per env of the current run: transitions since that env's last episode end. The actor
    /// steps its envs in lockstep and writes one row per env per step, so row `k` of a run
    /// belongs to env `k mod envs`.
    pub open_rows: Vec<u32>,
    /// Rows accepted in the current run.
    pub run_rows: u64,
    /// Declared gone: no open stream and no batch within the actor timeout.
    pub gone: bool,
}

impl ActorEntry {
    fn new(run_id: u64, envs: usize) -> Self {
        Self {
            run_id,
            next_sequence: 0,
            acting_version: 0,
            last_seen: Instant::now(),
            open_streams: 0,
            transitions: 0,
            run_transitions: 0,
            open_rows: vec![0; envs],
            run_rows: 0,
            gone: false,
        }
    }

    /// Episodes of the current run in progress (at least one transition since their env's
    /// last episode end); forgets them, as their run is over.
    fn drop_partial_episodes(&mut self) -> u64 {
        let open = self.open_rows.iter().filter(|&&n| n > 0).count() as u64;
        self.open_rows.iter_mut().for_each(|n| *n = 0);
        self.run_rows = 0;
        open
    }

    fn is_live(&self, timeout: Duration) -> bool {
        !self.gone && (self.open_streams > 0 || self.last_seen.elapsed() < timeout)
    }
}

/// Counters that survive a restart through checkpoints.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Transitions inserted over the whole run.
    pub env_steps: u64,
    /// Episodes reported.
    pub episodes: u64,
    /// Newest published policy version.
    pub policy_version: u64,
}

/// Recent episode statistics for progress lines.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Recent {
    /// Mean reward sum of recent episodes.
    pub reward_sum: f64,
    /// Mean cost sum of recent episodes.
    pub cost_sum: f64,
    /// Episodes averaged (at most [`RECENT_EPISODES`]).
    pub episodes: usize,
}

/// Episodes averaged in [`Recent`].
pub const RECENT_EPISODES: usize = 20;

/// What a successful commit answers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ack {
    /// The batch's sequence.
    pub sequence: u64,
    /// Transitions inserted.
    pub accepted: u32,
    /// Newest published policy version.
    pub policy_version: u64,
    /// The run's budget is reached: the actor should stop.
    pub stop: bool,
}

pub(crate) struct Inner {
    pub replay: Replay,
    pub actors: HashMap<u64, ActorEntry>,
    pub counters: Counters,
    recent: std::collections::VecDeque<(f64, f64)>,
    /// SAC-PID: episode cost sums the controller has not seen yet.
    episode_costs: Vec<f64>,
    /// The acting prior of the latest publication, where it is not the configured one.
    acting: Option<LambdaPrior>,
}

/// State shared by the gRPC service, the shared-memory ingest thread and the training thread.
pub struct Shared {
    /// The config.
    pub config: LearnerConfig,
    /// What batches must fit.
    pub shape: Shape,
    /// Metrics.
    pub metrics: Metrics,
    /// A fresh random id of this learner process.
    pub learner_run_id: u64,
    inner: Mutex<Inner>,
    /// Signalled when transitions are inserted (wakes the training loop).
    pub(crate) inserted: Condvar,
    /// Notified after updates (wakes inserts waiting on the limiter).
    pub(crate) updated: Notify,
    /// Updates applied during this process's lifetime (the limiter's count).
    updates_here: AtomicU64,
    /// Env steps inserted during this process's lifetime.
    steps_here: AtomicU64,
    /// Set when the training loop must stop.
    pub(crate) stopping: AtomicBool,
    /// The newest published weights.
    pub(crate) weights: watch::Sender<Arc<PolicyWeights>>,
    started: Instant,
    first_update_ns: AtomicU64,
    last_update_ns: AtomicU64,
    /// Open streams by [`StreamKind`].
    streams: [std::sync::atomic::AtomicUsize; 2],
}

impl Shared {
    /// State for `config`, networks of `obs_dim`/`act_dim`, continuing from `counters`.
    pub fn new(config: LearnerConfig, obs_dim: usize, act_dim: usize, counters: Counters, learner_run_id: u64) -> Self {
        let shape =
            Shape { obs_dim, act_dim, max_count: config.service.batch_transitions, envs: config.run.envs_per_actor };
        let replay = Replay::new(obs_dim, act_dim, config.agent.replay_capacity);
        let metrics = Metrics::new();
        metrics.policy_version.set(counters.policy_version as i64);
        let (weights, _) = watch::channel(Arc::new(PolicyWeights::default()));
        Self {
            shape,
            metrics,
            learner_run_id,
            inner: Mutex::new(Inner {
                replay,
                actors: HashMap::new(),
                counters,
                recent: std::collections::VecDeque::new(),
                episode_costs: Vec::new(),
                acting: None,
            }),
            inserted: Condvar::new(),
            updated: Notify::new(),
            updates_here: AtomicU64::new(0),
            steps_here: AtomicU64::new(0),
            stopping: AtomicBool::new(false),
            weights,
            config,
            started: Instant::now(),
            first_update_ns: AtomicU64::new(u64::MAX),
            last_update_ns: AtomicU64::new(0),
            streams: Default::default(),
        }
    }

    pub(crate) fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock cannot leave the replay half-written (inserts are
        // row-atomic), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The counters now.
    pub fn counters(&self) -> Counters {
        self.lock().counters
    }

    /// Replaces the (empty) replay with one restored from a checkpoint. Training still warms
    /// up on new transitions before it updates (the limiter counts this process's inserts).
    pub fn restore_replay(&self, replay: Replay) {
        let len = replay.len();
        self.lock().replay = replay;
        self.metrics.replay_size.set(len as i64);
    }

    /// Transitions in the replay.
    pub fn replay_len(&self) -> usize {
        self.lock().replay.len()
    }

    /// Transitions accepted from each actor id so far.
    pub fn per_actor_transitions(&self) -> Vec<(u64, u64)> {
        let mut v: Vec<_> = self.lock().actors.iter().map(|(&id, a)| (id, a.transitions)).collect();
        v.sort_unstable();
        v
    }

    /// Transitions accepted from run `run_id` of `actor_id`, while it is the actor's current run.
    pub fn run_transitions(&self, actor_id: u64, run_id: u64) -> Option<u64> {
        self.lock().actors.get(&actor_id).filter(|a| a.run_id == run_id).map(|a| a.run_transitions)
    }

    /// Mean reward and cost of the latest episodes.
    pub fn recent(&self) -> Recent {
        let inner = self.lock();
        let n = inner.recent.len();
        if n == 0 {
            return Recent::default();
        }
        let (r, c) = inner.recent.iter().fold((0.0, 0.0), |(r, c), &(a, b)| (r + a, c + b));
        Recent { reward_sum: r / n as f64, cost_sum: c / n as f64, episodes: n }
    }

    /// Mean policy lag of the actors' latest batches.
    pub fn mean_lag(&self) -> f64 {
        let inner = self.lock();
        let version = inner.counters.policy_version;
        let lags: Vec<u64> = inner.actors.values().map(|a| version.saturating_sub(a.acting_version)).collect();
        if lags.is_empty() { 0.0 } else { lags.iter().sum::<u64>() as f64 / lags.len() as f64 }
    }

    /// Seconds from this process's first update to its latest (0 before two updates).
    pub fn training_seconds(&self) -> f64 {
        let first = self.first_update_ns.load(Ordering::Acquire);
        let last = self.last_update_ns.load(Ordering::Acquire);
        if first == u64::MAX { 0.0 } else { last.saturating_sub(first) as f64 * 1e-9 }
    }

    /// Updates applied in this process.
    pub fn updates_here(&self) -> u64 {
        self.updates_here.load(Ordering::Acquire)
    }

    pub(crate) fn add_update(&self) {
        let now = self.started.elapsed().as_nanos() as u64;
        let _ = self.first_update_ns.compare_exchange(u64::MAX, now, Ordering::AcqRel, Ordering::Acquire);
        self.last_update_ns.store(now, Ordering::Release);
        self.updates_here.fetch_add(1, Ordering::AcqRel);
        self.updated.notify_waiters();
    }

    /// The pace of this process's updates: the warm-up (and never before one batch is stored),
    /// then `updates_per_env_step`.
    fn pace(&self) -> Pace {
        let agent = &self.config.agent;
        Pace {
            warmup: agent.warmup_steps.max(agent.batch_size as u64),
            updates_per_env_step: agent.updates_per_env_step,
        }
    }

    /// Whether the training loop may apply another update: `updates < ratio × (steps − warm-up)`
    /// (both counted in this process, so a resumed run with an empty replay warms up again).
    pub fn may_update(&self) -> bool {
        let steps = self.steps_here.load(Ordering::Acquire);
        self.updates_here() < self.pace().updates_due(steps)
    }

    /// Whether `n` more transitions may be inserted now: inserts may run ahead of what the
    /// updates consumed by at most `insert_slack_env_steps` (Reverb's sample-to-insert ratio
    /// with an error buffer). Never blocks during warm-up.
    pub fn may_insert(&self, n: usize) -> bool {
        let steps = self.steps_here.load(Ordering::Acquire) + n as u64;
        let allowed =
            self.pace().env_steps_consumed(self.updates_here()) + self.config.service.insert_slack_env_steps as f64;
        steps as f64 <= allowed
    }

    /// Whether the env-step budget is reached.
    pub fn budget_reached(&self) -> bool {
        let budget = self.config.run.env_steps;
        budget > 0 && self.counters().env_steps >= budget
    }

    /// Whether the run is complete: budget reached and training caught up with it.
    pub fn training_done(&self) -> bool {
        self.budget_reached() && !self.may_update()
    }

    /// Identity and content checks of `view` (nothing is stored).
    ///
    /// # Errors
    /// The [`Reject`] to answer.
    pub fn check(&self, view: &BatchView<'_>) -> Result<(), Reject> {
        self.check_identity(&self.lock(), view)?;
        batch::validate(view, &self.shape)
    }

    fn check_identity(&self, inner: &Inner, view: &BatchView<'_>) -> Result<(), Reject> {
        let Some(actor) = inner.actors.get(&view.actor_id) else {
            return Err(Reject::new(RejectReason::UnknownActor, format!("actor {} is not registered", view.actor_id)));
        };
        if actor.run_id != view.run_id {
            return Err(Reject::new(
                RejectReason::StaleRun,
                format!("run {} of actor {} was replaced by run {}", view.run_id, view.actor_id, actor.run_id),
            ));
        }
        if actor.next_sequence != view.sequence {
            return Err(Reject::new(
                RejectReason::OutOfOrder,
                format!("sequence {} but {} expected", view.sequence, actor.next_sequence),
            ));
        }
        Ok(())
    }

    /// Counts a refused batch.
    pub fn count_reject(&self, reason: RejectReason) {
        self.metrics.rejected.with_label_values(&[reason.label()]).inc();
    }

    /// Inserts a checked batch into the replay (all of it, or nothing when the identity changed
    /// meanwhile) and records its episodes; `bytes` is its encoded size.
    ///
    /// # Errors
    /// A [`Reject`] when the actor re-registered between check and commit.
    pub fn commit(&self, view: &BatchView<'_>, transport: TransportKind, bytes: usize) -> Result<Ack, Reject> {
        let mut inner = self.lock();
        self.check_identity(&inner, view)?;
        let flags = view.terminated;
        let columns = Columns {
            obs: view.obs,
            action: view.action,
            reward: view.reward,
            cost: view.cost,
            next_obs: view.next_obs,
            terminated: |i| flags.get(i).unwrap_or(false),
            lambda: view.lambda,
        };
        if let Err(e) = inner.replay.insert_columns(&columns) {
            // Validated before; the replay re-checks and refuses without storing anything.
            return Err(Reject::new(RejectReason::WrongDims, e.to_string()));
        }
        let n = view.count as u64;
        let version = inner.counters.policy_version;
        inner.counters.env_steps += n;
        inner.counters.episodes += view.episodes.len() as u64;
        for e in &view.episodes {
            if self.config.agent.algorithm.traits().controls_lambda {
                inner.episode_costs.push(e.cost_sum);
            }
            inner.recent.push_back((e.reward_sum, e.cost_sum));
            if inner.recent.len() > RECENT_EPISODES {
                inner.recent.pop_front();
            }
            let bucket = lambda_bucket(f64::from(e.lambda));
            self.metrics.episode_reward.observe(e.reward_sum);
            self.metrics.episode_cost.observe(e.cost_sum);
            self.metrics.episode_reward_by_lambda.with_label_values(&[bucket]).observe(e.reward_sum);
            self.metrics.episode_cost_by_lambda.with_label_values(&[bucket]).observe(e.cost_sum);
        }
        let replay_len = inner.replay.len();
        if let Some(actor) = inner.actors.get_mut(&view.actor_id) {
            actor.next_sequence += 1;
            actor.acting_version = view.policy_version;
            actor.last_seen = Instant::now();
            actor.transitions += n;
            actor.run_transitions += n;
            actor.gone = false;
            let envs = actor.open_rows.len().max(1);
            for i in 0..view.count {
                let env = ((actor.run_rows + i as u64) % envs as u64) as usize;
                let ended = flags.get(i).unwrap_or(false) || view.truncated.get(i).unwrap_or(false);
                if let Some(open) = actor.open_rows.get_mut(env) {
                    *open = if ended { 0 } else { open.saturating_add(1) };
                }
            }
            actor.run_rows += n;
        }
        let stop = self.config.run.env_steps > 0 && inner.counters.env_steps >= self.config.run.env_steps;
        drop(inner);

        self.steps_here.fetch_add(n, Ordering::AcqRel);
        self.inserted.notify_all();
        let m = &self.metrics;
        m.env_steps.inc_by(n);
        m.episodes.inc_by(view.episodes.len() as u64);
        m.replay_size.set(replay_len as i64);
        m.transitions_received.with_label_values(&[transport.label()]).inc_by(n);
        m.bytes_received.with_label_values(&[transport.label()]).inc_by(bytes as u64);
        m.actor_policy_lag
            .with_label_values(&[&view.actor_id.to_string()])
            .set(version.saturating_sub(view.policy_version) as i64);
        Ok(Ack { sequence: view.sequence, accepted: view.count as u32, policy_version: version, stop })
    }

    /// Waits (asynchronously) until `n` transitions may be inserted, counting the wait.
    pub async fn admit(&self, n: usize) {
        if self.may_insert(n) {
            return;
        }
        let start = Instant::now();
        self.metrics.limiter_insert_waits.inc();
        loop {
            let notified = self.updated.notified();
            if self.may_insert(n) || self.stopping.load(Ordering::Acquire) {
                break;
            }
            // The timeout covers a notification that raced with the check above.
            let _ = tokio::time::timeout(Duration::from_millis(20), notified).await;
        }
        self.metrics.limiter_insert_wait_seconds.inc_by(start.elapsed().as_secs_f64());
    }

    /// Registers `actor_id` under `run_id`.
    ///
    /// # Errors
    /// [`RegisterError::TooManyActors`] when the actor limit is reached.
    pub fn register(&self, actor_id: u64, run_id: u64) -> Result<Registration, RegisterError> {
        let timeout = self.actor_timeout();
        let mut inner = self.lock();
        let max = self.config.service.max_actors;
        let envs = self.shape.envs;
        let mut dropped = 0;
        let outcome = match inner.actors.get_mut(&actor_id) {
            Some(entry) if entry.run_id == run_id => {
                entry.next_sequence = 0;
                entry.last_seen = Instant::now();
                entry.gone = false;
                Registration::Reconnect
            }
            Some(entry) => {
                // A new run of a known id: the previous run is over, its open episodes with it.
                if !entry.gone {
                    dropped = entry.drop_partial_episodes();
                    self.metrics.actors_gone.inc();
                }
                entry.run_id = run_id;
                entry.next_sequence = 0;
                entry.run_rows = 0;
                entry.run_transitions = 0;
                entry.last_seen = Instant::now();
                entry.gone = false;
                Registration::Restart
            }
            None => {
                let live = inner.actors.values().filter(|a| a.is_live(timeout)).count();
                if live >= max {
                    return Err(RegisterError::TooManyActors { max });
                }
                if inner.actors.len() >= max {
                    // Reuse the slot of the actor gone longest.
                    let oldest = inner
                        .actors
                        .iter()
                        .filter(|(_, a)| !a.is_live(timeout))
                        .min_by_key(|(_, a)| a.last_seen)
                        .map(|(&id, _)| id);
                    if let Some(id) = oldest {
                        inner.actors.remove(&id);
                    }
                }
                inner.actors.insert(actor_id, ActorEntry::new(run_id, envs));
                Registration::New
            }
        };
        drop(inner);
        self.metrics.partial_episodes_dropped.inc_by(dropped);
        if dropped > 0 || outcome == Registration::Restart {
            tracing::warn!(
                actor = actor_id,
                run = run_id,
                dropped_partial_episodes = dropped,
                "actor restarted under a new run id; its previous run's open episodes are dropped"
            );
        }
        self.connected_actors();
        Ok(outcome)
    }

    fn actor_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.config.service.actor_timeout_s)
    }

    /// Declares gone every actor with no open stream and no batch within the actor timeout,
    /// counting its episodes in progress as dropped; returns how many went. The learner calls
    /// it every second; training goes on regardless.
    pub fn reap(&self) -> usize {
        let timeout = self.actor_timeout();
        let mut gone = Vec::new();
        {
            let mut inner = self.lock();
            for (&id, a) in inner.actors.iter_mut() {
                if !a.gone && !a.is_live(timeout) {
                    a.gone = true;
                    gone.push((id, a.drop_partial_episodes()));
                }
            }
        }
        for &(id, dropped) in &gone {
            self.metrics.actors_gone.inc();
            self.metrics.partial_episodes_dropped.inc_by(dropped);
            tracing::warn!(
                actor = id,
                dropped_partial_episodes = dropped,
                timeout_s = timeout.as_secs_f64(),
                "actor gone: no stream and no batch within the timeout"
            );
        }
        gone.len()
    }

    /// Whether `run_id` is the current run of `actor_id`.
    pub fn is_current(&self, actor_id: u64, run_id: u64) -> bool {
        self.lock().actors.get(&actor_id).is_some_and(|a| a.run_id == run_id)
    }

    /// Records a gRPC stream of `actor_id` opening (`+1`) or closing (`-1`).
    pub fn stream_opened(&self, actor_id: u64, opened: bool) {
        if let Some(a) = self.lock().actors.get_mut(&actor_id) {
            a.open_streams = if opened { a.open_streams + 1 } else { a.open_streams.saturating_sub(1) };
        }
        self.connected_actors();
    }

    /// Takes one of the `service.max_streams` slots of `kind` (`transitions` or `weights`),
    /// released when the guard drops; `None` (counted) when all are taken.
    pub fn open_stream(self: &Arc<Self>, kind: StreamKind) -> Option<StreamSlot> {
        let max = self.config.service.max_streams;
        let counter = &self.streams[kind as usize];
        let taken = counter.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < max).then_some(n + 1));
        if taken.is_err() {
            self.metrics.streams_refused.inc();
            return None;
        }
        self.metrics.open_streams.with_label_values(&[kind.label()]).inc();
        Some(StreamSlot { shared: Arc::clone(self), kind })
    }

    /// Open gRPC transition streams over all actors.
    pub fn open_streams(&self) -> u32 {
        self.lock().actors.values().map(|a| a.open_streams).sum()
    }

    /// Actors with an open stream or a batch within the actor timeout; also sets the gauge.
    pub fn connected_actors(&self) -> usize {
        let timeout = self.actor_timeout();
        let n = self.lock().actors.values().filter(|a| a.is_live(timeout)).count();
        self.metrics.connected_actors.set(n as i64);
        n
    }

    /// Publishes new weights as the next policy version, with the prior actors act with from
    /// their next episode where it is not the configured one ([`Dvac::acting_prior`]: the
    /// baselines' one λ, DVAC's opening curriculum); returns the version. The training loop
    /// calls it; tools and benchmarks may too.
    ///
    /// [`Dvac::acting_prior`]: dvac_agent::Dvac::acting_prior
    pub fn publish(&self, updates: u64, safetensors: Vec<u8>, acting: Option<LambdaPrior>) -> u64 {
        let (lambda, lambda_max) = match &acting {
            Some(LambdaPrior::Fixed { lambda }) => (Some(*lambda), None),
            Some(other) => (None, Some(other.lambda_max())),
            None => (None, None),
        };
        let version = {
            let mut inner = self.lock();
            inner.counters.policy_version += 1;
            inner.acting = acting;
            inner.counters.policy_version
        };
        self.weights.send_replace(Arc::new(PolicyWeights { version, updates, safetensors, lambda, lambda_max }));
        self.metrics.policy_version.set(version as i64);
        self.metrics.weights_published.inc();
        version
    }

    /// Sets the acting prior registering actors get before the first publication (the
    /// agent's, from [`dvac_agent::Dvac::acting_prior`]).
    pub fn set_acting_prior(&self, acting: Option<LambdaPrior>) {
        self.lock().acting = acting;
    }

    /// The acting prior of the latest publication, or of [`Shared::set_acting_prior`] before
    /// it (`None`: the configured prior).
    pub fn acting_prior(&self) -> Option<LambdaPrior> {
        self.lock().acting.clone()
    }

    /// The episode cost sums measured since the last call, oldest first, for SAC-PID's
    /// controller (always empty for the other algorithms).
    pub fn take_episode_costs(&self) -> Vec<f64> {
        std::mem::take(&mut self.lock().episode_costs)
    }

    /// A receiver of published weights.
    pub fn subscribe_weights(&self) -> watch::Receiver<Arc<PolicyWeights>> {
        self.weights.subscribe()
    }

    /// Runs `f` with the replay (locked).
    pub(crate) fn with_replay<T>(&self, f: impl FnOnce(&Replay) -> T) -> T {
        f(&self.lock().replay)
    }

    /// Waits up to `timeout` for new transitions (the training loop's idle wait).
    pub(crate) fn wait_inserted(&self, timeout: Duration) {
        let guard = self.lock();
        let _ = self.inserted.wait_timeout(guard, timeout);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dvac_core::Transition;
    use dvac_transport::batch::BatchBuilder;

    fn shared(ratio: f64) -> Shared {
        let mut config = LearnerConfig::default();
        config.agent.warmup_steps = 100;
        config.agent.batch_size = 10;
        config.agent.updates_per_env_step = ratio;
        config.service.batch_transitions = 50;
        config.service.insert_slack_env_steps = 100;
        config.run.env_steps = 300;
        Shared::new(config, 2, 1, Counters::default(), 1)
    }

    fn batch(actor: u64, run: u64, seq: u64, n: usize) -> dvac_proto::v1::TransitionBatch {
        steps(actor, run, seq, 1, n, None)
    }

    #[test]
    fn the_limiter_holds_updates_per_env_step_within_the_slack() {
        let s = shared(0.5);
        s.register(1, 7).expect("register");
        let mut seq = 0;
        // Warm-up (100) plus slack (100) may be inserted before any update.
        while s.may_insert(50) {
            let m = batch(1, 7, seq, 50);
            let view = BatchView::from_proto(&m);
            s.check(&view).expect("valid");
            s.commit(&view, TransportKind::Grpc, 0).expect("commit");
            seq += 1;
        }
        assert_eq!(s.counters().env_steps, 200, "warm-up + slack");
        // 100 steps past warm-up at 0.5 updates per step: 50 updates are due, then no more.
        let mut updates = 0;
        while s.may_update() {
            s.add_update();
            updates += 1;
        }
        assert_eq!(updates, 50);
        assert!(s.may_insert(50), "after the updates, inserts are admitted again");
        assert!(!s.budget_reached());
    }

    /// A batch of `steps` lockstep steps of `envs` envs, one row per env per step as the actor
    /// writes them; `end = Some((env, step))` truncates that env's episode at that step.
    fn steps(
        actor: u64,
        run: u64,
        seq: u64,
        envs: usize,
        steps: usize,
        end: Option<(usize, usize)>,
    ) -> dvac_proto::v1::TransitionBatch {
        let mut b = BatchBuilder::new(2, 1, envs * steps);
        for step in 0..steps {
            for env in 0..envs {
                b.push(&Transition {
                    obs: &[0.1, 0.2],
                    action: &[0.5],
                    reward: 1.0,
                    cost: 0.0,
                    next_obs: &[0.2, 0.3],
                    terminated: false,
                    truncated: end == Some((env, step)),
                    lambda: 1.0,
                })
                .expect("widths");
            }
        }
        dvac_proto::v1::TransitionBatch::from(&b.take(actor, run, seq, 0))
    }

    #[test]
    fn a_silent_actor_is_declared_gone_with_its_open_episodes_counted() {
        let mut config = LearnerConfig::default();
        config.run.envs_per_actor = 2;
        config.service.batch_transitions = 8;
        config.service.actor_timeout_s = 0.05;
        let s = Shared::new(config, 2, 1, Counters::default(), 1);
        s.register(1, 7).expect("register");
        s.register(2, 9).expect("register");
        // Actor 1: env 0's episode ends at its last step, env 1's stays open.
        let m = steps(1, 7, 0, 2, 3, Some((0, 2)));
        s.commit(&BatchView::from_proto(&m), TransportKind::Shm, 0).expect("commit");
        // Actor 2: both envs open; then it restarts under a new run id.
        let m = steps(2, 9, 0, 2, 2, None);
        s.commit(&BatchView::from_proto(&m), TransportKind::Shm, 0).expect("commit");
        assert_eq!(s.register(2, 10), Ok(Registration::Restart));
        assert_eq!(s.metrics.partial_episodes_dropped.get(), 2, "both of actor 2's episodes were open");
        assert_eq!(s.metrics.actors_gone.get(), 1);
        assert_eq!(s.reap(), 0, "within the timeout nobody is gone");
        std::thread::sleep(Duration::from_millis(80));
        assert_eq!(s.reap(), 2, "both fell silent");
        assert_eq!(s.metrics.partial_episodes_dropped.get(), 3, "actor 1 had one open episode, actor 2's new run none");
        assert_eq!(s.reap(), 0, "gone once");
        assert_eq!(s.connected_actors(), 0);
        assert_eq!(s.replay_len(), 10, "their transitions stay in the replay");
        assert_eq!(s.register(1, 7), Ok(Registration::Reconnect));
        assert_eq!(s.connected_actors(), 1);
    }

    #[test]
    fn the_actor_limit_counts_live_actors_and_reuses_gone_slots() {
        let mut config = LearnerConfig::default();
        config.service.max_actors = 2;
        config.service.actor_timeout_s = 0.05;
        let s = Shared::new(config, 2, 1, Counters::default(), 1);
        s.register(1, 1).expect("first");
        s.register(2, 2).expect("second");
        let refused = s.register(3, 3).expect_err("a third live actor");
        assert_eq!(refused, RegisterError::TooManyActors { max: 2 });
        assert!(refused.to_string().contains("service.max_actors"), "{refused}");
        std::thread::sleep(Duration::from_millis(80));
        s.reap();
        assert_eq!(s.register(3, 3), Ok(Registration::New), "a gone actor's slot is reused");
        assert_eq!(s.lock().actors.len(), 2);
    }

    #[test]
    fn stream_slots_are_limited_and_freed_on_drop() {
        let mut config = LearnerConfig::default();
        config.service.max_streams = 2;
        let s = Arc::new(Shared::new(config, 2, 1, Counters::default(), 1));
        let a = s.open_stream(StreamKind::Transitions).expect("first");
        let _b = s.open_stream(StreamKind::Transitions).expect("second");
        assert!(s.open_stream(StreamKind::Transitions).is_none(), "a third is refused");
        assert_eq!(s.metrics.streams_refused.get(), 1);
        let _w = s.open_stream(StreamKind::Weights).expect("weights have their own limit");
        drop(a);
        assert!(s.open_stream(StreamKind::Transitions).is_some(), "a freed slot is reusable");
        assert_eq!(s.metrics.open_streams.with_label_values(&["weights"]).get(), 1);
    }

    #[test]
    fn identity_is_checked_and_nothing_refused_is_stored() {
        let s = shared(1.0);
        let m = batch(1, 7, 0, 5);
        assert_eq!(s.check(&BatchView::from_proto(&m)).map_err(|r| r.reason), Err(RejectReason::UnknownActor));
        assert_eq!(s.register(1, 7), Ok(Registration::New));
        s.commit(&BatchView::from_proto(&m), TransportKind::Shm, 10).expect("first");
        assert_eq!(s.check(&BatchView::from_proto(&m)).map_err(|r| r.reason), Err(RejectReason::OutOfOrder));
        assert_eq!(s.register(1, 8), Ok(Registration::Restart));
        let stale = batch(1, 7, 0, 5);
        assert_eq!(s.check(&BatchView::from_proto(&stale)).map_err(|r| r.reason), Err(RejectReason::StaleRun));
        assert_eq!(s.replay_len(), 5);
        assert_eq!(s.register(1, 8), Ok(Registration::Reconnect));
    }

    #[test]
    fn publications_carry_the_acting_prior_to_the_wire() {
        let s = shared(1.0);
        let mut weights = s.subscribe_weights();
        assert_eq!(s.acting_prior(), None);
        s.publish(1, vec![1], Some(LambdaPrior::UniformW { lambda_max: 0.15 }));
        let w = weights.borrow_and_update().clone();
        assert_eq!((w.lambda, w.lambda_max), (None, Some(0.15)), "a curriculum sends its upper end");
        assert_eq!(s.acting_prior(), Some(LambdaPrior::UniformW { lambda_max: 0.15 }));
        s.publish(2, vec![1], Some(LambdaPrior::Fixed { lambda: 0.6 }));
        let w = weights.borrow_and_update().clone();
        assert_eq!((w.lambda, w.lambda_max), (Some(0.6), None), "a baseline sends its λ");
        s.publish(3, vec![1], None);
        let w = weights.borrow_and_update().clone();
        assert_eq!((w.version, w.lambda, w.lambda_max), (3, None, None));
        assert_eq!(s.acting_prior(), None);
    }
}
