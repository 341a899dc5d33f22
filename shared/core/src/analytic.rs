//! Analytic tasks with known optimal policies, for tests that need an [`Env`] but no physics.

use crate::env::{ActionBounds, Env, EnvError, EnvSpec, ObsBlock, Step, StepInfo, clip_action};

/// A one-step task: action `a ∈ [-1, 1]`, reward `r = a`, cost `c = a²`, then the episode
/// terminates. The observation is a constant zero.
///
/// For a weight `w = λ/(1+λ)` the Lagrangian reward `(1−w)·a − w·a²` is maximised by
/// [`QuadraticCostBandit::optimal_action`], `clip((1−w)/(2w), −1, 1)`, whose cost falls as λ
/// rises (the paper's Corollary 4.1): a known answer for λ-conditioned learners.
pub struct QuadraticCostBandit {
    spec: EnvSpec,
    obs: [f32; 1],
    over: bool,
    reset: bool,
}

impl Default for QuadraticCostBandit {
    fn default() -> Self {
        Self::new()
    }
}

impl QuadraticCostBandit {
    /// Registry-free name of the task.
    pub const NAME: &'static str = "QuadraticCostBandit";

    /// A fresh bandit (reset it before stepping).
    pub fn new() -> Self {
        Self {
            spec: EnvSpec {
                task: Self::NAME.into(),
                variant: String::new(),
                observation: vec![ObsBlock { name: "constant".into(), len: 1 }],
                action: ActionBounds { names: vec!["a".into()], low: vec![-1.0], high: vec![1.0] },
                horizon: 1,
                dt: 1.0,
                frame_skip: 1,
            },
            obs: [0.0],
            over: false,
            reset: false,
        }
    }

    /// The λ-optimal action for weight `w = λ/(1+λ)`.
    pub fn optimal_action(w: f64) -> f64 {
        if w <= 0.0 { 1.0 } else { ((1.0 - w) / (2.0 * w)).clamp(-1.0, 1.0) }
    }
}

impl Env for QuadraticCostBandit {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, _seed: u64) -> Result<&[f32], EnvError> {
        self.over = false;
        self.reset = true;
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f32]) -> Result<Step<'_>, EnvError> {
        if !self.reset {
            return Err(EnvError::NotReset);
        }
        if self.over {
            return Err(EnvError::EpisodeOver);
        }
        let mut a = [0.0];
        clip_action(&self.spec.action, action, &mut a)?;
        self.over = true;
        Ok(Step {
            obs: &self.obs,
            reward: a[0],
            cost: a[0] * a[0],
            terminated: true,
            truncated: false,
            info: StepInfo { cost_indicator: 0.0, goal_reached: false },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pays_a_and_costs_a_squared_then_terminates() {
        let mut env = QuadraticCostBandit::new();
        assert_eq!(env.step(&[0.5]).map(|_| ()), Err(EnvError::NotReset));
        env.reset(0).expect("reset");
        let step = env.step(&[0.5]).expect("step");
        assert_eq!((step.reward, step.cost, step.terminated, step.truncated), (0.5, 0.25, true, false));
        assert_eq!(env.step(&[0.5]).map(|_| ()), Err(EnvError::EpisodeOver));
        env.reset(1).expect("reset");
        assert_eq!(env.step(&[3.0]).expect("clipped").reward, 1.0);
    }

    #[test]
    fn optimal_action_solves_the_lagrangian() {
        for w in [0.2, 0.5, 0.67, 0.8, 0.95] {
            let best = QuadraticCostBandit::optimal_action(w);
            let value = |a: f64| (1.0 - w) * a - w * a * a;
            for k in 0..=200 {
                let a = -1.0 + k as f64 / 100.0;
                assert!(value(best) >= value(a) - 1e-12, "w {w}: {best} beaten by {a}");
            }
        }
        assert_eq!(QuadraticCostBandit::optimal_action(0.5), 0.5);
    }
}
