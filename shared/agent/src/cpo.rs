//! CPO, constrained policy optimisation (Achiam et al. 2017), on the project's policy network:
//! an on-policy trust-region update from one rollout of the current policy, which then is
//! discarded.
//!
//! One update, in order:
//! 1. reward and cost values `V`, `V_c` at every state of the rollout, and GAE for both;
//! 2. the gradients at the current parameters of the reward surrogate `g` and the cost
//!    surrogate `b`, with the reward advantages normalised (the step does not depend on their
//!    scale) and the cost advantages only centred (the constraint does);
//! 3. `H⁻¹g` and `H⁻¹b` by conjugate gradient on the policy's Fisher-vector product, and the
//!    closed-form step of [`crate::trust::cpo_step`] for the constraint `c + bᵀx ≤ 0`;
//! 4. a backtracking line search on the exact KL and the surrogates;
//! 5. the value networks regressed on the GAE targets.
//!
//! The budget is the per-episode cost sum `d`. Like the surrogates, the constraint is per step:
//! `c = (mean cost per step of the rollout) − d/T` with `T` the episode length (what
//! safety-starter-agents does by dividing the episode cost's excess by the episode length).
//! The policy is the universal policy's network with its λ input held at 0, so actors, weight
//! publication, checkpoints and evaluation treat it as they treat the SAC baselines.

use candle_core::{Device, Tensor};

use crate::error::AgentError;
use crate::error::ConfigError;
use crate::nets::LogStdBounds;
use crate::policy::{Policy, PolicyShape};
use crate::trust::policy::{PolicyBatch, SharedKeys, StepSettings, TrustNets, constrained_step};
use crate::trust::{self, StepOutcome, TrajectoryRow};

/// CPO's hyperparameters; the defaults are the CPO paper's and OmniSafe's where they state one.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CpoConfig {
    /// Hidden widths of the policy and of both value networks.
    pub hidden: Vec<usize>,
    /// Discount γ (0.99).
    pub gamma: f64,
    /// GAE's λ (0.97, as in OffTRC's code; OmniSafe uses 0.95).
    pub gae_lambda: f64,
    /// The trust region: the bound δ on the mean KL of a step (0.01, the CPO paper's).
    pub max_kl: f64,
    /// Conjugate-gradient iterations per solve (15, OmniSafe's).
    pub cg_iterations: usize,
    /// Damping added to the Fisher-vector product (0.1, OmniSafe's).
    pub cg_damping: f64,
    /// Line-search halvings tried before the step is refused (15, OmniSafe's).
    pub backtrack_steps: usize,
    /// The step's shrink factor per line-search try (0.8, OmniSafe's).
    pub backtrack_coef: f64,
    /// Adam's learning rate for the value networks (1e-3, OmniSafe's).
    pub value_lr: f64,
    /// Passes over the rollout per value update (10, OmniSafe's `update_iters`).
    pub value_epochs: usize,
    /// Minibatch of the value regression (128).
    pub value_batch: usize,
    /// The budget d: cost sum per episode.
    pub cost_budget: f64,
    /// The episode length T the budget is spread over: not a key, the learner sets it from
    /// `run.horizon` (1,000 until then).
    #[serde(skip)]
    pub horizon: u32,
    /// Env steps per rollout, over all actors' envs: the learner gathers this many transitions
    /// acted with the current policy version, updates, and discards them (4,000; OmniSafe's
    /// Safety-Gymnasium runs use 20,000 per epoch).
    pub rollout_env_steps: u64,
    /// Bounds of the policy's log σ.
    pub log_std_min: f64,
    /// Upper bound of log σ.
    pub log_std_max: f64,
    /// Seed of the initial weights and the minibatch order.
    pub seed: u64,
}

impl Default for CpoConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            gamma: 0.99,
            gae_lambda: 0.97,
            max_kl: 0.01,
            cg_iterations: 15,
            cg_damping: 0.1,
            backtrack_steps: 15,
            backtrack_coef: 0.8,
            value_lr: 1e-3,
            value_epochs: 10,
            value_batch: 128,
            cost_budget: 25.0,
            horizon: 1000,
            rollout_env_steps: 4_000,
            log_std_min: -5.0,
            log_std_max: 2.0,
            seed: 1,
        }
    }
}

impl CpoConfig {
    /// Refuses out-of-range values, naming the key.
    ///
    /// # Errors
    /// [`ConfigError::Value`] for the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.shared_keys().validate()?;
        if self.rollout_env_steps == 0 {
            return Err(ConfigError::Value { key: "rollout_env_steps".into(), reason: "must be ≥ 1".into() });
        }
        if self.value_batch == 0 {
            return Err(ConfigError::Value { key: "value_batch".into(), reason: "must be ≥ 1".into() });
        }
        Ok(())
    }

    fn shared_keys(&self) -> SharedKeys<'_> {
        SharedKeys {
            hidden: &self.hidden,
            gamma: self.gamma,
            gae_lambda: self.gae_lambda,
            max_kl: self.max_kl,
            cg_iterations: self.cg_iterations,
            cg_damping: self.cg_damping,
            backtrack_coef: self.backtrack_coef,
            value_lr: self.value_lr,
            cost_budget: self.cost_budget,
            horizon: self.horizon,
            log_std: (self.log_std_min, self.log_std_max),
        }
    }
}

/// One on-policy rollout: rows in acting order, several envs interleaved.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rollout {
    /// `[N, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[N, act_dim]`, in [-1, 1].
    pub action: Vec<f32>,
    /// `[N]`.
    pub reward: Vec<f32>,
    /// `[N]`.
    pub cost: Vec<f32>,
    /// `[N, obs_dim]`.
    pub next_obs: Vec<f32>,
    /// `[N]`: the episode ended at this row.
    pub done: Vec<bool>,
    /// `[N]`: it ended because the task did (no bootstrap from `next_obs`).
    pub terminal: Vec<bool>,
    /// `[N]`: which env the row came from.
    pub env: Vec<u32>,
}

impl Rollout {
    /// Rows held.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// Whether it holds no row.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    fn check(&self, obs_dim: usize, act_dim: usize) -> Result<(), AgentError> {
        let n = self.len();
        let fields = [
            ("rollout obs", self.obs.len(), n * obs_dim),
            ("rollout action", self.action.len(), n * act_dim),
            ("rollout cost", self.cost.len(), n),
            ("rollout next_obs", self.next_obs.len(), n * obs_dim),
            ("rollout done", self.done.len(), n),
            ("rollout terminal", self.terminal.len(), n),
            ("rollout env", self.env.len(), n),
        ];
        for (what, got, expected) in fields {
            if got != expected {
                return Err(AgentError::Dimension { what, expected, got });
            }
        }
        if n == 0 {
            return Err(AgentError::Dimension { what: "rollout rows", expected: 1, got: 0 });
        }
        Ok(())
    }
}

/// What one update did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CpoStats {
    /// The policy's step (reward surrogate on normalised advantages, cost surrogate per step).
    pub step: StepOutcome,
    /// The constraint's value `c` (per step; > 0: over budget).
    pub constraint: f64,
    /// Mean squared error of `V` and of `V_c` on their targets, before the regression.
    pub value_loss: [f64; 2],
}

/// The CPO learner's networks and optimiser.
pub struct Cpo {
    config: CpoConfig,
    nets: TrustNets,
    updates: u64,
}

impl Cpo {
    /// Fresh networks for `obs_dim` observations and `act_dim` actions.
    ///
    /// # Errors
    /// The config's first bad key; tensor errors.
    pub fn new(config: CpoConfig, obs_dim: usize, act_dim: usize) -> Result<Self, AgentError> {
        config.validate()?;
        let bounds = LogStdBounds { min: config.log_std_min, max: config.log_std_max };
        let shape = PolicyShape { obs_dim, act_dim, hidden: config.hidden.clone(), bounds };
        let nets = TrustNets::new(shape, config.value_lr, config.seed)?;
        Ok(Self { config, nets, updates: 0 })
    }

    /// The hyperparameters.
    pub fn config(&self) -> &CpoConfig {
        &self.config
    }

    /// Updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    pub(crate) fn nets(&self) -> &TrustNets {
        &self.nets
    }

    pub(crate) fn nets_mut(&mut self) -> &mut TrustNets {
        &mut self.nets
    }

    pub(crate) fn set_updates(&mut self, updates: u64) {
        self.updates = updates;
    }

    /// The policy's shape (λ input included, held at 0).
    pub fn policy_shape(&self) -> PolicyShape {
        self.nets.shape.clone()
    }

    /// A copy of the current policy, to act with (at w = 0).
    ///
    /// # Errors
    /// Tensor errors (allocation).
    pub fn policy_snapshot(&self) -> Result<Policy, AgentError> {
        self.nets.snapshot()
    }

    /// One CPO update from `rollout`, acted with the current policy.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for a malformed rollout; tensor errors.
    pub fn update(&mut self, rollout: &Rollout) -> Result<CpoStats, AgentError> {
        rollout.check(self.nets.shape.obs_dim, self.nets.shape.act_dim)?;
        let n = rollout.len();
        let device = Device::Cpu;
        let obs = Tensor::from_slice(&rollout.obs, (n, self.nets.shape.obs_dim), &device)?;
        let next_obs = Tensor::from_slice(&rollout.next_obs, (n, self.nets.shape.obs_dim), &device)?;

        // 1. Values and GAE.
        let values = self.nets.values.predict(&obs)?;
        let next_values = self.nets.values.predict(&next_obs)?;
        let chain = |signal: &[f32], m: usize| {
            let rows: Vec<TrajectoryRow> = (0..n)
                .map(|i| TrajectoryRow {
                    env: rollout.env[i],
                    reward: signal[i],
                    value: values[m][i],
                    next_value: next_values[m][i],
                    done: rollout.done[i],
                    terminal: rollout.terminal[i],
                    trace: 1.0,
                })
                .collect();
            trust::gae(&rows, self.config.gamma, self.config.gae_lambda)
        };
        let (reward_adv, cost_adv) = (chain(&rollout.reward, 0), chain(&rollout.cost, 1));

        // 2–4. The step, on the surrogates mean(π_θ/π_old · A) with the reward advantages
        // normalised and the cost advantages centred, against the per-step constraint.
        let batch = PolicyBatch::new(
            &self.nets.policy,
            self.nets.shape.bounds,
            &rollout.obs,
            self.nets.shape.obs_dim,
            &rollout.action,
            self.nets.shape.act_dim,
        )?;
        let mean_cost = rollout.cost.iter().map(|&c| f64::from(c)).sum::<f64>() / n as f64;
        let constraint = mean_cost - self.config.cost_budget / f64::from(self.config.horizon);
        let outcome = constrained_step(
            &self.nets.policy,
            self.nets.shape.bounds,
            &batch,
            &normalised(&reward_adv.advantages),
            &centred(&cost_adv.advantages),
            constraint,
            self.step_settings(),
        )?;

        // 5. The values, regressed on the GAE targets.
        let value_loss = self.nets.values.fit(
            &obs,
            [&reward_adv.returns, &cost_adv.returns],
            self.config.value_epochs,
            Some(self.config.value_batch),
            &mut self.nets.rng,
        )?;
        self.updates += 1;
        Ok(CpoStats { step: outcome, constraint, value_loss })
    }

    fn step_settings(&self) -> StepSettings {
        StepSettings {
            max_kl: self.config.max_kl,
            cg_iterations: self.config.cg_iterations,
            cg_damping: self.config.cg_damping,
            backtrack_steps: self.config.backtrack_steps,
            backtrack_coef: self.config.backtrack_coef,
        }
    }
}

pub(crate) fn normalised(v: &[f32]) -> Vec<f32> {
    let n = v.len().max(1) as f64;
    let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let var = v.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt().max(1e-8);
    v.iter().map(|&x| ((f64::from(x) - mean) / std) as f32).collect()
}

pub(crate) fn centred(v: &[f32]) -> Vec<f32> {
    let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len().max(1) as f64;
    v.iter().map(|&x| (f64::from(x) - mean) as f32).collect()
}

#[cfg(test)]
mod tests;
