//! The λ curriculum's hold: how long training stays at the held λ (λ = 0 for DVAC) before the
//! prior opens. Fixed, it ends at `lambda_curriculum_start` updates; gated, it lasts past that
//! until the latest training episodes' mean reward sum reaches `lambda_curriculum_gate_return`,
//! or until its cap `lambda_curriculum_start_max` ([`DvacConfig`]).

use std::collections::VecDeque;

use crate::DvacConfig;

/// Where a gated hold stands: the reward sums its gate reads and the update it ended at. It is
/// kept in checkpoints, so a resumed run neither reopens nor re-waits. For a fixed hold it
/// stays empty: the update count alone says where that one is.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Hold {
    /// Reward sums of the latest episodes finished during the hold, oldest first.
    returns: VecDeque<f64>,
    /// The update the hold ended at; `None` while it lasts.
    ended_at: Option<u64>,
}

impl Hold {
    /// Whether nothing is recorded (a fixed hold, or a gated one before its first episode).
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }

    /// The update the hold ended at under `config`, after `updates` updates; `None` while it
    /// lasts. Without a curriculum that is update 0.
    pub fn ended_at(&self, config: &DvacConfig, updates: u64) -> Option<u64> {
        match config.lambda_curriculum_gate_return {
            None => (updates >= config.lambda_curriculum_start).then_some(config.lambda_curriculum_start),
            Some(_) => self.ended_at,
        }
    }

    /// Whether training is still held after `updates` updates.
    pub fn holds(&self, config: &DvacConfig, updates: u64) -> bool {
        self.ended_at(config, updates).is_none()
    }

    /// The gate's mean over its window, once the window is full.
    pub fn mean_return(&self, config: &DvacConfig) -> Option<f64> {
        let n = self.returns.len();
        (n > 0 && n >= config.lambda_curriculum_gate_episodes).then(|| self.returns.iter().sum::<f64>() / n as f64)
    }

    /// Books a training episode's reward sum while a gated hold lasts (otherwise it is not
    /// needed, and dropped). A non-finite sum is dropped too: actors validate their sums.
    pub fn observe(&mut self, config: &DvacConfig, reward_sum: f64) {
        if config.lambda_curriculum_gate_return.is_none() || self.ended_at.is_some() || !reward_sum.is_finite() {
            return;
        }
        self.returns.push_back(reward_sum);
        while self.returns.len() > config.lambda_curriculum_gate_episodes {
            self.returns.pop_front();
        }
    }

    /// Ends a gated hold at `updates` when its gate passes (past `lambda_curriculum_start`)
    /// or its cap is reached; returns whether it ended here. A fixed hold needs no call.
    pub fn advance(&mut self, config: &DvacConfig, updates: u64) -> bool {
        let Some(bar) = config.lambda_curriculum_gate_return else { return false };
        if self.ended_at.is_some() || updates < config.lambda_curriculum_start {
            return false;
        }
        let mean = self.mean_return(config);
        let passed = mean.is_some_and(|m| m >= bar);
        if !passed && updates < config.lambda_curriculum_start_max {
            return false;
        }
        self.ended_at = Some(updates);
        match mean {
            Some(mean) if passed => {
                tracing::info!(updates, mean, bar, "the λ hold ended: the training return reached the gate's bar")
            }
            _ => tracing::warn!(
                updates,
                mean = mean.unwrap_or(f64::NAN),
                bar,
                "the λ hold ended at its cap (lambda_curriculum_start_max) below the gate's bar"
            ),
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gated(start: u64, bar: f64, episodes: usize, cap: u64) -> DvacConfig {
        DvacConfig {
            lambda_curriculum_start: start,
            lambda_curriculum_updates: 10,
            lambda_curriculum_gate_return: Some(bar),
            lambda_curriculum_gate_episodes: episodes,
            lambda_curriculum_start_max: cap,
            ..DvacConfig::default()
        }
    }

    #[test]
    fn a_fixed_hold_ends_at_its_start_and_records_nothing() {
        let config = DvacConfig { lambda_curriculum_start: 100, ..DvacConfig::default() };
        let mut hold = Hold::default();
        hold.observe(&config, 50.0);
        assert!(!hold.advance(&config, 100));
        assert!(hold.is_empty(), "a fixed hold keeps no state");
        assert_eq!(hold.ended_at(&config, 99), None);
        assert_eq!(hold.ended_at(&config, 100), Some(100));
        assert_eq!(hold.ended_at(&config, 5_000), Some(100));
        assert_eq!(Hold::default().ended_at(&DvacConfig::default(), 0), Some(0), "no curriculum: never held");
    }

    #[test]
    fn a_gated_hold_waits_for_the_bar_over_a_full_window() {
        let config = gated(100, 10.0, 3, 1_000);
        let mut hold = Hold::default();
        for r in [20.0, 20.0, 20.0] {
            hold.observe(&config, r);
        }
        assert!(!hold.advance(&config, 99), "never before lambda_curriculum_start");
        assert!(hold.holds(&config, 99));
        // Past the start, the window's mean (low returns push the high ones out) decides.
        for r in [2.0, 4.0, 9.0] {
            hold.observe(&config, r);
        }
        assert_eq!(hold.mean_return(&config), Some(5.0));
        assert!(!hold.advance(&config, 100));
        hold.observe(&config, f64::NAN);
        hold.observe(&config, 18.0);
        hold.observe(&config, 12.0);
        assert_eq!(hold.mean_return(&config), Some(13.0), "9, 18, 12: the NaN was dropped");
        assert!(hold.advance(&config, 250));
        assert_eq!(hold.ended_at(&config, 250), Some(250));
        assert_eq!(hold.ended_at(&config, 9_000), Some(250), "it stays open");
        assert!(!hold.advance(&config, 251), "it ends once");
        let kept = hold.clone();
        hold.observe(&config, -50.0);
        assert_eq!(hold, kept, "after the hold, returns are not booked");
    }

    #[test]
    fn a_gated_hold_ends_at_its_cap_and_a_short_window_never_passes() {
        let config = gated(100, 10.0, 3, 400);
        let mut hold = Hold::default();
        hold.observe(&config, 50.0);
        hold.observe(&config, 50.0);
        assert_eq!(hold.mean_return(&config), None, "two of three episodes");
        assert!(!hold.advance(&config, 399));
        assert!(hold.advance(&config, 400));
        assert_eq!(hold.ended_at(&config, 400), Some(400));
    }

    #[test]
    fn the_gate_s_keys_are_validated() {
        let refused = |config: DvacConfig, key: &str| match config.validate() {
            Err(crate::ConfigError::Value { key: k, .. }) => assert_eq!(k, key),
            other => panic!("{key}: {other:?}"),
        };
        assert_eq!(gated(100, 10.0, 20, 100).validate(), Ok(()));
        refused(gated(100, 10.0, 20, 99), "lambda_curriculum_start_max");
        refused(gated(0, 10.0, 20, 0), "lambda_curriculum_start_max");
        refused(gated(100, f64::NAN, 20, 200), "lambda_curriculum_gate_return");
        refused(gated(100, 10.0, 0, 200), "lambda_curriculum_gate_episodes");
        let uncapped = DvacConfig { lambda_curriculum_start_max: 5, ..DvacConfig::default() };
        refused(uncapped, "lambda_curriculum_start_max");
        let text =
            "lambda_curriculum_start = 10\nlambda_curriculum_gate_return = 15.0\nlambda_curriculum_start_max = 40\n";
        let parsed = DvacConfig::from_toml(text).expect("a gated hold");
        assert_eq!(DvacConfig::from_toml(&parsed.to_toml()), Ok(parsed));
    }
}
