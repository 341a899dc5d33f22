//! What the learner keeps of finished episodes: the recent mean for progress lines, the
//! per-λ histograms, and the queue of episode sums the agent has not seen yet (SAC-PID's
//! controller reads their costs, a gated λ hold their rewards).

use std::collections::VecDeque;
use std::sync::{Mutex, MutexGuard};

use dvac_transport::batch::Episode;

use crate::metrics::{Metrics, lambda_bucket};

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

fn locked<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Pushes and pops of plain numbers: a poisoned lock still holds a consistent queue.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The latest [`RECENT_EPISODES`] episodes' sums.
#[derive(Default)]
pub struct EpisodeStats {
    recent: Mutex<VecDeque<(f64, f64)>>,
}

impl EpisodeStats {
    /// Books finished episodes: the recent window and the episode histograms of `metrics`.
    pub fn record(&self, episodes: &[Episode], metrics: &Metrics) {
        if episodes.is_empty() {
            return;
        }
        let mut recent = locked(&self.recent);
        for e in episodes {
            recent.push_back((e.reward_sum, e.cost_sum));
            if recent.len() > RECENT_EPISODES {
                recent.pop_front();
            }
        }
        drop(recent);
        for e in episodes {
            let bucket = lambda_bucket(f64::from(e.lambda));
            metrics.episode_reward.observe(e.reward_sum);
            metrics.episode_cost.observe(e.cost_sum);
            metrics.episode_reward_by_lambda.with_label_values(&[bucket]).observe(e.reward_sum);
            metrics.episode_cost_by_lambda.with_label_values(&[bucket]).observe(e.cost_sum);
        }
    }

    /// Mean reward and cost of the latest episodes.
    pub fn recent(&self) -> Recent {
        let recent = locked(&self.recent);
        let n = recent.len();
        if n == 0 {
            return Recent::default();
        }
        let (r, c) = recent.iter().fold((0.0, 0.0), |(r, c), &(a, b)| (r + a, c + b));
        Recent { reward_sum: r / n as f64, cost_sum: c / n as f64, episodes: n }
    }
}

/// Episodes' `(reward sum, cost sum)`, oldest first, until the training loop takes them, for
/// an agent that reads them ([`dvac_agent::DvacConfig::reads_episodes`]); for the others
/// nothing is queued.
pub struct EpisodeQueue {
    queue: Option<Mutex<Vec<(f64, f64)>>>,
}

impl EpisodeQueue {
    /// A queue that keeps sums only when `enabled`.
    pub fn new(enabled: bool) -> Self {
        Self { queue: enabled.then(Mutex::default) }
    }

    /// Queues the sums of `episodes`.
    pub fn push(&self, episodes: &[Episode]) {
        if let Some(queue) = &self.queue
            && !episodes.is_empty()
        {
            locked(queue).extend(episodes.iter().map(|e| (e.reward_sum, e.cost_sum)));
        }
    }

    /// The sums queued since the last call, oldest first.
    pub fn take(&self) -> Vec<(f64, f64)> {
        self.queue.as_ref().map(|q| std::mem::take(&mut *locked(q))).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(reward_sum: f64, cost_sum: f64) -> Episode {
        Episode {
            env_index: 0,
            lambda: 1.0,
            reward_sum,
            cost_sum,
            indicator_cost_sum: 0.0,
            length: 1,
            goals: 0,
            terminated: false,
        }
    }

    #[test]
    fn the_recent_window_keeps_the_latest_episodes() {
        let stats = EpisodeStats::default();
        let metrics = Metrics::new();
        assert_eq!(stats.recent(), Recent::default());
        let many: Vec<_> = (0..RECENT_EPISODES + 5).map(|i| episode(i as f64, 1.0)).collect();
        stats.record(&many, &metrics);
        let r = stats.recent();
        assert_eq!(r.episodes, RECENT_EPISODES);
        // Episodes 5..25 remain: their mean reward is 14.5.
        assert_eq!(r.reward_sum, 14.5);
        assert_eq!(metrics.episode_reward.get_sample_count(), many.len() as u64);
    }

    #[test]
    fn episodes_are_queued_only_for_an_agent_that_reads_them() {
        let on = EpisodeQueue::new(true);
        on.push(&[episode(1.0, 3.0), episode(2.0, 4.0)]);
        assert_eq!(on.take(), vec![(1.0, 3.0), (2.0, 4.0)]);
        assert!(on.take().is_empty(), "taken once");
        let off = EpisodeQueue::new(false);
        off.push(&[episode(0.0, 3.0)]);
        assert!(off.take().is_empty());
    }
}
