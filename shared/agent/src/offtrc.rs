//! OffTRC, off-policy trust-region constrained RL (Kim & Oh, RA-L 2022), with the CVaR cut-off
//! at 1 — the expectation constraint the DVAC paper compares against — on the project's policy
//! network.
//!
//! Each env's transitions stay in a FIFO of their own, with the behaviour policy's
//! log-probability of each action. One update, in order (the maths of the authors'
//! `tf1_ver1`):
//! 1. a batch per env: its latest rows and one random contiguous window of older ones;
//! 2. truncated importance weights `ρ̄ = min(1, π_old(a|s)/μ(a|s))` against the behaviour μ;
//! 3. reward and cost values, and λ-returns whose traces are cut by the next row's `ρ̄`;
//! 4. the constrained step on the surrogates `mean(π_θ/π_old · w)` with
//!    `w_R = (ρ̄A − mean)/std` and `w_C = (ρ̄A_C − mean)/(1 − γ)`, against
//!    `c = Ĵ_C − (d/T)/(1 − γ)` where `Ĵ_C` is the latest rows' mean cost per step over `1 − γ`;
//! 5. the trust region shrunk for the replay's distance from the current policy: `δ` with
//!    `δ + √(K·δ) = ε`, `K = KL(μ ‖ π_old)`;
//! 6. the value networks regressed on the λ-returns, full batch.
//!
//! Two departures from the authors' code, both forced by what is stored: `K` is the Monte
//! Carlo estimate `mean(log μ(a|s) − log π_old(a|s))` over the batch's own actions (they were
//! drawn from μ), so a transition carries one log-probability rather than μ's mean and std; and
//! the policy is the project's tanh-squashed Gaussian rather than a sigmoid mean with clipped
//! actions (the KL and the importance ratios are the same over the pre-squash Gaussian).

use std::collections::{BTreeMap, VecDeque};

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::cpo::{centred, normalised};
use crate::error::AgentError;
use crate::error::ConfigError;
use crate::nets::LogStdBounds;
use crate::policy::{Policy, PolicyShape};
use crate::trust::policy::{PolicyBatch, SharedKeys, StepSettings, TrustNets, constrained_step};
use crate::trust::{self, StepOutcome, TrajectoryRow};

/// OffTRC's hyperparameters; the defaults are its code's (`tf1_ver1`) unless said.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OffTrcConfig {
    /// Hidden widths of the policy and both value networks (the project's [64, 64]; OffTRC's
    /// code uses [512, 512]).
    pub hidden: Vec<usize>,
    /// Discount γ (0.99).
    pub gamma: f64,
    /// λ of the returns (0.97).
    pub gae_lambda: f64,
    /// ε, the trust region before its shrinking for the replay's distance (0.001).
    pub max_kl: f64,
    /// Conjugate-gradient iterations per solve (10).
    pub cg_iterations: usize,
    /// Damping of the Fisher-vector product (0.01).
    pub cg_damping: f64,
    /// Line-search tries before the step is refused (15; the authors' search has no cap).
    pub backtrack_steps: usize,
    /// The step's shrink factor per try (0.8).
    pub backtrack_coef: f64,
    /// Adam's learning rate for the value networks (2e-4).
    pub value_lr: f64,
    /// Full-batch Adam steps of the value networks per update (100).
    pub value_epochs: usize,
    /// Transitions kept per env (10,000: 50,000 over its 5 envs).
    pub replay_per_env: usize,
    /// The latest transitions in each batch, over all envs (1,000): they also estimate `Ĵ_C`.
    pub latest_steps: usize,
    /// Transitions per batch, over all envs (5,000).
    pub batch_steps: usize,
    /// The budget d: cost sum per episode.
    pub cost_budget: f64,
    /// The episode length T the budget is spread over: not a key, the learner sets it from
    /// `run.horizon` (1,000 until then).
    #[serde(skip)]
    pub horizon: u32,
    /// Env steps between two updates, over all actors' envs (1,000).
    pub update_every_env_steps: u64,
    /// Bounds of the policy's log σ (the project's; OffTRC's code uses [−4, 2]).
    pub log_std_min: f64,
    /// Upper bound of log σ.
    pub log_std_max: f64,
    /// Seed of the initial weights and the batches' windows.
    pub seed: u64,
}

impl Default for OffTrcConfig {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            gamma: 0.99,
            gae_lambda: 0.97,
            max_kl: 0.001,
            cg_iterations: 10,
            cg_damping: 0.01,
            backtrack_steps: 15,
            backtrack_coef: 0.8,
            value_lr: 2e-4,
            value_epochs: 100,
            replay_per_env: 10_000,
            latest_steps: 1_000,
            batch_steps: 5_000,
            cost_budget: 25.0,
            horizon: 1000,
            update_every_env_steps: 1_000,
            log_std_min: -5.0,
            log_std_max: 2.0,
            seed: 1,
        }
    }
}

impl OffTrcConfig {
    /// Refuses out-of-range values, naming the key.
    ///
    /// # Errors
    /// [`ConfigError::Value`] for the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.shared_keys().validate()?;
        let bad = |key: &str, reason: &str| Err(ConfigError::Value { key: key.into(), reason: reason.into() });
        if self.update_every_env_steps == 0 {
            return bad("update_every_env_steps", "must be ≥ 1");
        }
        if self.replay_per_env == 0 {
            return bad("replay_per_env", "must be ≥ 1");
        }
        if self.latest_steps == 0 || self.latest_steps > self.batch_steps {
            return bad("latest_steps", "must be in 1..=batch_steps");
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

/// One transition with the behaviour policy's log-probability of its action.
#[derive(Clone, Debug, PartialEq)]
pub struct OffTrcRow {
    /// `[obs_dim]`.
    pub obs: Vec<f32>,
    /// `[act_dim]`, in [-1, 1].
    pub action: Vec<f32>,
    /// `log μ(a|s)` of the policy that acted (tanh correction included).
    pub log_prob: f32,
    /// Reward.
    pub reward: f32,
    /// Cost (≥ 0).
    pub cost: f32,
    /// `[obs_dim]`.
    pub next_obs: Vec<f32>,
    /// The episode ended here.
    pub done: bool,
    /// It ended because the task did.
    pub terminal: bool,
}

/// Each env's latest transitions, oldest first, `replay_per_env` at most.
#[derive(Clone, Debug, Default)]
pub struct OffTrcReplay {
    capacity: usize,
    envs: BTreeMap<u64, VecDeque<OffTrcRow>>,
}

impl OffTrcReplay {
    /// An empty replay keeping `capacity` transitions per env.
    pub fn new(capacity: usize) -> Self {
        Self { capacity: capacity.max(1), envs: BTreeMap::new() }
    }

    /// Appends the next transition of env `env` (its rows must come in acting order).
    pub fn push(&mut self, env: u64, row: OffTrcRow) {
        let rows = self.envs.entry(env).or_default();
        if rows.len() == self.capacity {
            rows.pop_front();
        }
        rows.push_back(row);
    }

    /// Transitions held, over all envs.
    pub fn len(&self) -> usize {
        self.envs.values().map(VecDeque::len).sum()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The batch: per env its `latest` rows and one window of up to `window` older ones drawn
    /// uniformly (as the authors', it may overlap the latest). Each segment is a chain of its
    /// own (`chain` ids); `latest` marks the rows of the latest segments.
    fn draw(&self, latest: usize, window: usize, rng: &mut ChaCha8Rng) -> Drawn<'_> {
        let mut drawn = Drawn::default();
        for rows in self.envs.values() {
            let len = rows.len();
            let recent = latest.min(len);
            let mut push = |range: std::ops::Range<usize>, is_latest: bool, chain: u32| {
                for i in range {
                    drawn.rows.push(&rows[i]);
                    drawn.chain.push(chain);
                    drawn.latest.push(is_latest);
                }
            };
            let chain = drawn.segments;
            push(len - recent..len, true, chain);
            drawn.segments += 1;
            let span = (latest + window).min(len).saturating_sub(recent);
            if span > 0 {
                let start = rng.random_range(0..=len - (latest + window).min(len));
                push(start..start + span, false, drawn.segments);
                drawn.segments += 1;
            }
        }
        drawn
    }
}

/// One update's batch, copied out of the replay ([`OffTrc::draw`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OffTrcBatch {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    rows: Vec<BatchRow>,
}

impl OffTrcBatch {
    /// Transitions in the batch.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

/// A batch row's scalars: its segment (`chain`) and whether it is among the latest.
#[derive(Clone, Copy, Debug, PartialEq)]
struct BatchRow {
    log_prob: f32,
    reward: f32,
    cost: f32,
    done: bool,
    terminal: bool,
    chain: u32,
    latest: bool,
}

#[derive(Default)]
struct Drawn<'a> {
    rows: Vec<&'a OffTrcRow>,
    chain: Vec<u32>,
    latest: Vec<bool>,
    segments: u32,
}

/// What one update did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OffTrcStats {
    /// The policy's step (reward surrogate on normalised weights, cost surrogate discounted).
    pub step: StepOutcome,
    /// The constraint's value `c` (discounted scale; > 0: over budget).
    pub constraint: f64,
    /// The trust region δ after shrinking.
    pub max_kl: f64,
    /// The estimate of KL(μ ‖ π_old) that shrank it.
    pub behaviour_kl: f64,
    /// Mean truncated importance weight `ρ̄` over the batch.
    pub mean_trace: f64,
    /// Transitions in the batch.
    pub batch: usize,
    /// Mean squared error of `V` and of `V_c` on their targets, before the regression.
    pub value_loss: [f64; 2],
}

/// The OffTRC learner's networks.
pub struct OffTrc {
    config: OffTrcConfig,
    nets: TrustNets,
    updates: u64,
}

impl OffTrc {
    /// Fresh networks for `obs_dim` observations and `act_dim` actions.
    ///
    /// # Errors
    /// The config's first bad key; tensor errors.
    pub fn new(config: OffTrcConfig, obs_dim: usize, act_dim: usize) -> Result<Self, AgentError> {
        config.validate()?;
        let bounds = LogStdBounds { min: config.log_std_min, max: config.log_std_max };
        let shape = PolicyShape { obs_dim, act_dim, hidden: config.hidden.clone(), bounds };
        let nets = TrustNets::new(shape, config.value_lr, config.seed)?;
        Ok(Self { config, nets, updates: 0 })
    }

    /// The hyperparameters.
    pub fn config(&self) -> &OffTrcConfig {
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

    /// One OffTRC update from `replay`: [`OffTrc::draw`], then [`OffTrc::update_on`].
    ///
    /// # Errors
    /// [`AgentError::ReplayTooSmall`] for an empty replay, [`AgentError::Dimension`] for rows
    /// of the wrong width; tensor errors.
    pub fn update(&mut self, replay: &OffTrcReplay) -> Result<OffTrcStats, AgentError> {
        let batch = self.draw(replay)?;
        self.update_on(&batch)
    }

    /// The next update's batch, copied out of `replay` (the learner draws under the replay's
    /// lock and updates outside it): per env its latest rows and one window of older ones.
    ///
    /// # Errors
    /// [`AgentError::ReplayTooSmall`] for an empty replay, [`AgentError::Dimension`] for rows
    /// of the wrong width.
    pub fn draw(&mut self, replay: &OffTrcReplay) -> Result<OffTrcBatch, AgentError> {
        let envs = replay.envs.len().max(1);
        let latest = (self.config.latest_steps / envs).max(1);
        let window = (self.config.batch_steps / envs).saturating_sub(latest);
        let drawn = replay.draw(latest, window, &mut self.nets.rng);
        let n = drawn.rows.len();
        if n == 0 {
            return Err(AgentError::ReplayTooSmall { held: 0, batch: 1 });
        }
        let (o, a) = (self.nets.shape.obs_dim, self.nets.shape.act_dim);
        let column = |f: fn(&OffTrcRow) -> &[f32], width: usize, what: &'static str| -> Result<Vec<f32>, AgentError> {
            let mut out = Vec::with_capacity(n * width);
            for row in &drawn.rows {
                let v = f(row);
                if v.len() != width {
                    return Err(AgentError::Dimension { what, expected: width, got: v.len() });
                }
                out.extend_from_slice(v);
            }
            Ok(out)
        };
        Ok(OffTrcBatch {
            obs: column(|r| &r.obs, o, "replay obs")?,
            next_obs: column(|r| &r.next_obs, o, "replay next_obs")?,
            action: column(|r| &r.action, a, "replay action")?,
            rows: drawn
                .rows
                .iter()
                .zip(drawn.chain.iter().zip(&drawn.latest))
                .map(|(r, (&chain, &latest))| BatchRow {
                    log_prob: r.log_prob,
                    reward: r.reward,
                    cost: r.cost,
                    done: r.done,
                    terminal: r.terminal,
                    chain,
                    latest,
                })
                .collect(),
        })
    }

    /// One OffTRC update on a batch from [`OffTrc::draw`].
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for a batch of the wrong width; tensor errors.
    pub fn update_on(&mut self, drawn: &OffTrcBatch) -> Result<OffTrcStats, AgentError> {
        let (o, a) = (self.nets.shape.obs_dim, self.nets.shape.act_dim);
        let n = drawn.rows.len();
        let fields = [
            ("batch obs", drawn.obs.len(), n * o),
            ("batch next_obs", drawn.next_obs.len(), n * o),
            ("batch action", drawn.action.len(), n * a),
        ];
        for (what, got, expected) in fields {
            if got != expected || n == 0 {
                return Err(AgentError::Dimension { what, expected: expected.max(1), got });
            }
        }
        let (obs_flat, next_flat, action) = (&drawn.obs, &drawn.next_obs, &drawn.action);
        let device = Device::Cpu;
        let (obs, next_obs) =
            (Tensor::from_slice(obs_flat, (n, o), &device)?, Tensor::from_slice(next_flat, (n, o), &device)?);

        // 2. ρ̄ = min(1, π_old/μ) and the behaviour's distance, over the batch's actions.
        let batch = PolicyBatch::new(&self.nets.policy, self.nets.shape.bounds, obs_flat, o, action, a)?;
        let old_log_prob = batch.old_log_prob_squashed()?;
        let log_ratio: Vec<f64> =
            old_log_prob.iter().zip(&drawn.rows).map(|(&p, r)| f64::from(p) - f64::from(r.log_prob)).collect();
        let trace: Vec<f32> = log_ratio.iter().map(|&l| l.exp().min(1.0) as f32).collect();
        let behaviour_kl = (-log_ratio.iter().sum::<f64>() / n as f64).max(0.0);
        let epsilon = self.config.max_kl;
        let max_kl = (0.5 * ((behaviour_kl + 4.0 * epsilon).sqrt() - behaviour_kl.sqrt())).powi(2).min(epsilon);

        // 3. λ-returns with traces cut by the next row's ρ̄.
        let values = self.nets.values.predict(&obs)?;
        let next_values = self.nets.values.predict(&next_obs)?;
        let returns = |signal: fn(&BatchRow) -> f32, m: usize| {
            let rows: Vec<TrajectoryRow> = (0..n)
                .map(|i| TrajectoryRow {
                    env: drawn.rows[i].chain,
                    reward: signal(&drawn.rows[i]),
                    value: values[m][i],
                    next_value: next_values[m][i],
                    done: drawn.rows[i].done,
                    terminal: drawn.rows[i].terminal,
                    trace: trace[i],
                })
                .collect();
            trust::gae(&rows, self.config.gamma, self.config.gae_lambda)
        };
        let (reward_adv, cost_adv) = (returns(|r| r.reward, 0), returns(|r| r.cost, 1));

        // 4–5. The step.
        let weigh = |adv: &[f32]| -> Vec<f32> { adv.iter().zip(&trace).map(|(x, t)| x * t).collect() };
        let discount = 1.0 / (1.0 - self.config.gamma);
        let cost_weights: Vec<f32> =
            centred(&weigh(&cost_adv.advantages)).iter().map(|&w| (f64::from(w) * discount) as f32).collect();
        let recent: Vec<f64> = drawn.rows.iter().filter(|r| r.latest).map(|r| f64::from(r.cost)).collect();
        let cost_rate = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
        let budget_rate = self.config.cost_budget / f64::from(self.config.horizon);
        let constraint = (cost_rate - budget_rate) * discount;
        let settings = StepSettings {
            max_kl,
            cg_iterations: self.config.cg_iterations,
            cg_damping: self.config.cg_damping,
            backtrack_steps: self.config.backtrack_steps,
            backtrack_coef: self.config.backtrack_coef,
        };
        let step = constrained_step(
            &self.nets.policy,
            self.nets.shape.bounds,
            &batch,
            &normalised(&weigh(&reward_adv.advantages)),
            &cost_weights,
            constraint,
            settings,
        )?;

        // 6. The values.
        let value_loss = self.nets.values.fit(
            &obs,
            [&reward_adv.returns, &cost_adv.returns],
            self.config.value_epochs,
            None,
            &mut self.nets.rng,
        )?;
        self.updates += 1;
        Ok(OffTrcStats {
            step,
            constraint,
            max_kl,
            behaviour_kl,
            mean_trace: trace.iter().map(|&t| f64::from(t)).sum::<f64>() / n as f64,
            batch: batch.rows(),
            value_loss,
        })
    }
}

#[cfg(test)]
mod tests;
