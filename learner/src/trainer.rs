//! The training loop, on its own OS thread (off the async runtime): waits for the limiter,
//! samples from the shared replay under its lock, updates outside it, publishes weights every
//! K updates and writes checkpoints; a failed checkpoint is logged and counted, and training
//! goes on. The trust-region baselines take their data out of their store (CPO the whole
//! rollout, OffTRC a copied batch), update, and publish after every update; CPO then opens the
//! next rollout to the new version.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use dvac_agent::checkpoint::Extra;
use dvac_agent::{Batch, Dvac, LambdaPrior, TrustAgent, TrustLearner, checkpoint};

use crate::state::{Shared, TrustStore};

/// Counter names stored in checkpoint manifests.
pub const ENV_STEPS: &str = "env_steps";
/// Counter names stored in checkpoint manifests.
pub const EPISODES: &str = "episodes";
/// Counter names stored in checkpoint manifests.
pub const POLICY_VERSION: &str = "policy_version";

/// The learner the loop trains.
pub enum Agent {
    /// DVAC, SAC-PID, SAC-λ.
    ActorCritic(Box<Dvac>),
    /// CPO, OffTRC. (Both boxed: each is kilobytes, and they differ.)
    TrustRegion(Box<TrustAgent>),
}

impl Agent {
    /// Updates applied (whole run).
    pub fn updates(&self) -> u64 {
        match self {
            Agent::ActorCritic(a) => a.updates(),
            Agent::TrustRegion(a) => a.updates(),
        }
    }

    /// The prior actors act with where it is not the configured one: the baselines' one λ,
    /// DVAC's opening curriculum, the trust regions' λ input held at 0.
    pub fn acting_prior(&self) -> Option<LambdaPrior> {
        match self {
            Agent::ActorCritic(a) => a.acting_prior(),
            Agent::TrustRegion(_) => Some(LambdaPrior::Fixed { lambda: 0.0 }),
        }
    }
}

/// What the loop ended with.
pub struct TrainerOutcome {
    /// Updates applied (whole run).
    pub updates: u64,
    /// The last checkpoint written, if any.
    pub checkpoint: Option<PathBuf>,
    /// An error that ended training early.
    pub error: Option<String>,
}

fn counters(shared: &Shared) -> BTreeMap<String, u64> {
    let c = shared.counters();
    BTreeMap::from([
        (ENV_STEPS.to_owned(), c.env_steps),
        (EPISODES.to_owned(), c.episodes),
        (POLICY_VERSION.to_owned(), c.policy_version),
    ])
}

/// The task record every checkpoint carries.
fn task_record(shared: &Shared) -> Vec<u8> {
    let run = &shared.config.run;
    checkpoint::TaskRecord { task: run.task.clone(), hazards: run.hazards, horizon: run.horizon }.to_json()
}

/// Counts a checkpoint's outcome; failures are logged, not fatal.
fn saved(shared: &Shared, written: Result<PathBuf, checkpoint::CheckpointError>, updates: u64) -> Option<PathBuf> {
    match written {
        Ok(path) => {
            shared.metrics.checkpoints.inc();
            tracing::info!(path = %path.display(), updates, "checkpoint written");
            Some(path)
        }
        Err(e) => {
            shared.metrics.checkpoint_errors.inc();
            let dir = shared.config.service.checkpoint_dir.display();
            tracing::error!(error = %e, %dir, "checkpoint failed; training goes on");
            None
        }
    }
}

/// Writes a checkpoint (with the replay buffer when `service.persist_replay`), counting the
/// outcome; failures are logged, not fatal.
pub fn save_checkpoint(shared: &Shared, agent: &Dvac) -> Option<PathBuf> {
    let service = &shared.config.service;
    // Under the replay lock: the state sample (for the λ search from the checkpoint alone) and,
    // with persistence, the whole buffer written to a staged file straight from the ring (no
    // copy in memory; ingest waits for the write to the page cache, 8 ms per 10⁵ rows of
    // PointGoal1, docs/BENCHMARKS.md; the sync is outside; a staged file a failed save leaves is
    // overwritten by the next). The counters too, so that the env steps a checkpoint records are the
    // rows its replay holds.
    let dir = &service.checkpoint_dir;
    let (states, replay, counters) = shared.with_replay(|r| {
        let states = checkpoint::states_file(r);
        let replay = service.persist_replay.then(|| checkpoint::stage_replay(dir, r));
        (states, replay, counters(shared))
    });
    let (states, replay) = match (states, replay.transpose()) {
        (Ok(states), Ok(replay)) => (states, replay),
        (states, replay) => {
            shared.metrics.checkpoint_errors.inc();
            if let Err(e) = &states {
                tracing::error!(error = %e, "state sample failed; checkpoint skipped, training goes on");
            }
            match replay {
                Err(e) => tracing::error!(error = %e, "replay snapshot failed; checkpoint skipped, training goes on"),
                // The staged file is not needed without the rest.
                Ok(Some(path)) => drop(std::fs::remove_file(path)),
                Ok(None) => {}
            }
            return None;
        }
    };
    let task = task_record(shared);
    let mut extra =
        vec![(checkpoint::STATES_FILE, Extra::Bytes(&states)), (checkpoint::TASK_FILE, Extra::Bytes(&task))];
    if let Some(path) = &replay {
        extra.push((checkpoint::REPLAY_FILE, Extra::Staged(path)));
    }
    let written = checkpoint::save_with(agent, &service.checkpoint_dir, &counters, service.checkpoint_keep, &extra);
    saved(shared, written, agent.updates())
}

/// A trust-region baseline's checkpoint (no state sample: it is not searched; no data: CPO's
/// rollout is discarded anyway, OffTRC's replay refills).
fn save_trust_checkpoint(shared: &Shared, agent: &TrustAgent) -> Option<PathBuf> {
    let service = &shared.config.service;
    let task = task_record(shared);
    let extra = [(checkpoint::TASK_FILE, Extra::Bytes(&task))];
    let written =
        checkpoint::save_trust(agent, &service.checkpoint_dir, &counters(shared), service.checkpoint_keep, &extra);
    saved(shared, written, agent.updates())
}

/// Publishes a trust-region baseline's policy; returns the new version (the old one if the
/// weights could not be encoded).
fn publish_trust(shared: &Shared, agent: &TrustAgent) -> u64 {
    match checkpoint::trust_policy_weights(agent) {
        Ok(bytes) => shared.publish(agent.updates(), bytes, Some(LambdaPrior::Fixed { lambda: 0.0 })),
        Err(e) => {
            tracing::error!(error = %e, "policy weights could not be encoded");
            shared.counters().policy_version
        }
    }
}

fn publish(shared: &Shared, agent: &Dvac) {
    // The baselines' λ changes between controller steps too: SAC-λ's when its hold ends.
    match agent.lambda() {
        Some(lambda) => shared.metrics.lagrange_lambda.set(lambda),
        None => shared.metrics.lambda_prior_max.set(agent.prior().lambda_max()),
    }
    match checkpoint::policy_weights(agent) {
        Ok(bytes) => {
            let version = shared.publish(agent.updates(), bytes, agent.acting_prior());
            tracing::debug!(version, updates = agent.updates(), "weights published");
        }
        Err(e) => tracing::error!(error = %e, "policy weights could not be encoded"),
    }
}

/// Folds the episodes measured since the last call into the agent, in the order they arrived
/// (SAC-PID's controller, a gated λ hold), and shows SAC-PID's new λ; actors get it with the
/// next publication.
fn feed_episodes(shared: &Shared, agent: &mut Dvac) {
    // Only those agents queue episodes: the others skip the lock on every update.
    if !agent.config().reads_episodes() {
        return;
    }
    for (reward, cost) in shared.take_episodes() {
        match agent.observe_episode(reward, cost) {
            Ok(Some(lambda)) => shared.metrics.lagrange_lambda.set(lambda),
            Ok(None) => {}
            // Actors validate episode sums; a non-finite one is skipped, λ unchanged.
            Err(e) => tracing::warn!(error = %e, "episode cost skipped by the PID controller"),
        }
    }
}

/// Runs the loop until the learner stops ([`Shared::stop`]), then writes the final checkpoint.
pub fn run(shared: &Arc<Shared>, agent: Agent) -> TrainerOutcome {
    match agent {
        Agent::ActorCritic(agent) => run_actor_critic(shared, *agent),
        Agent::TrustRegion(agent) => run_trust_region(shared, *agent),
    }
}

/// The figures of a trust-region step the metrics show.
struct TrustFigures {
    kl: f64,
    max_kl: f64,
    constraint: f64,
    step_fraction: f64,
    behaviour_kl: f64,
    value_loss: [f64; 2],
}

/// One trust-region update from the store: CPO takes the whole rollout (the store stops
/// gathering until [`Shared::open_rollout`]), OffTRC copies its batch out under the lock.
fn trust_update(shared: &Shared, agent: &mut TrustAgent) -> Result<TrustFigures, String> {
    let no_store = || "the learner has no store for this algorithm".to_owned();
    match agent.learner_mut() {
        TrustLearner::Cpo(cpo) => {
            let rollout = shared
                .with_trust(|store| match store {
                    TrustStore::Rollout(r) => Some(r.take()),
                    TrustStore::Trajectories(_) => None,
                })
                .flatten()
                .ok_or_else(no_store)?;
            let stats = cpo.update(&rollout).map_err(|e| e.to_string())?;
            shared.metrics.rollout_transitions.inc_by(rollout.len() as u64);
            Ok(TrustFigures {
                kl: stats.step.kl,
                max_kl: cpo.config().max_kl,
                constraint: stats.constraint,
                step_fraction: stats.step.step_fraction,
                behaviour_kl: 0.0,
                value_loss: stats.value_loss,
            })
        }
        TrustLearner::OffTrc(offtrc) => {
            let batch = shared
                .with_trust(|store| match store {
                    TrustStore::Trajectories(t) => Some(offtrc.draw(t.replay())),
                    TrustStore::Rollout(_) => None,
                })
                .flatten()
                .ok_or_else(no_store)?
                .map_err(|e| e.to_string())?;
            let stats = offtrc.update_on(&batch).map_err(|e| e.to_string())?;
            Ok(TrustFigures {
                kl: stats.step.kl,
                max_kl: stats.max_kl,
                constraint: stats.constraint,
                step_fraction: stats.step.step_fraction,
                behaviour_kl: stats.behaviour_kl,
                value_loss: stats.value_loss,
            })
        }
    }
}

/// The trust-region baselines' loop: an update when the limiter says (a whole rollout, or
/// `update_every_env_steps` more steps), then the weights, then the next rollout.
fn run_trust_region(shared: &Arc<Shared>, mut agent: TrustAgent) -> TrainerOutcome {
    let service = shared.config.service.clone();
    let mut last_checkpoint = None;
    let mut error = None;
    let version = publish_trust(shared, &agent);
    shared.open_rollout(version);
    while !shared.stopping() {
        if !shared.may_update() {
            shared.metrics.limiter_update_waits.inc();
            shared.wait_inserted(Duration::from_millis(20));
            continue;
        }
        let start = Instant::now();
        let figures = match trust_update(shared, &mut agent) {
            Ok(figures) => figures,
            Err(e) => {
                tracing::error!(error = %e, "update failed; training stops");
                error = Some(e);
                break;
            }
        };
        let m = &shared.metrics;
        m.update_duration.observe(start.elapsed().as_secs_f64());
        m.updates.inc();
        let figure = |name: &str, value: f64| m.trust_region.with_label_values(&[name]).set(value);
        figure("kl", figures.kl);
        figure("max_kl", figures.max_kl);
        figure("constraint", figures.constraint);
        figure("step_fraction", figures.step_fraction);
        figure("behaviour_kl", figures.behaviour_kl);
        m.loss.with_label_values(&["value"]).set(figures.value_loss[0]);
        m.loss.with_label_values(&["cost_value"]).set(figures.value_loss[1]);
        shared.add_update();
        let version = publish_trust(shared, &agent);
        shared.open_rollout(version);
        let updates = agent.updates();
        tracing::debug!(updates, version, kl = figures.kl, constraint = figures.constraint, "trust-region update");
        if service.checkpoint_every_updates > 0 && updates.is_multiple_of(service.checkpoint_every_updates) {
            last_checkpoint = save_trust_checkpoint(shared, &agent).or(last_checkpoint);
        }
    }
    let checkpoint = save_trust_checkpoint(shared, &agent).or(last_checkpoint);
    TrainerOutcome { updates: agent.updates(), checkpoint, error }
}

/// Freezes the policy once the run has passed `freeze_at` env steps (`run.freeze_policy_at_env_steps`).
fn freeze_policy(shared: &Shared, agent: &mut Dvac, freeze_at: Option<u64>) {
    // Once frozen it stays so: no counters read per update after that.
    let Some(at) = freeze_at.filter(|_| !agent.policy_frozen()) else { return };
    let env_steps = shared.counters().env_steps;
    if env_steps >= at {
        agent.set_policy_frozen(true);
        shared.metrics.policy_frozen.set(1.0);
        tracing::info!(env_steps, updates = agent.updates(), "policy frozen: from here on only the critics learn.");
    }
}

/// DVAC's and the SAC baselines' loop.
fn run_actor_critic(shared: &Arc<Shared>, mut agent: Dvac) -> TrainerOutcome {
    let service = shared.config.service.clone();
    let mut batch = Batch::default();
    let mut last_checkpoint = None;
    let mut error = None;
    publish(shared, &agent);
    let freeze_at = shared.config.run.freeze_policy_at_env_steps;
    while !shared.stopping() {
        feed_episodes(shared, &mut agent);
        freeze_policy(shared, &mut agent, freeze_at);
        if !shared.may_update() {
            shared.metrics.limiter_update_waits.inc();
            shared.wait_inserted(Duration::from_millis(20));
            continue;
        }
        let sampled = shared.with_replay(|replay| agent.sample(replay, &mut batch));
        if let Err(e) = sampled {
            // The limiter's warm-up guarantees a full batch; wait for data rather than fail.
            tracing::debug!(error = %e, "replay not ready");
            shared.wait_inserted(Duration::from_millis(20));
            continue;
        }
        let start = Instant::now();
        let stats = match agent.update_on(&batch) {
            Ok(stats) => stats,
            Err(e) => {
                tracing::error!(error = %e, "update failed; training stops");
                error = Some(e.to_string());
                break;
            }
        };
        let m = &shared.metrics;
        m.update_duration.observe(start.elapsed().as_secs_f64());
        m.updates.inc();
        m.alpha.set(f64::from(stats.alpha));
        m.critic_value.with_label_values(&["q"]).set(f64::from(stats.q_mean));
        m.critic_value.with_label_values(&["q_c"]).set(f64::from(stats.qc_mean));
        m.critic_value.with_label_values(&["conservative"]).set(f64::from(stats.conservative));
        m.loss.with_label_values(&["critic"]).set(f64::from(stats.critic_loss));
        m.loss.with_label_values(&["cost_critic"]).set(f64::from(stats.cost_critic_loss));
        m.loss.with_label_values(&["actor"]).set(f64::from(stats.actor_loss));
        shared.add_update();
        let updates = agent.updates();
        let steps = shared.counters().env_steps.max(1);
        m.samples_per_insert.set(updates as f64 * agent.config().batch_size as f64 / steps as f64);
        if updates.is_multiple_of(service.publish_every_updates) {
            publish(shared, &agent);
        }
        if service.checkpoint_every_updates > 0 && updates.is_multiple_of(service.checkpoint_every_updates) {
            last_checkpoint = save_checkpoint(shared, &agent).or(last_checkpoint);
        }
    }
    publish(shared, &agent);
    let checkpoint = save_checkpoint(shared, &agent).or(last_checkpoint);
    TrainerOutcome { updates: agent.updates(), checkpoint, error }
}
