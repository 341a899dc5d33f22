//! The samples-per-insert limiter: updates may not run ahead of the env steps inserted (after the
//! warm-up, [`Pace::updates_due`]), and inserts may not run more than a slack ahead of what the
//! updates consumed (Reverb's sample-to-insert ratio with an error buffer). Both counts are this
//! process's, so a resumed run with an empty replay warms up again. On-policy learning (CPO)
//! is paced by rollouts instead: inserts are let in while the rollout is short of its size,
//! then held until the update is published and the next rollout opens. It also carries the
//! stop signal, as every wait it makes must end on it.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use dvac_agent::Pace;
use tokio::sync::Notify;

use crate::metrics::Metrics;

/// How updates and inserts are paced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pacing {
    /// Updates per env step after a warm-up ([`Pace`]); inserts run at most `slack_env_steps`
    /// ahead of what the updates consumed.
    Ratio {
        /// The rule.
        pace: Pace,
        /// How far inserts may run ahead.
        slack_env_steps: u64,
    },
    /// One update per rollout of `env_steps` fresh transitions; inserts wait while a full
    /// rollout is being learned from.
    Rollouts {
        /// Fresh transitions per rollout.
        env_steps: u64,
    },
}

/// The limiter's counts and its wake-ups.
pub struct Limiter {
    pacing: Pacing,
    /// Updates applied during this process's lifetime.
    updates: AtomicU64,
    /// Env steps inserted during this process's lifetime; with [`Pacing::Rollouts`], fresh
    /// transitions in the rollout being gathered.
    steps: AtomicU64,
    /// Notified after updates (wakes inserts waiting for room) and on stop.
    updated: Notify,
    stopping: AtomicBool,
    started: Instant,
    first_update_ns: AtomicU64,
    last_update_ns: AtomicU64,
}

impl Limiter {
    /// A limiter at `pace`, letting inserts run `slack_env_steps` ahead of the updates.
    pub fn new(pace: Pace, slack_env_steps: u64) -> Self {
        Self::with(Pacing::Ratio { pace, slack_env_steps })
    }

    /// A limiter paced by `pacing`.
    pub fn with(pacing: Pacing) -> Self {
        Self {
            pacing,
            updates: AtomicU64::new(0),
            steps: AtomicU64::new(0),
            updated: Notify::new(),
            stopping: AtomicBool::new(false),
            started: Instant::now(),
            first_update_ns: AtomicU64::new(u64::MAX),
            last_update_ns: AtomicU64::new(0),
        }
    }

    /// Updates applied in this process.
    pub fn updates(&self) -> u64 {
        self.updates.load(Ordering::Acquire)
    }

    /// Whether another update is due: `updates < ratio × (steps − warm-up)`, or a whole
    /// rollout is gathered.
    pub fn may_update(&self) -> bool {
        let steps = self.steps.load(Ordering::Acquire);
        match self.pacing {
            Pacing::Ratio { pace, .. } => self.updates() < pace.updates_due(steps),
            Pacing::Rollouts { env_steps } => steps >= env_steps,
        }
    }

    /// Whether `n` more env steps may be inserted now. Never blocks during the warm-up; with
    /// rollouts, while the rollout is short (its last batch may overfill it).
    pub fn may_insert(&self, n: usize) -> bool {
        let steps = self.steps.load(Ordering::Acquire);
        match self.pacing {
            Pacing::Ratio { pace, slack_env_steps } => {
                (steps + n as u64) as f64 <= pace.env_steps_consumed(self.updates()) + slack_env_steps as f64
            }
            Pacing::Rollouts { env_steps } => steps < env_steps,
        }
    }

    /// With rollouts: the rollout was learned from and the new version published; inserts
    /// are let in again for the next one.
    pub fn next_rollout(&self) {
        self.steps.store(0, Ordering::Release);
        self.updated.notify_waiters();
    }

    /// Waits (asynchronously) until `n` env steps may be inserted or the limiter stops,
    /// counting the wait in `metrics`.
    pub async fn admit(&self, n: usize, metrics: &Metrics) {
        if self.may_insert(n) {
            return;
        }
        let start = Instant::now();
        metrics.limiter_insert_waits.inc();
        loop {
            let notified = self.updated.notified();
            if self.may_insert(n) || self.stopping() {
                break;
            }
            // The timeout covers a notification that raced with the check above.
            let _ = tokio::time::timeout(Duration::from_millis(20), notified).await;
        }
        metrics.limiter_insert_wait_seconds.inc_by(start.elapsed().as_secs_f64());
    }

    /// Counts an applied update and wakes waiting inserts.
    pub fn add_update(&self) {
        let now = self.started.elapsed().as_nanos() as u64;
        let _ = self.first_update_ns.compare_exchange(u64::MAX, now, Ordering::AcqRel, Ordering::Acquire);
        self.last_update_ns.store(now, Ordering::Release);
        self.updates.fetch_add(1, Ordering::AcqRel);
        self.updated.notify_waiters();
    }

    /// Counts `n` inserted env steps (with rollouts: fresh transitions filed).
    pub fn add_steps(&self, n: u64) {
        self.steps.fetch_add(n, Ordering::AcqRel);
    }

    /// Seconds from this process's first update to its latest (0 before two updates).
    pub fn training_seconds(&self) -> f64 {
        let first = self.first_update_ns.load(Ordering::Acquire);
        let last = self.last_update_ns.load(Ordering::Acquire);
        if first == u64::MAX { 0.0 } else { last.saturating_sub(first) as f64 * 1e-9 }
    }

    /// Stops: waiting inserts return, and the training loop ends at its next check.
    pub fn stop(&self) {
        self.stopping.store(true, Ordering::Release);
        self.updated.notify_waiters();
    }

    /// Whether [`Limiter::stop`] was called.
    pub fn stopping(&self) -> bool {
        self.stopping.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn updates_follow_the_steps_and_inserts_stay_within_the_slack() {
        let l = Limiter::new(Pace { warmup: 100, updates_per_env_step: 0.5 }, 100);
        assert!(l.may_insert(200), "warm-up and slack");
        assert!(!l.may_insert(201));
        l.add_steps(200);
        let mut updates = 0;
        while l.may_update() {
            l.add_update();
            updates += 1;
        }
        assert_eq!(updates, 50, "0.5 per step past the warm-up");
        assert!(l.may_insert(100), "the updates consumed 100 steps: room again");
        assert!(!l.may_insert(101));
        assert!(l.training_seconds() >= 0.0);
    }

    #[test]
    fn rollouts_hold_inserts_from_a_full_rollout_until_the_next_opens() {
        let l = Limiter::with(Pacing::Rollouts { env_steps: 100 });
        assert!(!l.may_update() && l.may_insert(60));
        l.add_steps(60);
        assert!(l.may_insert(60), "a batch may overfill the rollout");
        l.add_steps(60);
        assert!(l.may_update(), "the rollout is full");
        assert!(!l.may_insert(1), "held while it is learned from");
        l.add_update();
        assert!(!l.may_insert(1), "still held until the new version is out");
        l.next_rollout();
        assert!(l.may_insert(60) && !l.may_update());
    }

    #[test]
    fn a_stop_releases_a_waiting_insert() {
        let l = std::sync::Arc::new(Limiter::new(Pace { warmup: 0, updates_per_env_step: 1.0 }, 0));
        let metrics = Metrics::new();
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().expect("runtime");
        let waiting = std::sync::Arc::clone(&l);
        rt.block_on(async move {
            let stopper = tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(30)).await;
                waiting.stop();
            });
            l.admit(10, &metrics).await;
            assert!(l.stopping());
            assert_eq!(metrics.limiter_insert_waits.get(), 1);
            stopper.await.expect("stopper");
        });
    }
}
