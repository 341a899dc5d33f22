//! The actor registry: who is registered under which run, the sequence each must send next,
//! liveness, and per-env episode bookkeeping (which episodes a gone or restarted run leaves
//! open). It knows nothing of metrics or the replay; [`Shared`](super::Shared) counts what it
//! answers.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use dvac_transport::batch::{BatchView, Reject, RejectReason};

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

/// A registration's outcome and the open episodes of a replaced run it dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Registered {
    /// What the registration was.
    pub outcome: Registration,
    /// Episodes in progress of the run it replaced (a restart of a live actor).
    pub dropped_episodes: u64,
    /// Whether a live actor's previous run ended with it (a restart without a reap first).
    pub ended_live_run: bool,
}

/// An actor declared gone by [`Registry::reap`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gone {
    /// Its id.
    pub actor_id: u64,
    /// Its episodes that were in progress.
    pub dropped_episodes: u64,
}

/// Every actor the learner has seen, limited to `max` live ones.
pub struct Registry {
    actors: Mutex<HashMap<u64, ActorEntry>>,
    max: usize,
    timeout: Duration,
    envs: usize,
}

/// The registry locked for one batch: its identity check and its bookkeeping happen under one
/// lock, so that a registration cannot slip between them.
pub struct Locked<'a>(MutexGuard<'a, HashMap<u64, ActorEntry>>);

impl Locked<'_> {
    /// Whether `view` comes from its actor's current run, with the sequence expected next.
    ///
    /// # Errors
    /// [`RejectReason::UnknownActor`], [`RejectReason::StaleRun`] or
    /// [`RejectReason::OutOfOrder`].
    pub fn check(&self, view: &BatchView<'_>) -> Result<(), Reject> {
        let Some(actor) = self.0.get(&view.actor_id) else {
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

    /// Books a stored batch: the next sequence, the acting version, liveness, counts and which
    /// of the actor's envs have an episode in progress.
    pub fn record(&mut self, view: &BatchView<'_>) {
        let Some(actor) = self.0.get_mut(&view.actor_id) else { return };
        let n = view.count as u64;
        actor.next_sequence += 1;
        actor.acting_version = view.policy_version;
        actor.last_seen = Instant::now();
        actor.transitions += n;
        actor.run_transitions += n;
        actor.gone = false;
        let envs = actor.open_rows.len().max(1) as u64;
        for i in 0..view.count {
            let env = ((actor.run_rows + i as u64) % envs) as usize;
            let ended = view.terminated.get(i).unwrap_or(false) || view.truncated.get(i).unwrap_or(false);
            if let Some(open) = actor.open_rows.get_mut(env) {
                *open = if ended { 0 } else { open.saturating_add(1) };
            }
        }
        actor.run_rows += n;
    }
}

impl Registry {
    /// An empty registry of at most `max` live actors, each gone after `timeout` without a
    /// stream or a batch, each running `envs` envs.
    pub fn new(max: usize, timeout: Duration, envs: usize) -> Self {
        Self { actors: Mutex::new(HashMap::new()), max, timeout, envs }
    }

    fn actors(&self) -> MutexGuard<'_, HashMap<u64, ActorEntry>> {
        // Every change under this lock is a handful of field writes: a panic cannot leave an
        // entry half-updated in a way the next reader trips on, so a poisoned lock is usable.
        self.actors.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The registry locked for one batch.
    pub fn lock(&self) -> Locked<'_> {
        Locked(self.actors())
    }

    /// How long a silent actor stays live.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Registers `actor_id` under `run_id`.
    ///
    /// # Errors
    /// [`RegisterError::TooManyActors`] when `max` live actors are registered.
    pub fn register(&self, actor_id: u64, run_id: u64) -> Result<Registered, RegisterError> {
        let mut actors = self.actors();
        let mut registered = Registered { outcome: Registration::New, dropped_episodes: 0, ended_live_run: false };
        match actors.get_mut(&actor_id) {
            Some(entry) if entry.run_id == run_id => {
                entry.next_sequence = 0;
                entry.last_seen = Instant::now();
                entry.gone = false;
                registered.outcome = Registration::Reconnect;
            }
            Some(entry) => {
                // A new run of a known id: the previous run is over, its open episodes with it.
                if !entry.gone {
                    registered.dropped_episodes = entry.drop_partial_episodes();
                    registered.ended_live_run = true;
                }
                entry.run_id = run_id;
                entry.next_sequence = 0;
                entry.run_rows = 0;
                entry.run_transitions = 0;
                entry.last_seen = Instant::now();
                entry.gone = false;
                registered.outcome = Registration::Restart;
            }
            None => {
                let live = actors.values().filter(|a| a.is_live(self.timeout)).count();
                if live >= self.max {
                    return Err(RegisterError::TooManyActors { max: self.max });
                }
                if actors.len() >= self.max {
                    // Reuse the slot of the actor gone longest.
                    let oldest = actors
                        .iter()
                        .filter(|(_, a)| !a.is_live(self.timeout))
                        .min_by_key(|(_, a)| a.last_seen)
                        .map(|(&id, _)| id);
                    if let Some(id) = oldest {
                        actors.remove(&id);
                    }
                }
                actors.insert(actor_id, ActorEntry::new(run_id, self.envs));
            }
        }
        Ok(registered)
    }

    /// Declares gone every actor with no open stream and no batch within the timeout, dropping
    /// its episodes in progress.
    pub fn reap(&self) -> Vec<Gone> {
        let mut gone = Vec::new();
        for (&actor_id, a) in self.actors().iter_mut() {
            if !a.gone && !a.is_live(self.timeout) {
                a.gone = true;
                gone.push(Gone { actor_id, dropped_episodes: a.drop_partial_episodes() });
            }
        }
        gone
    }

    /// Whether `run_id` is the current run of `actor_id`.
    pub fn is_current(&self, actor_id: u64, run_id: u64) -> bool {
        self.actors().get(&actor_id).is_some_and(|a| a.run_id == run_id)
    }

    /// Records a gRPC stream of `actor_id` opening or closing.
    pub fn stream_opened(&self, actor_id: u64, opened: bool) {
        if let Some(a) = self.actors().get_mut(&actor_id) {
            a.open_streams = if opened { a.open_streams + 1 } else { a.open_streams.saturating_sub(1) };
        }
    }

    /// Open gRPC transition streams over all actors.
    pub fn open_streams(&self) -> u32 {
        self.actors().values().map(|a| a.open_streams).sum()
    }

    /// Actors with an open stream or a batch within the timeout.
    pub fn live(&self) -> usize {
        self.actors().values().filter(|a| a.is_live(self.timeout)).count()
    }

    /// Actors known, live or gone (at most `max`).
    pub fn len(&self) -> usize {
        self.actors().len()
    }

    /// Whether no actor ever registered.
    pub fn is_empty(&self) -> bool {
        self.actors().is_empty()
    }

    /// Transitions accepted from each actor id, by id.
    pub fn per_actor_transitions(&self) -> Vec<(u64, u64)> {
        let mut v: Vec<_> = self.actors().iter().map(|(&id, a)| (id, a.transitions)).collect();
        v.sort_unstable();
        v
    }

    /// Transitions accepted from run `run_id` of `actor_id`, while it is the actor's current run.
    pub fn run_transitions(&self, actor_id: u64, run_id: u64) -> Option<u64> {
        self.actors().get(&actor_id).filter(|a| a.run_id == run_id).map(|a| a.run_transitions)
    }

    /// Mean policy lag behind `version` of the actors' latest batches (0 with no actor).
    pub fn mean_lag(&self, version: u64) -> f64 {
        let actors = self.actors();
        if actors.is_empty() {
            return 0.0;
        }
        actors.values().map(|a| version.saturating_sub(a.acting_version)).sum::<u64>() as f64 / actors.len() as f64
    }
}
