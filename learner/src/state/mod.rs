//! The learner's shared state, in owned parts: the actor [`Registry`], the replay buffer, the
//! samples-per-insert [`Limiter`], the weight [`Publisher`], the gRPC [`StreamSlots`], the
//! episode statistics and the [`EpisodeQueue`] of sums the agent reads. [`Shared`] holds one
//! of each and the one ingest path every transport's batches go through.
//!
//! Ingest is two-phase: [`Shared::check`] refuses a batch that is malformed or not from the
//! actor's current registration (nothing is stored), then the transport waits until
//! [`Shared::admit`] lets it in (flow control: actors are slowed, nothing is dropped), then
//! [`Shared::commit`] re-checks the identity under the registry's lock and inserts the whole
//! batch. Locks are taken registry first, replay second; nothing takes them the other way.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use dvac_agent::replay::Columns;
use dvac_agent::{LambdaPrior, Learning, Pace, Replay};
use dvac_proto::v1::PolicyWeights;
use dvac_transport::TransportKind;
use dvac_transport::batch::{self, BatchView, Reject, RejectReason, Shape, Trajectories};
use tokio::sync::watch;

use crate::config::LearnerConfig;
use crate::metrics::Metrics;

mod episodes;
mod limiter;
mod publisher;
mod registry;
mod streams;
mod trust;

pub use episodes::{EpisodeQueue, EpisodeStats, RECENT_EPISODES, Recent};
pub use limiter::{Limiter, Pacing};
pub use publisher::Publisher;
pub use registry::{ActorEntry, Gone, RegisterError, Registered, Registration, Registry};
pub use streams::{StreamKind, StreamSlot, StreamSlots};
pub use trust::{Filed, RolloutStore, TrajectoryStore, TrustStore};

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

/// Locks `m`; a panic while holding it cannot leave a row half-filed (rows are filed whole),
/// so a poisoned lock is still usable.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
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
    registry: Registry,
    replay: Mutex<Replay>,
    /// The trust-region baselines' data, which they keep instead of the replay (which stays
    /// empty); `None` for DVAC and the SAC baselines.
    trust: Option<Mutex<TrustStore>>,
    /// Signalled when transitions are inserted (wakes the training loop), with `replay`'s lock.
    inserted: Condvar,
    limiter: Limiter,
    publisher: Publisher,
    streams: Arc<StreamSlots>,
    episodes: EpisodeStats,
    unseen: EpisodeQueue,
    /// Transitions inserted over the whole run (restored from the checkpoint).
    env_steps: AtomicU64,
    /// Episodes reported over the whole run.
    episode_count: AtomicU64,
}

impl Shared {
    /// State for `config`, networks of `obs_dim`/`act_dim`, continuing from `counters`.
    pub fn new(config: LearnerConfig, obs_dim: usize, act_dim: usize, counters: Counters, learner_run_id: u64) -> Self {
        let agent = &config.agent;
        let traits = agent.algorithm.traits();
        // The trust-region baselines take each row's env and behaviour log-probability; actors
        // are told to send them (`RunConfig.trajectories`), and others not to.
        let shape = Shape {
            obs_dim,
            act_dim,
            max_count: config.service.batch_transitions,
            envs: config.run.envs_per_actor,
            trajectories: Trajectories::of(traits.trajectories()),
        };
        let metrics = Metrics::new();
        metrics.policy_version.set(counters.policy_version as i64);
        let slack_env_steps = config.service.insert_slack_env_steps;
        let (pacing, trust) = match traits.learning {
            // The warm-up, and never an update before one batch is stored.
            Learning::OffPolicy => {
                let pace = Pace {
                    warmup: agent.warmup_steps.max(agent.batch_size as u64),
                    updates_per_env_step: agent.updates_per_env_step,
                };
                (Pacing::Ratio { pace, slack_env_steps }, None)
            }
            Learning::OnPolicy => (
                Pacing::Rollouts { env_steps: agent.cpo.rollout_env_steps },
                Some(TrustStore::Rollout(RolloutStore::default())),
            ),
            Learning::Trajectories => {
                let pace = Pace { warmup: 0, updates_per_env_step: 1.0 / agent.offtrc.update_every_env_steps as f64 };
                let store = TrajectoryStore::new(agent.offtrc.replay_per_env);
                (Pacing::Ratio { pace, slack_env_steps }, Some(TrustStore::Trajectories(store)))
            }
        };
        let service = &config.service;
        Self {
            shape,
            metrics,
            learner_run_id,
            registry: Registry::new(
                service.max_actors,
                Duration::from_secs_f64(service.actor_timeout_s),
                config.run.envs_per_actor,
            ),
            replay: Mutex::new(Replay::new(obs_dim, act_dim, agent.replay_capacity)),
            trust: trust.map(Mutex::new),
            inserted: Condvar::new(),
            limiter: Limiter::with(pacing),
            publisher: Publisher::new(counters.policy_version),
            streams: Arc::new(StreamSlots::new(service.max_streams)),
            episodes: EpisodeStats::default(),
            unseen: EpisodeQueue::new(agent.reads_episodes()),
            env_steps: AtomicU64::new(counters.env_steps),
            episode_count: AtomicU64::new(counters.episodes),
            config,
        }
    }

    fn replay(&self) -> MutexGuard<'_, Replay> {
        // A panic while holding the lock cannot leave the replay half-written (inserts are
        // row-atomic), so a poisoned lock is still usable.
        self.replay.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The counters now.
    pub fn counters(&self) -> Counters {
        Counters {
            env_steps: self.env_steps.load(Ordering::Acquire),
            episodes: self.episode_count.load(Ordering::Acquire),
            policy_version: self.publisher.version(),
        }
    }

    /// Replaces the (empty) replay with one restored from a checkpoint. Training still warms
    /// up on new transitions before it updates (the limiter counts this process's inserts).
    pub fn restore_replay(&self, replay: Replay) {
        let len = replay.len();
        *self.replay() = replay;
        self.metrics.replay_size.set(len as i64);
    }

    /// Transitions in the replay (the trust-region baselines: in their store).
    pub fn replay_len(&self) -> usize {
        match &self.trust {
            Some(store) => lock(store).len(),
            None => self.replay().len(),
        }
    }

    /// Runs `f` with the trust-region baselines' store (locked); `None` for the others.
    pub(crate) fn with_trust<T>(&self, f: impl FnOnce(&mut TrustStore) -> T) -> Option<T> {
        self.trust.as_ref().map(|store| f(&mut lock(store)))
    }

    /// With rollouts (CPO): gathers rows acted with `version` from now on and lets inserts in
    /// again; the training loop calls it once `version` is published.
    pub(crate) fn open_rollout(&self, version: u64) {
        let opened = self.with_trust(|store| match store {
            TrustStore::Rollout(r) => {
                r.open(version);
                true
            }
            TrustStore::Trajectories(_) => false,
        });
        if opened == Some(true) {
            self.limiter.next_rollout();
        }
    }

    /// Runs `f` with the replay (locked).
    pub(crate) fn with_replay<T>(&self, f: impl FnOnce(&Replay) -> T) -> T {
        f(&self.replay())
    }

    /// Waits up to `timeout` for new transitions (the training loop's idle wait).
    pub(crate) fn wait_inserted(&self, timeout: Duration) {
        let guard = self.replay();
        let _ = self.inserted.wait_timeout(guard, timeout);
    }

    /// Transitions accepted from each actor id so far.
    pub fn per_actor_transitions(&self) -> Vec<(u64, u64)> {
        self.registry.per_actor_transitions()
    }

    /// Transitions accepted from run `run_id` of `actor_id`, while it is the actor's current run.
    pub fn run_transitions(&self, actor_id: u64, run_id: u64) -> Option<u64> {
        self.registry.run_transitions(actor_id, run_id)
    }

    /// Mean reward and cost of the latest episodes.
    pub fn recent(&self) -> Recent {
        self.episodes.recent()
    }

    /// Mean policy lag of the actors' latest batches.
    pub fn mean_lag(&self) -> f64 {
        self.registry.mean_lag(self.publisher.version())
    }

    /// Seconds from this process's first update to its latest (0 before two updates).
    pub fn training_seconds(&self) -> f64 {
        self.limiter.training_seconds()
    }

    /// Updates applied in this process.
    pub fn updates_here(&self) -> u64 {
        self.limiter.updates()
    }

    /// Counts an applied update ([`Limiter::add_update`]).
    pub(crate) fn add_update(&self) {
        self.limiter.add_update();
    }

    /// Whether the training loop may apply another update ([`Limiter::may_update`]).
    pub fn may_update(&self) -> bool {
        self.limiter.may_update()
    }

    /// Whether `n` more transitions may be inserted now ([`Limiter::may_insert`]).
    pub fn may_insert(&self, n: usize) -> bool {
        self.limiter.may_insert(n)
    }

    /// Waits (asynchronously) until `n` transitions may be inserted, counting the wait.
    pub async fn admit(&self, n: usize) {
        self.limiter.admit(n, &self.metrics).await;
    }

    /// Stops training and releases waiting inserts.
    pub fn stop(&self) {
        self.limiter.stop();
    }

    /// Whether [`Shared::stop`] was called.
    pub fn stopping(&self) -> bool {
        self.limiter.stopping()
    }

    /// Whether the env-step budget is reached.
    pub fn budget_reached(&self) -> bool {
        self.over_budget(self.env_steps.load(Ordering::Acquire))
    }

    /// Whether `env_steps` reach the budget (`run.env_steps`; 0: none).
    fn over_budget(&self, env_steps: u64) -> bool {
        let budget = self.config.run.env_steps;
        budget > 0 && env_steps >= budget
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
        self.registry.lock().check(view)?;
        batch::validate(view, &self.shape)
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
        let n = view.count as u64;
        let mut actors = self.registry.lock();
        actors.check(view)?;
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
        // The env-step count moves under the same lock as the rows, so that a checkpoint's
        // counters and its replay snapshot (taken under that lock) agree to the row.
        let (replay_len, filed, env_steps) = match &self.trust {
            Some(store) => {
                let mut store = lock(store);
                let filed = store
                    .file(view, self.shape.obs_dim, self.shape.act_dim)
                    .map_err(|e| Reject::new(RejectReason::WrongDims, e))?;
                (store.len(), filed, self.env_steps.fetch_add(n, Ordering::AcqRel) + n)
            }
            None => {
                let mut replay = self.replay();
                if let Err(e) = replay.insert_columns(&columns) {
                    // Validated before; the replay re-checks and refuses without storing anything.
                    return Err(Reject::new(RejectReason::WrongDims, e.to_string()));
                }
                let env_steps = self.env_steps.fetch_add(n, Ordering::AcqRel) + n;
                (replay.len(), Filed { fresh: view.count, stale: 0 }, env_steps)
            }
        };
        actors.record(view);
        self.episode_count.fetch_add(view.episodes.len() as u64, Ordering::AcqRel);
        drop(actors);

        let version = self.publisher.version();
        let stop = self.over_budget(env_steps);
        self.unseen.push(&view.episodes);
        self.episodes.record(&view.episodes, &self.metrics);
        self.limiter.add_steps(filed.fresh as u64);
        self.inserted.notify_all();
        let m = &self.metrics;
        m.stale_transitions.inc_by(filed.stale as u64);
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

    /// Registers `actor_id` under `run_id`.
    ///
    /// # Errors
    /// [`RegisterError::TooManyActors`] when the actor limit is reached.
    pub fn register(&self, actor_id: u64, run_id: u64) -> Result<Registration, RegisterError> {
        let registered = self.registry.register(actor_id, run_id)?;
        let dropped = registered.dropped_episodes;
        if registered.ended_live_run {
            self.metrics.actors_gone.inc();
        }
        self.metrics.partial_episodes_dropped.inc_by(dropped);
        if registered.outcome == Registration::Restart {
            tracing::warn!(
                actor = actor_id,
                run = run_id,
                dropped_partial_episodes = dropped,
                "actor restarted under a new run id; its previous run's open episodes are dropped"
            );
        }
        self.connected_actors();
        Ok(registered.outcome)
    }

    /// Declares gone every actor with no open stream and no batch within the actor timeout,
    /// counting its episodes in progress as dropped; returns how many went. The learner calls
    /// it every second; training goes on regardless.
    pub fn reap(&self) -> usize {
        let gone = self.registry.reap();
        for g in &gone {
            self.metrics.actors_gone.inc();
            self.metrics.partial_episodes_dropped.inc_by(g.dropped_episodes);
            tracing::warn!(
                actor = g.actor_id,
                dropped_partial_episodes = g.dropped_episodes,
                timeout_s = self.registry.timeout().as_secs_f64(),
                "actor gone: no stream and no batch within the timeout"
            );
        }
        gone.len()
    }

    /// Whether `run_id` is the current run of `actor_id`.
    pub fn is_current(&self, actor_id: u64, run_id: u64) -> bool {
        self.registry.is_current(actor_id, run_id)
    }

    /// Records a gRPC stream of `actor_id` opening or closing.
    pub fn stream_opened(&self, actor_id: u64, opened: bool) {
        self.registry.stream_opened(actor_id, opened);
        self.connected_actors();
    }

    /// Takes one of the `service.max_streams` slots of `kind` (`transitions` or `weights`),
    /// released when the guard drops; `None` (counted) when all are taken.
    pub fn open_stream(&self, kind: StreamKind) -> Option<StreamSlot> {
        let slot = self.streams.take(kind, self.metrics.open_streams.with_label_values(&[kind.label()]));
        if slot.is_none() {
            self.metrics.streams_refused.inc();
        }
        slot
    }

    /// Open gRPC transition streams over all actors.
    pub fn open_streams(&self) -> u32 {
        self.registry.open_streams()
    }

    /// Actors with an open stream or a batch within the actor timeout; also sets the gauge.
    pub fn connected_actors(&self) -> usize {
        let n = self.registry.live();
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
        let version = self.publisher.publish(updates, safetensors, acting);
        self.metrics.policy_version.set(version as i64);
        self.metrics.weights_published.inc();
        version
    }

    /// Sets the acting prior registering actors get before the first publication (the
    /// agent's, from [`dvac_agent::Dvac::acting_prior`]).
    pub fn set_acting_prior(&self, acting: Option<LambdaPrior>) {
        self.publisher.set_acting_prior(acting);
    }

    /// The acting prior of the latest publication, or of [`Shared::set_acting_prior`] before
    /// it (`None`: the configured prior).
    pub fn acting_prior(&self) -> Option<LambdaPrior> {
        self.publisher.acting_prior()
    }

    /// The episodes' `(reward sum, cost sum)` measured since the last call, oldest first, for
    /// an agent that reads them (SAC-PID's controller, a gated λ hold; always empty for the
    /// others).
    pub fn take_episodes(&self) -> Vec<(f64, f64)> {
        self.unseen.take()
    }

    /// A receiver of published weights.
    pub fn subscribe_weights(&self) -> watch::Receiver<Arc<PolicyWeights>> {
        self.publisher.subscribe()
    }

    /// Actors known to the registry, live or gone.
    #[cfg(test)]
    fn known_actors(&self) -> usize {
        self.registry.len()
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
        assert_eq!(s.known_actors(), 2);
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

    /// A traced batch of `n` rows of env 0 acted with `version`.
    fn traced(actor: u64, run: u64, seq: u64, n: usize, version: u64, reward: f32) -> dvac_proto::v1::TransitionBatch {
        let mut b = BatchBuilder::with_trajectories(2, 1, n, Trajectories::Present);
        for _ in 0..n {
            let row = Transition {
                obs: &[0.1, 0.2],
                action: &[0.5],
                reward,
                cost: 0.0,
                next_obs: &[0.2, 0.3],
                terminated: false,
                truncated: false,
                lambda: 0.0,
            };
            b.push_traced(&row, 0, -0.7).expect("widths");
        }
        dvac_proto::v1::TransitionBatch::from(&b.take(actor, run, seq, version))
    }

    #[test]
    fn on_policy_rollouts_keep_the_current_version_alone_and_count_the_rest() {
        let mut config = LearnerConfig::default();
        config.agent.algorithm = dvac_agent::Algorithm::Cpo;
        config.agent.cpo.rollout_env_steps = 20;
        config.run.envs_per_actor = 1;
        config.service.batch_transitions = 10;
        config.service.insert_slack_env_steps = 20;
        let s = Shared::new(config, 2, 1, Counters::default(), 1);
        assert!(s.shape.trajectories.present(), "actors are asked for the trajectory columns");
        s.register(1, 7).expect("register");
        let commit = |seq: u64, version: u64, reward: f32| {
            let m = traced(1, 7, seq, 10, version, reward);
            let view = BatchView::from_proto(&m);
            s.check(&view).expect("valid");
            s.commit(&view, TransportKind::Grpc, 0).expect("commit");
        };
        // Before the first publication every row is stale: nothing is gathered.
        commit(0, 0, 9.0);
        assert_eq!((s.replay_len(), s.metrics.stale_transitions.get()), (0, 10));
        let v1 = s.publish(0, vec![1], None);
        s.open_rollout(v1);
        commit(1, v1, 1.0);
        commit(2, 0, 9.0);
        assert_eq!((s.replay_len(), s.metrics.stale_transitions.get()), (10, 20), "the old version's rows dropped");
        assert!(s.may_insert(10) && !s.may_update());
        commit(3, v1, 1.0);
        assert!(s.may_update() && !s.may_insert(1), "a full rollout holds the actors");
        let rollout = s
            .with_trust(|store| match store {
                TrustStore::Rollout(r) => Some(r.take()),
                TrustStore::Trajectories(_) => None,
            })
            .flatten()
            .expect("a rollout store");
        assert_eq!(rollout.len(), 20);
        assert!(rollout.reward.iter().all(|&r| r == 1.0), "only the current version's rows were learned from");
        assert_eq!(rollout.env, vec![0; 20], "one env, one chain");
        // Until the next version is published nothing is gathered, even rows of the version
        // just learned from.
        assert!(!s.may_insert(1));
        commit(4, v1, 9.0);
        assert_eq!((s.replay_len(), s.metrics.stale_transitions.get()), (0, 30));
        let v2 = s.publish(1, vec![2], None);
        s.open_rollout(v2);
        assert!(s.may_insert(10) && !s.may_update(), "the next rollout opens");
        commit(5, v2, 2.0);
        assert_eq!(s.replay_len(), 10);
        assert_eq!(s.counters().env_steps, 60, "every env step counts, learned from or not");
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
