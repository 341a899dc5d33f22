//! The DVAC learner: universal policy π(a|s,λ), twin Q(s,a,λ) and cost Q_c(s,a,λ), and the
//! update of Algorithm 1 (lines 10–16).

mod split;
mod step;

use std::sync::Arc;

#[cfg(any(test, feature = "test-hooks"))]
use candle_core::Device;
use candle_core::{Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::config::{AlphaMode, DvacConfig, LambdaRole};
use crate::ensemble::EnsembleGrads;
pub use crate::error::AgentError;
use crate::hold::Hold;
use crate::nets::{COST_CRITIC, Ensemble, Layers, LogStdBounds, concat_rows_into, critic_members};
#[cfg(any(test, feature = "test-hooks"))]
use crate::nets::{mean_action, sample_policy};
use crate::optim::{Adam, ScalarAdam};
use crate::pid::{PidError, PidLagrangian};
use crate::policy::{ActMode, CostModel, Policy, PolicyShape, act_with};
use crate::prior::{LambdaPrior, w_of_lambda};
use crate::replay::{Batch, Replay};
use step::Workspace;

/// Figures of one update, for logs and metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct UpdateStats {
    /// Twin-Q Bellman loss (eq. 28, summed over the twins).
    pub critic_loss: f32,
    /// Cost-critic Bellman loss (eq. 29).
    pub cost_critic_loss: f32,
    /// Conservative term of eq. 32 (before its weight).
    pub conservative: f32,
    /// Actor loss of eq. 33.
    pub actor_loss: f32,
    /// Temperature α used in this update.
    pub alpha: f32,
    /// Policy entropy estimate `−E[log π]`.
    pub entropy: f32,
    /// Mean of the twin Q on replay pairs.
    pub q_mean: f32,
    /// Mean of Q_c on replay pairs.
    pub qc_mean: f32,
}

/// One batch as the rows the networks read, with the λ feature and the policy noise drawn
/// for it.
#[derive(Clone, Default)]
pub struct Inputs {
    batch: usize,
    /// `[B, obs]`.
    obs: Vec<f32>,
    /// `[B, obs]`.
    next_obs: Vec<f32>,
    /// `[B]`.
    reward: Vec<f32>,
    /// `[B]`.
    cost: Vec<f32>,
    /// `[B]`: 0 for terminated transitions.
    not_done: Vec<f32>,
    /// `[B]`: the λ feature of each transition.
    w: Vec<f32>,
    /// `[s, a, w]`, `[B, obs + act + 1]`.
    x_q: Vec<f32>,
    /// `[s, w]`, `[B, obs + 1]`.
    x_pi: Vec<f32>,
    /// `[s′, w]`, `[B, obs + 1]`.
    x_pi_next: Vec<f32>,
    /// Policy noise at `s`, `[B, act]`.
    eps: Vec<f32>,
    /// Policy noise at `s′`, `[B, act]`.
    eps_next: Vec<f32>,
}

impl Inputs {
    /// Builds the rows from `batch`, given `w`, `eps` and `eps_next` already in place; the
    /// buffers keep their capacity across batches.
    fn fill(&mut self, batch: &Batch, obs_dim: usize, act_dim: usize) -> Result<(), AgentError> {
        let (b, o, a) = (batch.len(), obs_dim, act_dim);
        let checks = [
            ("batch.obs", batch.obs.len(), b * o),
            ("batch.action", batch.action.len(), b * a),
            ("batch.next_obs", batch.next_obs.len(), b * o),
            ("batch.cost", batch.cost.len(), b),
            ("batch.terminated", batch.terminated.len(), b),
            ("w", self.w.len(), b),
            ("eps", self.eps.len(), b * a),
            ("eps_next", self.eps_next.len(), b * a),
        ];
        for (what, got, expected) in checks {
            if got != expected {
                return Err(AgentError::Dimension { what, expected, got });
            }
        }
        self.batch = b;
        let copy = |dst: &mut Vec<f32>, src: &[f32]| {
            dst.clear();
            dst.extend_from_slice(src);
        };
        copy(&mut self.obs, &batch.obs);
        copy(&mut self.next_obs, &batch.next_obs);
        copy(&mut self.reward, &batch.reward);
        copy(&mut self.cost, &batch.cost);
        self.not_done.clear();
        self.not_done.extend(batch.terminated.iter().map(|d| 1.0 - d));
        concat_rows_into(&mut self.x_q, b, &[(&batch.obs, o), (&batch.action, a), (&self.w, 1)]);
        concat_rows_into(&mut self.x_pi, b, &[(&batch.obs, o), (&self.w, 1)]);
        concat_rows_into(&mut self.x_pi_next, b, &[(&batch.next_obs, o), (&self.w, 1)]);
        Ok(())
    }
}

/// Bellman targets of one batch (a test hook: [`Dvac::targets`]).
#[cfg(any(test, feature = "test-hooks"))]
pub struct Targets {
    /// `[members, B, 1]`: Q̂ for each twin, then Q̂_c for each member of Q_c.
    pub all: Tensor,
    /// Q̂ of eq. 30, `[B]`.
    pub q: Vec<f32>,
    /// Q̂_c of eq. 31, `[B]` (a pair on its own targets: `[members, B]`, each member's own).
    pub qc: Vec<f32>,
    /// The next actions `a′ ~ π(·|s′,λ)` used, `[B, A]`.
    pub next_action: Vec<f32>,
    /// Their log-densities, `[B]`.
    pub next_log_prob: Vec<f32>,
}

/// The one λ of a baseline and what moves it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Multiplier {
    /// `sac-lag`: λ held where the config put it.
    Fixed {
        /// λ.
        lambda: f64,
    },
    /// `sac-pid`: λ set by the PI(D) controller from measured episode costs.
    Pid(PidLagrangian),
}

impl Multiplier {
    /// The λ in use.
    pub fn lambda(&self) -> f64 {
        match self {
            Multiplier::Fixed { lambda } => *lambda,
            Multiplier::Pid(pid) => pid.lambda(),
        }
    }

    /// The λ acted and trained with: [`Multiplier::lambda`], but 0 for `sac-lag` while the λ
    /// curriculum's hold lasts (`held`; `sac-pid`'s controller holds its `lambda_init` itself).
    pub fn acting_lambda(&self, held: bool) -> f64 {
        match self {
            Multiplier::Fixed { .. } if held => 0.0,
            m => m.lambda(),
        }
    }

    /// The multiplier `config` asks for: none for DVAC.
    ///
    /// # Errors
    /// [`PidError`] for a bad controller config or budget.
    pub fn of_config(config: &DvacConfig) -> Result<Option<Self>, PidError> {
        Ok(match config.algorithm.traits().lambda {
            LambdaRole::Input | LambdaRole::Absent => None,
            LambdaRole::Fixed => Some(Multiplier::Fixed { lambda: config.lambda_prior.lambda_max() }),
            LambdaRole::Controlled => {
                Some(Multiplier::Pid(PidLagrangian::new(config.pid.clone(), config.cost_budget)?))
            }
        })
    }
}

/// The DVAC agent: networks, target critics, optimisers, temperature and counters.
pub struct Dvac {
    pub(crate) config: DvacConfig,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    pub(crate) policy: Ensemble,
    pub(crate) critic: Ensemble,
    pub(crate) critic_target: Layers,
    pub(crate) policy_opt: Adam,
    pub(crate) critic_opt: Adam,
    pub(crate) log_alpha: f64,
    pub(crate) alpha_opt: ScalarAdam,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) updates: u64,
    /// The baselines' one λ (`None` for DVAC).
    pub(crate) multiplier: Option<Multiplier>,
    /// Where the λ curriculum's hold stands.
    pub(crate) hold: Hold,
    batch: Batch,
    /// The rows of the batch being learned from, reused across updates.
    inputs: Arc<Inputs>,
    /// Activation and gradient buffers of the update, reused across updates.
    work: Workspace,
    /// The worker pool of an update split across threads ([`Dvac::set_threads`]); `None`: the
    /// update runs on the calling thread.
    split: Option<Box<split::Split>>,
    /// Whether updates leave the policy and α as they are ([`Dvac::set_policy_frozen`]).
    policy_frozen: bool,
}

#[cfg(any(test, feature = "test-hooks"))]
fn matrix(data: Vec<f32>, rows: usize, cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_vec(data, (rows, cols), &Device::Cpu)
}

#[cfg(any(test, feature = "test-hooks"))]
fn member(t: &Tensor, i: usize) -> candle_core::Result<Tensor> {
    t.narrow(0, i, 1)?.squeeze(0)
}

impl Dvac {
    /// A freshly initialised agent for observations of `obs_dim` and actions of `act_dim`
    /// (actions in [-1, 1]).
    ///
    /// # Errors
    /// An invalid config, or tensor allocation failure.
    pub fn new(config: DvacConfig, obs_dim: usize, act_dim: usize) -> Result<Self, AgentError> {
        config.validate()?;
        if config.algorithm.traits().trust_region() {
            let expected = "an actor-critic (dvac, sac-pid, sac-lag): build it as a TrustAgent";
            return Err(AgentError::WrongLearner { algorithm: config.algorithm.name(), expected });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let sizes = |input: usize, output: usize| {
            let mut s = vec![input];
            s.extend(&config.hidden);
            s.push(output);
            s
        };
        let policy_sizes = sizes(obs_dim + 1, 2 * act_dim);
        let critic_sizes = sizes(obs_dim + act_dim + 1, 1);
        let mut policy = Ensemble::new(1, &policy_sizes, &mut rng)?;
        let mut critic = Ensemble::new(critic_members(config.cost_critics), &critic_sizes, &mut rng)?;
        let mut policy_opt = Adam::new(config.actor_lr, &params(&policy));
        let mut critic_opt = Adam::new(config.critic_lr, &params(&critic));
        // The λ feature is every network's last input; its gain is kept in the first layers.
        let gain = config.lambda_feature_gain as f32;
        if gain != 1.0 {
            policy_opt = policy_opt.with_row_gain(0, policy.gain_input_row(obs_dim, gain)?)?;
            critic_opt = critic_opt.with_row_gain(0, critic.gain_input_row(obs_dim + act_dim, gain)?)?;
        }
        let critic_target = critic.snapshot()?;
        Ok(Self {
            log_alpha: config.alpha_init.ln(),
            alpha_opt: ScalarAdam::default(),
            obs_dim,
            act_dim,
            policy,
            critic,
            critic_target,
            policy_opt,
            critic_opt,
            rng,
            updates: 0,
            multiplier: Multiplier::of_config(&config)?,
            hold: Hold::default(),
            batch: Batch::default(),
            inputs: Arc::default(),
            work: Workspace::default(),
            split: None,
            policy_frozen: false,
            config,
        })
    }

    /// Freezes (or thaws) the policy: while frozen, an update steps the twins and Q_c as ever
    /// but neither the policy nor α. The actor's loss is still computed and reported, at the
    /// policy as it stands. So the critics are fit to one fixed policy, the one the λ searches
    /// deploy (docs/RESULTS.md §13 measures what that does to them). Not part of the config or
    /// a checkpoint: the learner sets it from its run config (`freeze_policy_at_env_steps`), so
    /// a resumed run may refit the critics of a finished one.
    pub fn set_policy_frozen(&mut self, frozen: bool) {
        self.policy_frozen = frozen;
    }

    /// Whether the policy is frozen ([`Dvac::set_policy_frozen`]).
    pub fn policy_frozen(&self) -> bool {
        self.policy_frozen
    }

    /// Runs each update on `threads` threads, the calling one and long-lived helpers (1: on the
    /// calling thread, the default): the policy's samples and the actor's gradients on as many
    /// parts of the batch's rows, the twins' and Q_c's critic passes side by side on two. Not
    /// part of the config or a checkpoint: a resumed run may pick another count. The same seed
    /// and thread count give bit-identical runs; counts differ by the order floating-point sums
    /// are taken in.
    ///
    /// # Errors
    /// [`AgentError::Threads`] when the workers cannot be started, or for 0 threads.
    pub fn set_threads(&mut self, threads: usize) -> Result<(), AgentError> {
        self.split = match threads {
            0 => return Err(AgentError::Threads("the thread count must be at least 1".into())),
            1 => None,
            n if self.split.as_ref().is_some_and(|s| s.threads() == n) => self.split.take(),
            n => Some(Box::new(split::Split::new(n)?)),
        };
        Ok(())
    }

    /// Threads an update runs on.
    pub fn threads(&self) -> usize {
        self.split.as_ref().map_or(1, |s| s.threads())
    }

    /// The hyperparameters.
    pub fn config(&self) -> &DvacConfig {
        &self.config
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Updates applied so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The baselines' λ in use; `None` for DVAC, whose λ is an input. During the λ
    /// curriculum's hold ([`Dvac::hold_ended_at`]) `sac-lag` trains and acts at λ = 0 (and
    /// `sac-pid` at its held `lambda_init`), so a baseline can be given DVAC's λ = 0 start.
    pub fn lambda(&self) -> Option<f64> {
        let held = self.held();
        self.multiplier.as_ref().map(|m| m.acting_lambda(held))
    }

    /// The update the λ curriculum's hold ended at (`lambda_curriculum_start`, or later for a
    /// gated hold); `None` while it lasts. Without a curriculum, update 0.
    pub fn hold_ended_at(&self) -> Option<u64> {
        self.hold.ended_at(&self.config, self.updates)
    }

    /// The hold's state, as checkpoints keep it.
    pub fn hold(&self) -> &Hold {
        &self.hold
    }

    fn held(&self) -> bool {
        self.hold.holds(&self.config, self.updates)
    }

    /// The baselines' multiplier, with the controller's state for `sac-pid`.
    pub fn multiplier(&self) -> Option<&Multiplier> {
        self.multiplier.as_ref()
    }

    /// Folds one measured training episode into what reads it, and returns the baselines' new
    /// λ (`None` for DVAC): its reward sum into a gated λ hold's window ([`Hold`]), its cost
    /// sum into SAC-PID's controller; the other algorithms return their λ unchanged. During
    /// the hold the controller is held too: λ stays at `lambda_init` and the cost is not folded
    /// in, so SAC-PID gets the same λ = 0 start as a DVAC curriculum when both are configured
    /// alike.
    ///
    /// # Errors
    /// [`PidError::NonFinite`] for a NaN or infinite cost; λ is unchanged then.
    pub fn observe_episode(&mut self, reward_sum: f64, cost_sum: f64) -> Result<Option<f64>, PidError> {
        let held = self.held();
        // Booked only while a gated hold lasts.
        self.hold.observe(&self.config, reward_sum);
        if let Some(Multiplier::Pid(pid)) = &mut self.multiplier {
            if held {
                if !cost_sum.is_finite() {
                    return Err(PidError::NonFinite(cost_sum));
                }
            } else {
                pid.update(cost_sum)?;
            }
        }
        Ok(self.lambda())
    }

    /// The current temperature α.
    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp()
    }

    fn bounds(&self) -> LogStdBounds {
        LogStdBounds { min: self.config.log_std_min, max: self.config.log_std_max }
    }

    fn target_entropy(&self) -> f64 {
        self.config.target_entropy.unwrap_or(-(self.act_dim as f64))
    }

    fn fill_normal(rng: &mut ChaCha8Rng, out: &mut Vec<f32>, n: usize) {
        out.clear();
        out.extend((0..n).map(|_| rng.sample::<f32, _>(StandardNormal)));
    }

    /// The shape of the policy network, as a process that loads its published weights needs it.
    pub fn policy_shape(&self) -> PolicyShape {
        PolicyShape {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            hidden: self.config.hidden.clone(),
            bounds: self.bounds(),
        }
    }

    /// A copy of the current policy network, for acting (it does not follow later updates).
    ///
    /// # Errors
    /// Tensor errors (allocation).
    pub fn policy_snapshot(&self) -> Result<Policy, AgentError> {
        Ok(Policy::from_layers(self.policy.snapshot()?, self.policy_shape()))
    }

    /// A copy of the current policy, twins and cost critic (both members of a pair), for the λ
    /// search.
    ///
    /// # Errors
    /// Tensor errors (allocation).
    pub fn cost_model(&self) -> Result<CostModel, AgentError> {
        let critic = self.critic.snapshot()?;
        let twins = critic.members(0, COST_CRITIC)?;
        Ok(CostModel::new(self.policy_snapshot()?, twins, critic.members(COST_CRITIC, self.config.cost_critics)?))
    }

    /// Actions for `obs` (`[N, obs_dim]`) at λ features `w` (`[N]`), `[N, act_dim]` in [-1, 1];
    /// sampling noise comes from `rng`. The same path as [`Policy::act`].
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for mismatched inputs.
    pub fn act<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        w: &[f32],
        mode: ActMode,
        rng: &mut R,
    ) -> Result<Vec<f32>, AgentError> {
        // Dims and bounds only: no copy of the hidden widths on every acting step.
        act_with(&self.policy.detached(), (self.obs_dim, self.act_dim, self.bounds()), obs, w, mode, rng)
    }

    /// The rows for one batch: `w` (`[B]`) is the λ feature of each transition and `eps`,
    /// `eps_next` (`[B, A]`) the policy noise at `s` and `s′`.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for mismatched inputs.
    ///
    /// A test hook, built only for tests (feature `test-hooks`).
    #[cfg(any(test, feature = "test-hooks"))]
    pub fn inputs(&self, batch: &Batch, w: &[f32], eps: Vec<f32>, eps_next: Vec<f32>) -> Result<Inputs, AgentError> {
        let mut inputs = Inputs { w: w.to_vec(), eps, eps_next, ..Inputs::default() };
        inputs.fill(batch, self.obs_dim, self.act_dim)?;
        Ok(inputs)
    }

    /// Samples a batch from `replay`, draws a fresh λ per transition from the prior (eq. 28–29)
    /// and applies one update.
    ///
    /// # Errors
    /// [`AgentError::ReplayTooSmall`] before a batch is stored, or tensor errors.
    pub fn update(&mut self, replay: &Replay) -> Result<UpdateStats, AgentError> {
        let mut batch = std::mem::take(&mut self.batch);
        let result = self.sample(replay, &mut batch).and_then(|()| self.update_on(&batch));
        self.batch = batch;
        result
    }

    /// Samples `batch_size` transitions uniformly from `replay` into `batch` with the agent's
    /// own random stream. With [`Dvac::update_on`] it is [`Dvac::update`] split in two, so that a
    /// learner can hold a lock on a shared replay only while sampling.
    ///
    /// # Errors
    /// [`AgentError::ReplayTooSmall`] before a batch is stored.
    pub fn sample(&mut self, replay: &Replay, batch: &mut Batch) -> Result<(), AgentError> {
        let b = self.config.batch_size;
        if replay.len() < b {
            return Err(AgentError::ReplayTooSmall { held: replay.len(), batch: b });
        }
        let recent = (self.config.replay_recent_fraction * b as f64).round() as usize;
        if recent == 0 {
            replay.sample_into(&mut self.rng, b, batch);
        } else {
            replay.sample_recent_into(&mut self.rng, b, recent, self.config.replay_recent_window, batch);
        }
        Ok(())
    }

    /// The prior the actors' episodes draw λ from at this update count (and the updates too,
    /// unless `update_lambda_prior` is set): the configured one, opened by the λ curriculum.
    /// While its hold lasts ([`Dvac::hold_ended_at`]: `lambda_curriculum_start` updates, or
    /// longer when gated) it is the prior's low end alone (λ = 0 for `uniform-w`,
    /// λ_min for `log-uniform`); over the next `lambda_curriculum_updates` it widens linearly
    /// ([`LambdaPrior::widened`]) to the whole prior. Without a curriculum (both 0) it is the
    /// prior itself.
    pub fn prior(&self) -> LambdaPrior {
        self.opened(&self.config.lambda_prior)
    }

    /// The prior this update count's updates draw each sampled transition's λ from: the
    /// configured `update_lambda_prior` (else `lambda_prior`), opened by the λ curriculum as
    /// [`Dvac::prior`] is.
    pub fn update_prior(&self) -> LambdaPrior {
        self.opened(self.config.update_lambda_prior.as_ref().unwrap_or(&self.config.lambda_prior))
    }

    /// `prior` as far as the λ curriculum has opened it at this update count.
    fn opened(&self, prior: &LambdaPrior) -> LambdaPrior {
        let span = self.config.lambda_curriculum_updates;
        if !self.has_curriculum() {
            return prior.clone();
        }
        let Some(start) = self.hold_ended_at() else { return prior.widened(0.0) };
        let past = self.updates.saturating_sub(start) as f64;
        prior.widened(if span == 0 { 1.0 } else { past / span as f64 })
    }

    /// What actors act with where it can differ from the configured prior: the baselines' one
    /// λ (as a `fixed` prior), or, under a λ curriculum, [`Dvac::prior`] as far as it has
    /// opened (the whole prior once it has). `None`: the configured prior, always. It travels
    /// with every weight publication.
    pub fn acting_prior(&self) -> Option<LambdaPrior> {
        match self.lambda() {
            Some(lambda) => Some(LambdaPrior::Fixed { lambda }),
            None if self.has_curriculum() => Some(self.prior()),
            None => None,
        }
    }

    fn has_curriculum(&self) -> bool {
        let c = &self.config;
        c.lambda_curriculum_start > 0 || c.lambda_curriculum_updates > 0 || c.lambda_curriculum_gate_return.is_some()
    }

    /// One update on `batch` (from [`Dvac::sample`]): draws a fresh λ per transition from
    /// [`Dvac::update_prior`] (eq. 28–29) and the policy noise, then applies Algorithm 1
    /// lines 10–16.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for a batch of the wrong shape, or tensor errors.
    pub fn update_on(&mut self, batch: &Batch) -> Result<UpdateStats, AgentError> {
        let mut shared = std::mem::take(&mut self.inputs);
        // The helpers of a split update have let go of the last batch's rows: no copy here.
        let inputs = Arc::make_mut(&mut shared);
        let (b, a) = (batch.len(), self.act_dim);
        // A gated hold ends between updates, on the episodes observed so far.
        self.hold.advance(&self.config, self.updates);
        inputs.w.resize(b, 0.0);
        match self.lambda() {
            // The baselines train at their one λ.
            Some(lambda) => inputs.w.fill(w_of_lambda(lambda) as f32),
            None => {
                self.update_prior().fill_w(&mut self.rng, &mut inputs.w);
                let c = &self.config;
                Self::pair_acted(&mut self.rng, c.update_lambda_acted, c.update_lambda_split, batch, &mut inputs.w);
            }
        }
        Self::fill_normal(&mut self.rng, &mut inputs.eps, b * a);
        Self::fill_normal(&mut self.rng, &mut inputs.eps_next, b * a);
        let result = inputs.fill(batch, self.obs_dim, a).and_then(|()| self.update_with(&shared));
        self.inputs = shared;
        result
    }

    /// Replaces each row's drawn `w` with the one of the λ it was acted with, with probability
    /// `share` (`update_lambda_acted`), and, past a `split` λ (`update_lambda_split`), wherever
    /// a row acted above it drew below it; rows of unknown λ keep their draw. At share 0 it draws
    /// nothing, so the random stream is that of an agent without the keys.
    fn pair_acted<R: Rng + ?Sized>(rng: &mut R, share: f64, split: Option<f64>, batch: &Batch, w: &mut [f32]) {
        if share <= 0.0 && split.is_none() {
            return;
        }
        // w = λ/(1+λ) is increasing in λ, so the split compares in w.
        let split_w = split.map(|lambda| w_of_lambda(lambda) as f32);
        for (slot, &lambda) in w.iter_mut().zip(&batch.lambda) {
            // The draw comes first, so a row's pairing does not depend on its λ being known.
            let paired = share > 0.0 && rng.random::<f64>() < share;
            if lambda < 0.0 {
                continue;
            }
            let own = w_of_lambda(f64::from(lambda)) as f32;
            let split_off = split_w.is_some_and(|at| own > at && *slot < at);
            if paired || split_off {
                *slot = own;
            }
        }
    }

    /// Bellman targets (eq. 11–12, 30–31), computed without gradients from the current policy
    /// and the target critics.
    ///
    /// # Errors
    /// Tensor errors.
    ///
    /// A test hook, built only for tests (feature `test-hooks`).
    #[cfg(any(test, feature = "test-hooks"))]
    pub fn targets(&self, x: &Inputs) -> Result<Targets, AgentError> {
        let (nets, rows) = (self.nets(), x.rows(0..x.batch, self.obs_dim, self.act_dim));
        let mut work = Workspace::default();
        nets.draw(&rows, &mut work.samples)?;
        let q = work.samples.q_hat.clone();
        nets.cost_targets(&rows, work.samples.drawn(), &mut work.critic)?;
        let qc = std::mem::take(&mut work.critic.y);
        let members = critic_members(self.config.cost_critics);
        let mut stacked = [q.as_slice(), &q].concat();
        if qc.len() == x.batch {
            for _ in COST_CRITIC..members {
                stacked.extend_from_slice(&qc);
            }
        } else {
            // A pair on its own targets: one per member already.
            stacked.extend_from_slice(&qc);
        }
        Ok(Targets {
            // Plain data, so the targets are constants for any loss built on them.
            all: Tensor::from_vec(stacked, (members, x.batch, 1), &Device::Cpu)?,
            q,
            qc,
            next_action: std::mem::take(&mut work.samples.head_next.action),
            next_log_prob: std::mem::take(&mut work.samples.head_next.log_prob),
        })
    }

    /// Algorithm 1, lines 10–16, on one batch: critics, cost critic, actor, temperature, Polyak.
    ///
    /// # Errors
    /// Tensor errors.
    fn update_with(&mut self, x: &Arc<Inputs>) -> Result<UpdateStats, AgentError> {
        let mut work = std::mem::take(&mut self.work);
        let result = self.update_in(x, &mut work);
        self.work = work;
        result
    }

    /// [`Dvac::update_with`] with the buffers of `work`. Every pass is a hand-derived
    /// forward or backward on gemm (see `step.rs`), with no autograd graph.
    fn update_in(&mut self, x: &Arc<Inputs>, work: &mut Workspace) -> Result<UpdateStats, AgentError> {
        let alpha = self.alpha();
        let (stats, mean_log_prob) = match self.split.take() {
            Some(mut split) => {
                let result = self.update_split(x, alpha, &mut split);
                self.split = Some(split);
                result?
            }
            None => {
                let (nets, rows) = (self.nets(), x.rows(0..x.batch, self.obs_dim, self.act_dim));
                let critic_stats = nets.critic_pass(&rows, work)?;
                self.critic_step(&work.critic.grads)?;
                // Line 13: actor loss E[α log π − min_i Q_i(s, a, λ)] (eq. 33) through the
                // updated critic (stepped in place: `nets` holds its storage), which enters
                // only through ∂Q/∂a with its weights held constant.
                let actor_loss = nets.actor_gradients(&rows, alpha, &work.samples, &mut work.actor)?;
                if !self.policy_frozen {
                    self.policy_step(&work.actor.grads)?;
                }
                (UpdateStats { actor_loss: actor_loss as f32, ..critic_stats }, mean(&work.samples.head.log_prob))
            }
        };

        // Temperature: descend −log α·(log π + H̄), i.e. raise α while entropy is below target.
        if self.config.alpha_mode == AlphaMode::Auto && !self.policy_frozen {
            let grad = -(mean_log_prob + self.target_entropy());
            self.alpha_opt.step(&mut self.log_alpha, grad, self.config.alpha_lr);
        }
        self.updates += 1;
        Ok(UpdateStats { alpha: alpha as f32, entropy: -mean_log_prob as f32, ..stats })
    }

    /// The critic's Adam step on `grads`. Lines 14–15, Polyak averaging of the targets, ride on
    /// the same pass over the critic's memory: the actor step after it leaves the critic alone,
    /// so averaging now equals averaging last.
    fn critic_step(&mut self, grads: &EnsembleGrads) -> Result<(), AgentError> {
        let targets = self.critic_target.weights.iter().zip(&self.critic_target.biases).flat_map(|(w, b)| [w, b]);
        let targets: Vec<&Tensor> = targets.collect();
        self.critic_opt.step_slices_polyak(&params(&self.critic), &grads.slices(), &targets, self.config.tau)?;
        Ok(())
    }

    /// The policy's Adam step on `grads`.
    fn policy_step(&mut self, grads: &EnsembleGrads) -> Result<(), AgentError> {
        self.policy_opt.step_slices(&params(&self.policy), &grads.slices())?;
        Ok(())
    }

    /// Applies only the conservative term of eq. 32 (weight from the config) to the cost
    /// critic, for one batch: a diagnostic of its direction.
    ///
    /// # Errors
    /// Tensor errors.
    ///
    /// A test hook, built only for tests (feature `test-hooks`).
    #[cfg(any(test, feature = "test-hooks"))]
    pub fn conservative_step(&mut self, x: &Inputs) -> Result<(), AgentError> {
        let (b, o, a) = (x.batch, self.obs_dim, self.act_dim);
        let (x_pi, eps) = (matrix(x.x_pi.clone(), b, o + 1)?, matrix(x.eps.clone(), b, a)?);
        let pi = sample_policy(&self.policy.detached(), &x_pi, &eps, self.bounds())?;
        let xq_pi = Tensor::cat(&[&matrix(x.obs.clone(), b, o)?, &pi.action, &matrix(x.w.clone(), b, 1)?], 1)?;
        let x_q = matrix(x.x_q.clone(), b, o + a + 1)?;
        let members = self.config.cost_critics;
        let cost_critic = self.critic.tracked().members(COST_CRITIC, members)?;
        // Each member carries its own term: the sum over members of each one's mean.
        let term = (cost_critic.forward(&x_q)?.mean_all()? - cost_critic.forward(&xq_pi)?.mean_all()?)?;
        let grads = (term * (self.config.conservative_weight * members as f64))?.backward()?;
        self.critic_opt.step(&params(&self.critic), &grads)?;
        Ok(())
    }

    /// Every member of the online critic at `x_q` rows `[s, a, w]` (`[N, obs+act+1]`):
    /// `[Q1, Q2, Q_c]` (and the pair's second Q_c), each `[N]`.
    ///
    /// # Errors
    /// Tensor errors or a wrong width.
    ///
    /// A test hook, built only for tests (feature `test-hooks`).
    #[cfg(any(test, feature = "test-hooks"))]
    pub fn critic_values(&self, x_q: &[f32]) -> Result<Vec<Vec<f32>>, AgentError> {
        let width = self.obs_dim + self.act_dim + 1;
        if !x_q.len().is_multiple_of(width) {
            return Err(AgentError::Dimension { what: "x_q", expected: width, got: x_q.len() % width });
        }
        let q = self.critic.detached().forward(&matrix(x_q.to_vec(), x_q.len() / width, width)?)?;
        (0..critic_members(self.config.cost_critics)).map(|i| Ok(member(&q, i)?.flatten_all()?.to_vec1()?)).collect()
    }

    /// The policy's actions for the rows `[s, w]` of `x_pi` with noise `eps`, and the
    /// deterministic actions: `(sampled, mean)`.
    ///
    /// # Errors
    /// Tensor errors.
    ///
    /// A test hook, built only for tests (feature `test-hooks`).
    #[cfg(any(test, feature = "test-hooks"))]
    pub fn policy_actions(&self, x_pi: &[f32], eps: &[f32]) -> Result<(Vec<f32>, Vec<f32>), AgentError> {
        let n = x_pi.len() / (self.obs_dim + 1);
        let x = matrix(x_pi.to_vec(), n, self.obs_dim + 1)?;
        let layers = self.policy.detached();
        let sampled = sample_policy(&layers, &x, &matrix(eps.to_vec(), n, self.act_dim)?, self.bounds())?.action;
        let mean = mean_action(&layers, &x, self.bounds())?;
        Ok((sampled.flatten_all()?.to_vec1()?, mean.flatten_all()?.to_vec1()?))
    }

    /// The parameters of the policy, online critic and target critic, by name (for
    /// checkpoints and tests).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (name, var) in self.policy.named_params() {
            out.push((format!("policy.{name}"), var.as_tensor().clone()));
        }
        for (name, var) in self.critic.named_params() {
            out.push((format!("critic.{name}"), var.as_tensor().clone()));
        }
        for (i, (w, b)) in self.critic_target.weights.iter().zip(&self.critic_target.biases).enumerate() {
            out.push((format!("critic_target.w{i}"), w.clone()));
            out.push((format!("critic_target.b{i}"), b.clone()));
        }
        out
    }
}

/// Mean of `v` in f64 (0 for an empty slice).
fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len().max(1) as f64
}

/// The parameters of an ensemble in the order the optimisers keep.
pub(crate) fn params(net: &Ensemble) -> Vec<&Var> {
    net.named_params().into_iter().map(|(_, v)| v).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Algorithm;

    fn agent_with(config: DvacConfig) -> Dvac {
        Dvac::new(DvacConfig { hidden: vec![4], batch_size: 2, replay_capacity: 4, ..config }, 2, 1).expect("agent")
    }

    #[test]
    fn a_band_is_held_at_its_hold_lambda_then_opens_from_its_lambda_min() {
        let band =
            LambdaPrior::LogUniform { lambda_min: 0.1, lambda_max: 0.5, hold_lambda: Some(0.01), hold_share: 0.2 };
        let config = DvacConfig {
            lambda_prior: band.clone(),
            lambda_curriculum_start: 100,
            lambda_curriculum_updates: 50,
            ..DvacConfig::default()
        };
        let mut agent = agent_with(config);
        let hold = agent.acting_prior().expect("a curriculum publishes its prior");
        assert_eq!(hold.lambda_max(), 0.01, "the hold publishes its λ");
        assert_eq!(agent.update_prior(), hold, "and the updates draw it too");
        agent.updates = 101;
        let LambdaPrior::LogUniform { lambda_min, lambda_max, .. } = agent.update_prior() else { panic!("kind kept") };
        assert!(lambda_min == 0.1 && (0.1..0.11).contains(&lambda_max), "opening from λ_min: {lambda_max}");
        agent.updates = 150;
        assert_eq!((agent.update_prior(), agent.acting_prior()), (band.clone(), Some(band)));
    }

    #[test]
    fn updates_draw_from_their_own_prior_and_actors_from_theirs() {
        let acting = LambdaPrior::log_uniform(0.01, 1.0);
        let training = LambdaPrior::UniformW { lambda_max: 1.0 };
        let config = DvacConfig {
            lambda_prior: acting.clone(),
            update_lambda_prior: Some(training.clone()),
            lambda_curriculum_start: 100,
            lambda_curriculum_updates: 50,
            ..DvacConfig::default()
        };
        let mut agent = agent_with(config);
        // The hold: each prior's low end alone.
        assert_eq!(agent.update_prior(), LambdaPrior::UniformW { lambda_max: 0.0 });
        assert_eq!(agent.acting_prior(), Some(LambdaPrior::log_uniform(0.01, 0.01)));
        agent.updates = 125;
        assert_eq!(agent.update_prior(), training.widened(0.5), "opened as the actors' prior is");
        assert_eq!(agent.acting_prior(), Some(acting.widened(0.5)), "the actors keep theirs");
        agent.updates = 150;
        assert_eq!((agent.update_prior(), agent.acting_prior()), (training, Some(acting)));

        // An update's λ comes from the update prior: half of uniform w on [0, 0.5] lies past
        // λ = 1/3 (w = 0.25), against 24 % of log λ on [0.01, 1].
        let mut replay = crate::Replay::new(2, 1, 64);
        for i in 0..64 {
            let obs = [i as f32 * 0.01, 0.0];
            let t = crate::replay::Transition {
                obs: &obs,
                action: &[0.1],
                reward: 0.5,
                cost: 0.1,
                next_obs: &obs,
                terminated: false,
                truncated: false,
                lambda: 0.0,
            };
            replay.insert(&t).expect("valid");
        }
        let mut high = 0;
        for _ in 0..200 {
            agent.update(&replay).expect("update");
            high += agent.inputs.w.iter().filter(|&&w| w > 0.25).count();
            assert!(agent.inputs.w.iter().all(|&w| (0.0..=0.5).contains(&w)), "{:?}", agent.inputs.w);
        }
        let share = high as f64 / (200.0 * agent.inputs.w.len() as f64);
        assert!((share - 0.5).abs() < 0.08, "the updates' share past λ = 1/3: {share}");
    }

    /// 64 transitions (obs 2, act 1), row `i` acted at `lambda_of(i)`.
    fn replay_acted_at(lambda_of: impl Fn(usize) -> f32) -> crate::Replay {
        let mut replay = crate::Replay::new(2, 1, 64);
        for i in 0..64 {
            let obs = [i as f32 * 0.01, 0.0];
            let lambda = lambda_of(i);
            let t = crate::replay::Transition {
                obs: &obs,
                action: &[0.1],
                reward: 0.5,
                cost: 0.1,
                next_obs: &obs,
                terminated: false,
                truncated: false,
                lambda,
            };
            replay.insert(&t).expect("valid");
        }
        replay
    }

    #[test]
    fn updates_pair_rows_with_their_acting_lambda_at_the_configured_share() {
        // Even rows acted at λ = 0.6 (w = 0.375), odd ones of unknown λ (an old snapshot's).
        let replay = replay_acted_at(|i| if i % 2 == 0 { 0.6 } else { crate::replay::UNKNOWN_LAMBDA });
        let acted = w_of_lambda(0.6) as f32;
        for share in [0.0, 0.5, 1.0] {
            let prior = LambdaPrior::UniformW { lambda_max: 1.0 };
            let config = DvacConfig { lambda_prior: prior, update_lambda_acted: share, ..DvacConfig::default() };
            let mut agent = agent_with(config);
            let (mut known, mut paired, mut unknown_at_acted) = (0, 0, 0);
            for _ in 0..1000 {
                agent.update(&replay).expect("update");
                for (&w, &lambda) in agent.inputs.w.iter().zip(&agent.batch.lambda) {
                    assert!((0.0..=0.5).contains(&w), "{share}: w {w} outside the prior and the acted λ");
                    if lambda >= 0.0 {
                        known += 1;
                        paired += usize::from(w == acted);
                    } else {
                        unknown_at_acted += usize::from(w == acted);
                    }
                }
            }
            let got = paired as f64 / known as f64;
            assert!((got - share).abs() < 0.06, "share {share}: {got} of the known rows at their acting λ");
            assert_eq!(unknown_at_acted, 0, "{share}: a row of unknown λ keeps its draw");
        }
    }

    #[test]
    fn a_split_keeps_the_lambdas_below_it_off_the_episodes_acted_above_it() {
        // A quarter of the rows acted at λ = 0.6, a quarter at 0.05, half of unknown λ.
        let replay = replay_acted_at(|i| match i % 4 {
            0 => 0.6,
            2 => 0.05,
            _ => crate::replay::UNKNOWN_LAMBDA,
        });
        let (high, split) = (w_of_lambda(0.6) as f32, w_of_lambda(0.3) as f32);
        let config = DvacConfig {
            lambda_prior: LambdaPrior::UniformW { lambda_max: 1.0 },
            update_lambda_split: Some(0.3),
            ..DvacConfig::default()
        };
        let mut agent = agent_with(config);
        // Per kind of row: how many, how many trained below the split, how many at λ = 0.6.
        let mut counts = [[0usize; 3]; 3];
        for _ in 0..1000 {
            agent.update(&replay).expect("update");
            for (&w, &lambda) in agent.inputs.w.iter().zip(&agent.batch.lambda) {
                // 0: acted above the split, 1: below it, 2: unknown.
                let kind = usize::from(lambda <= 0.3) + usize::from(lambda < 0.0);
                counts[kind][0] += 1;
                counts[kind][1] += usize::from(w < split);
                counts[kind][2] += usize::from(w == high);
            }
        }
        let share = |kind: usize, column: usize| counts[kind][column] as f64 / counts[kind][0] as f64;
        // The draw falls below the split with probability w(0.3) / w(1) = 0.46.
        let below = f64::from(split) / 0.5;
        assert_eq!(counts[0][1], 0, "a row acted above the split trained below it");
        assert!((share(0, 2) - below).abs() < 0.05, "{}: rows acted above at their own λ", share(0, 2));
        for kind in [1, 2] {
            assert!((share(kind, 1) - below).abs() < 0.05, "kind {kind}: {} below the split", share(kind, 1));
        }
    }

    #[test]
    fn the_curriculum_holds_lambda_at_zero_then_opens_the_prior() {
        let full = LambdaPrior::UniformW { lambda_max: 0.3 };
        let config = DvacConfig {
            lambda_prior: full.clone(),
            lambda_curriculum_start: 100,
            lambda_curriculum_updates: 50,
            ..DvacConfig::default()
        };
        let mut agent = agent_with(config);
        let w_max = |p: &LambdaPrior| w_of_lambda(p.lambda_max());
        for (updates, fraction) in [(0, 0.0), (100, 0.0), (125, 0.5), (150, 1.0), (10_000, 1.0)] {
            agent.updates = updates;
            let prior = agent.prior();
            assert!((w_max(&prior) - fraction * w_of_lambda(0.3)).abs() < 1e-12, "{updates}: {prior:?}");
            // Actors hear of it with every publication, also once it is fully open.
            assert_eq!(agent.acting_prior(), Some(prior));
        }
        assert_eq!(agent.prior(), full, "fully open is the prior itself");
        agent.updates = 10;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut batch_w = vec![1.0f32; 64];
        agent.prior().fill_w(&mut rng, &mut batch_w);
        assert!(batch_w.iter().all(|&w| w == 0.0), "the hold draws λ = 0 only: {batch_w:?}");
        assert_eq!(agent.update_prior(), agent.prior(), "unset, the updates draw from the actors' prior");

        // Without a curriculum DVAC's actors use the configured prior; the baselines their λ.
        let plain = agent_with(DvacConfig { lambda_prior: full.clone(), ..DvacConfig::default() });
        assert_eq!((plain.prior(), plain.acting_prior()), (full, None));
        let mut pid = agent_with(DvacConfig {
            algorithm: Algorithm::SacPid,
            cost_budget: 1.0,
            lambda_curriculum_start: 100,
            ..DvacConfig::default()
        });
        assert_eq!(pid.observe_episode(0.0, 50.0), Ok(Some(0.0)), "SAC-PID's controller waits out the hold");
        assert!(pid.observe_episode(0.0, f64::NAN).is_err(), "a NaN cost is still refused");
        pid.updates = 100;
        let raised = pid.observe_episode(0.0, 50.0).expect("finite").expect("a λ");
        assert!(raised > 0.0, "after the hold the cost over budget raises λ: {raised}");
        let mut lag = agent_with(DvacConfig {
            algorithm: Algorithm::SacLag,
            lambda_prior: LambdaPrior::Fixed { lambda: 0.6 },
            lambda_curriculum_start: 100,
            ..DvacConfig::default()
        });
        assert_eq!(lag.acting_prior(), Some(LambdaPrior::Fixed { lambda: 0.0 }), "SAC-λ holds at λ = 0 too");
        lag.updates = 100;
        assert_eq!(lag.acting_prior(), Some(LambdaPrior::Fixed { lambda: 0.6 }), "then trains at its λ");
        assert_eq!(lag.lambda(), Some(0.6));
    }
}
