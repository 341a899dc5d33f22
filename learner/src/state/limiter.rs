//! The samples-per-insert limiter: updates may not run ahead of the env steps inserted (after the
//! warm-up, [`Pace::updates_due`]), and inserts may not run more than a slack ahead of what the
//! updates consumed (Reverb's sample-to-insert ratio with an error buffer). Both counts are this
//! process's, so a resumed run with an empty replay warms up again. It also carries the stop
//! signal, as every wait it makes must end on it.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use dvac_agent::Pace;
use tokio::sync::Notify;

use crate::metrics::Metrics;

/// The limiter's counts and its wake-ups.
pub struct Limiter {
    pace: Pace,
    slack_env_steps: u64,
    /// Updates applied during this process's lifetime.
    updates: AtomicU64,
    /// Env steps inserted during this process's lifetime.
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
        Self {
            pace,
            slack_env_steps,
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

    /// Whether another update is due: `updates < ratio × (steps − warm-up)`.
    pub fn may_update(&self) -> bool {
        self.updates() < self.pace.updates_due(self.steps.load(Ordering::Acquire))
    }

    /// Whether `n` more env steps may be inserted now. Never blocks during the warm-up.
    pub fn may_insert(&self, n: usize) -> bool {
        let steps = self.steps.load(Ordering::Acquire) + n as u64;
        steps as f64 <= self.pace.env_steps_consumed(self.updates()) + self.slack_env_steps as f64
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

    /// Counts `n` inserted env steps.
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
