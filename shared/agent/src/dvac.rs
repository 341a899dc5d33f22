//! The DVAC learner: universal policy π(a|s,λ), twin Q(s,a,λ) and cost Q_c(s,a,λ), and the
//! update of Algorithm 1 (lines 10–16).

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::config::{AlphaMode, DvacConfig};
use crate::kernels::EnsembleData;
use crate::nets::{COST_CRITIC, CRITIC_MEMBERS, Ensemble, Layers, LogStdBounds, mean_action, sample_policy};
use crate::optim::{Adam, ScalarAdam, polyak};
use crate::replay::{Batch, Replay};

/// Errors of building, updating or acting with the agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A tensor operation failed (shapes, allocation).
    #[error("tensor operation failed: {0}")]
    Tensor(#[from] candle_core::Error),
    /// Input of the wrong size.
    #[error("{what} has {got} values, expected {expected}")]
    Dimension {
        /// What was passed.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Received length.
        got: usize,
    },
    /// The replay holds fewer transitions than one batch.
    #[error("the replay holds {held} transitions, fewer than a batch of {batch}")]
    ReplayTooSmall {
        /// Transitions held.
        held: usize,
        /// Batch size.
        batch: usize,
    },
}

/// How [`Dvac::act`] picks actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// Sample from π(·|s,λ) (training).
    Sample,
    /// The mean action `tanh(μ)` (evaluation).
    Deterministic,
}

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

/// One batch as tensors, with the λ feature and the policy noise drawn for it.
pub struct Inputs {
    batch: usize,
    /// `[B, obs]` rows, `[B]` features and `[s, a, w]` rows as plain data for the manual
    /// critic pass.
    obs_rows: Vec<f32>,
    w_rows: Vec<f32>,
    x_q_rows: Vec<f32>,
    obs: Tensor,
    next_obs: Tensor,
    reward: Tensor,
    cost: Tensor,
    not_done: Tensor,
    w: Tensor,
    /// `[s, w]`.
    x_pi: Tensor,
    /// `[s′, w]`.
    x_pi_next: Tensor,
    /// `[s, a, w]`.
    x_q: Tensor,
    eps: Tensor,
    eps_next: Tensor,
}

/// The critic ensemble's gradients (optimiser order) and the loss figures of one update.
struct CriticStep {
    grads: Vec<Vec<f32>>,
    stats: UpdateStats,
}

/// Bellman targets of one batch.
pub struct Targets {
    /// `[3, B, 1]`: Q̂ for each twin, then Q̂_c.
    pub all: Tensor,
    /// Q̂ of eq. 30, `[B]`.
    pub q: Vec<f32>,
    /// Q̂_c of eq. 31, `[B]`.
    pub qc: Vec<f32>,
    /// The next actions `a′ ~ π(·|s′,λ)` used, `[B, A]`.
    pub next_action: Vec<f32>,
    /// Their log-densities, `[B]`.
    pub next_log_prob: Vec<f32>,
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
    batch: Batch,
}

fn matrix(data: Vec<f32>, rows: usize, cols: usize) -> candle_core::Result<Tensor> {
    Tensor::from_vec(data, (rows, cols), &Device::Cpu)
}

/// Rows `[a_i | b_i | …]` of the given row-major blocks, each `(data, width)`.
fn concat_rows(rows: usize, blocks: &[(&[f32], usize)]) -> Vec<f32> {
    let width: usize = blocks.iter().map(|b| b.1).sum();
    let mut out = Vec::with_capacity(rows * width);
    for r in 0..rows {
        for (data, w) in blocks {
            out.extend_from_slice(&data[r * w..(r + 1) * w]);
        }
    }
    out
}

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
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let sizes = |input: usize, output: usize| {
            let mut s = vec![input];
            s.extend(&config.hidden);
            s.push(output);
            s
        };
        let policy_sizes = sizes(obs_dim + 1, 2 * act_dim);
        let critic_sizes = sizes(obs_dim + act_dim + 1, 1);
        let policy = Ensemble::new(1, &policy_sizes, &mut rng)?;
        let critic = Ensemble::new(CRITIC_MEMBERS, &critic_sizes, &mut rng)?;
        let critic_target = critic.snapshot()?;
        let policy_opt = Adam::new(config.actor_lr, &params(&policy));
        let critic_opt = Adam::new(config.critic_lr, &params(&critic));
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
            batch: Batch::default(),
            config,
        })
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

    fn normal(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
    }

    /// Actions for `obs` (`[N, obs_dim]`) at λ features `w` (`[N]`), `[N, act_dim]` in [-1, 1];
    /// sampling noise comes from `rng`.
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
        let n = w.len();
        if obs.len() != n * self.obs_dim {
            return Err(AgentError::Dimension { what: "obs", expected: n * self.obs_dim, got: obs.len() });
        }
        let x = matrix(concat_rows(n, &[(obs, self.obs_dim), (w, 1)]), n, self.obs_dim + 1)?;
        let layers = self.policy.detached();
        let action = match mode {
            ActMode::Deterministic => mean_action(&layers, &x, self.bounds())?,
            ActMode::Sample => {
                let eps: Vec<f32> = (0..n * self.act_dim).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
                sample_policy(&layers, &x, &matrix(eps, n, self.act_dim)?, self.bounds())?.action
            }
        };
        Ok(action.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Tensors for one batch: `w` (`[B]`) is the λ feature of each transition and `eps`,
    /// `eps_next` (`[B, A]`) the policy noise at `s` and `s′`.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for mismatched inputs.
    pub fn inputs(&self, batch: &Batch, w: &[f32], eps: Vec<f32>, eps_next: Vec<f32>) -> Result<Inputs, AgentError> {
        let (b, o, a) = (batch.len(), self.obs_dim, self.act_dim);
        let checks = [
            ("batch.obs", batch.obs.len(), b * o),
            ("batch.action", batch.action.len(), b * a),
            ("batch.next_obs", batch.next_obs.len(), b * o),
            ("w", w.len(), b),
            ("eps", eps.len(), b * a),
            ("eps_next", eps_next.len(), b * a),
        ];
        for (what, got, expected) in checks {
            if got != expected {
                return Err(AgentError::Dimension { what, expected, got });
            }
        }
        let column = |v: &[f32]| matrix(v.to_vec(), b, 1);
        let x_q_rows = concat_rows(b, &[(&batch.obs, o), (&batch.action, a), (w, 1)]);
        Ok(Inputs {
            batch: b,
            obs_rows: batch.obs.clone(),
            w_rows: w.to_vec(),
            x_q: matrix(x_q_rows.clone(), b, o + a + 1)?,
            x_q_rows,
            obs: matrix(batch.obs.clone(), b, o)?,
            next_obs: matrix(batch.next_obs.clone(), b, o)?,
            reward: column(&batch.reward)?,
            cost: column(&batch.cost)?,
            not_done: column(&batch.terminated.iter().map(|d| 1.0 - d).collect::<Vec<_>>())?,
            w: column(w)?,
            x_pi: matrix(concat_rows(b, &[(&batch.obs, o), (w, 1)]), b, o + 1)?,
            x_pi_next: matrix(concat_rows(b, &[(&batch.next_obs, o), (w, 1)]), b, o + 1)?,
            eps: matrix(eps, b, a)?,
            eps_next: matrix(eps_next, b, a)?,
        })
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
        replay.sample_into(&mut self.rng, b, batch);
        Ok(())
    }

    /// One update on `batch` (from [`Dvac::sample`]): draws a fresh λ per transition from the
    /// prior (eq. 28–29) and the policy noise, then applies Algorithm 1 lines 10–16.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for a batch of the wrong shape, or tensor errors.
    pub fn update_on(&mut self, batch: &Batch) -> Result<UpdateStats, AgentError> {
        let b = batch.len();
        let mut w = vec![0.0f32; b];
        self.config.lambda_prior.fill_w(&mut self.rng, &mut w);
        let eps = Self::normal(&mut self.rng, b * self.act_dim);
        let eps_next = Self::normal(&mut self.rng, b * self.act_dim);
        let inputs = self.inputs(batch, &w, eps, eps_next)?;
        self.update_with(&inputs)
    }

    /// Bellman targets (eq. 11–12, 30–31), computed without gradients from the current policy
    /// and the target critics.
    ///
    /// # Errors
    /// Tensor errors.
    pub fn targets(&self, x: &Inputs) -> Result<Targets, AgentError> {
        let gamma = self.config.gamma;
        let next = sample_policy(&self.policy.detached(), &x.x_pi_next, &x.eps_next, self.bounds())?;
        let xq_next = Tensor::cat(&[&x.next_obs, &next.action, &x.w], 1)?;
        let q_next = self.critic_target.forward(&xq_next)?;
        let soft_v = (member(&q_next, 0)?.minimum(&member(&q_next, 1)?)? - (&next.log_prob * self.alpha())?)?;
        // Lagrangian reward R̂_λ = (1 − w)·r − w·c (eq. 5 with w = λ/(1+λ)).
        let r_hat = ((x.w.affine(-1.0, 1.0)? * &x.reward)? - (&x.w * &x.cost)?)?;
        // `not_done` masks only true termination: truncated transitions bootstrap.
        let discount = (&x.not_done * gamma)?;
        let q_hat = (r_hat + (&discount * soft_v)?)?;
        // The cost target has no entropy term: Q_c estimates the plain discounted cost.
        let qc_hat = (&x.cost + (&discount * member(&q_next, COST_CRITIC)?)?)?;
        // Semi-gradient: the targets are constants for the critic loss.
        let all = Tensor::stack(&[&q_hat, &q_hat, &qc_hat], 0)?.detach();
        Ok(Targets {
            q: q_hat.flatten_all()?.to_vec1()?,
            qc: qc_hat.flatten_all()?.to_vec1()?,
            next_action: next.action.flatten_all()?.to_vec1()?,
            next_log_prob: next.log_prob.flatten_all()?.to_vec1()?,
            all,
        })
    }

    /// Algorithm 1, lines 10–16, on one batch: critics, cost critic, actor, temperature, Polyak.
    ///
    /// # Errors
    /// Tensor errors.
    pub fn update_with(&mut self, x: &Inputs) -> Result<UpdateStats, AgentError> {
        let b = x.batch as f64;
        let alpha = self.alpha();
        let targets = self.targets(x)?;

        // One policy sample at s serves the conservative term (as a constant) and the actor loss.
        let pi = sample_policy(&self.policy.tracked(), &x.x_pi, &x.eps, self.bounds())?;
        let a_pi: Vec<f32> = pi.action.flatten_all()?.to_vec1()?;
        let xq_pi_rows = concat_rows(x.batch, &[(&x.obs_rows, self.obs_dim), (&a_pi, self.act_dim), (&x.w_rows, 1)]);

        // Lines 11–12: twin-Q and cost-Q Bellman residuals (eq. 28–29) plus the conservative
        // term of eq. 32, differentiated by hand through the critic ensemble.
        let critic_step = self.critic_gradients(x, &targets, &xq_pi_rows)?;
        let grads: Vec<&[f32]> = critic_step.grads.iter().map(Vec::as_slice).collect();
        self.critic_opt.step_slices(&params(&self.critic), &grads)?;
        let xq_pi = matrix(xq_pi_rows, x.batch, self.obs_dim + self.act_dim + 1)?;

        // Line 13: actor loss E[α log π − min_i Q_i(s, a, λ)] (eq. 33). The critics enter only
        // through ∂Q/∂a, from a manual backward with their weights detached, so no critic
        // weight gradient is formed; the surrogate below has the actor loss's gradient.
        let twin = self.critic.detached().members(0, 2)?;
        let (q_pi, cache) = twin.forward_cached(&xq_pi, true)?;
        let (q1, q2) = (member(&q_pi, 0)?, member(&q_pi, 1)?);
        let first_is_min = q1.le(&q2)?.to_dtype(DType::F32)?;
        let pick = Tensor::stack(&[&first_is_min, &first_is_min.affine(-1.0, 1.0)?], 0)?;
        let dq = twin.input_gradient(&cache, &(pick * (1.0 / b))?)?;
        let dq_da = dq.narrow(1, self.obs_dim, self.act_dim)?;
        let surrogate = ((pi.log_prob.mean_all()? * alpha)? - (&pi.action * &dq_da)?.sum_all()?)?;
        let grads = surrogate.backward()?;
        self.policy_opt.step(&params(&self.policy), &grads)?;

        // Temperature: descend −log α·(log π + H̄), i.e. raise α while entropy is below target.
        let mean_log_prob = f64::from(pi.log_prob.mean_all()?.to_scalar::<f32>()?);
        if self.config.alpha_mode == AlphaMode::Auto {
            let grad = -(mean_log_prob + self.target_entropy());
            self.alpha_opt.step(&mut self.log_alpha, grad, self.config.alpha_lr);
        }

        // Lines 14–15: Polyak averaging of the twin and cost target critics.
        let online = self.critic.detached();
        for (t, o) in self.critic_target.weights.iter().zip(&online.weights) {
            polyak(t, o, self.config.tau)?;
        }
        for (t, o) in self.critic_target.biases.iter().zip(&online.biases) {
            polyak(t, o, self.config.tau)?;
        }
        self.updates += 1;

        let q_min_mean = f64::from(q1.minimum(&q2)?.mean_all()?.to_scalar::<f32>()?);
        Ok(UpdateStats {
            actor_loss: (alpha * mean_log_prob - q_min_mean) as f32,
            alpha: alpha as f32,
            entropy: -mean_log_prob as f32,
            ..critic_step.stats
        })
    }

    /// Gradients of the critic loss (eq. 28 for both twins, eq. 32 with eq. 29 for Q_c) with
    /// respect to the critic ensemble's parameters, in the optimiser's order, by a manual
    /// backward: `∂L/∂q = (q − y)/B` per member, `+β/B` on Q_c at replay actions and `−β/B`
    /// on Q_c at the policy's actions (rows `xq_pi_rows`).
    fn critic_gradients(&self, x: &Inputs, targets: &Targets, xq_pi_rows: &[f32]) -> Result<CriticStep, AgentError> {
        let rows = x.batch;
        let inv_b = 1.0 / rows as f32;
        let beta = self.config.conservative_weight as f32;
        let layers = self.critic.tracked();
        let data = EnsembleData::new(&layers.weights, &layers.biases)?;
        let replay = data.forward(0, CRITIC_MEMBERS, &x.x_q_rows, rows)?;
        let policy = data.forward(COST_CRITIC, 1, xq_pi_rows, rows)?;
        let (q, qc_pi) = (replay.last().map_or(&[][..], Vec::as_slice), policy.last().map_or(&[][..], Vec::as_slice));

        let mut grad_q = Vec::with_capacity(CRITIC_MEMBERS * rows);
        let mut sq = [0.0f64; CRITIC_MEMBERS];
        for (e, sq) in sq.iter_mut().enumerate() {
            let y = if e == COST_CRITIC { &targets.qc } else { &targets.q };
            for (qv, yv) in q[e * rows..(e + 1) * rows].iter().zip(y) {
                let d = qv - yv;
                *sq += f64::from(d * d);
                grad_q.push(d * inv_b + if e == COST_CRITIC { beta * inv_b } else { 0.0 });
            }
        }
        let full = data.backward(0, CRITIC_MEMBERS, &x.x_q_rows, rows, &replay, grad_q)?;
        let cost = data.backward(COST_CRITIC, 1, xq_pi_rows, rows, &policy, vec![-beta * inv_b; rows])?;
        drop(data);

        // Q_c is the last member: its policy-action gradients add onto the tail of each buffer.
        let mut grads = Vec::with_capacity(2 * full.dw.len());
        for ((mut dw, mut db), (cw, cb)) in full.dw.into_iter().zip(full.db).zip(cost.dw.into_iter().zip(cost.db)) {
            let (tw, tb) = (dw.len() - cw.len(), db.len() - cb.len());
            dw[tw..].iter_mut().zip(&cw).for_each(|(a, b)| *a += b);
            db[tb..].iter_mut().zip(&cb).for_each(|(a, b)| *a += b);
            grads.push(dw);
            grads.push(db);
        }
        let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len().max(1) as f64;
        let qc_replay = mean(&q[COST_CRITIC * rows..]);
        let half_over_b = 0.5 / rows as f64;
        Ok(CriticStep {
            grads,
            stats: UpdateStats {
                critic_loss: (half_over_b * (sq[0] + sq[1])) as f32,
                cost_critic_loss: (half_over_b * sq[COST_CRITIC]) as f32,
                conservative: (qc_replay - mean(qc_pi)) as f32,
                q_mean: mean(&q[..2 * rows]) as f32,
                qc_mean: qc_replay as f32,
                ..UpdateStats::default()
            },
        })
    }

    /// Applies only the conservative term of eq. 32 (weight from the config) to the cost
    /// critic, for one batch: a diagnostic of its direction.
    ///
    /// # Errors
    /// Tensor errors.
    pub fn conservative_step(&mut self, x: &Inputs) -> Result<(), AgentError> {
        let pi = sample_policy(&self.policy.detached(), &x.x_pi, &x.eps, self.bounds())?;
        let xq_pi = Tensor::cat(&[&x.obs, &pi.action, &x.w], 1)?;
        let cost_critic = self.critic.tracked().members(COST_CRITIC, 1)?;
        let term = (cost_critic.forward(&x.x_q)?.mean_all()? - cost_critic.forward(&xq_pi)?.mean_all()?)?;
        let grads = (term * self.config.conservative_weight)?.backward()?;
        self.critic_opt.step(&params(&self.critic), &grads)?;
        Ok(())
    }

    /// Every member of the online critic at `x_q` rows `[s, a, w]` (`[N, obs+act+1]`):
    /// `[Q1, Q2, Q_c]`, each `[N]`.
    ///
    /// # Errors
    /// Tensor errors or a wrong width.
    pub fn critic_values(&self, x_q: &[f32]) -> Result<[Vec<f32>; 3], AgentError> {
        let width = self.obs_dim + self.act_dim + 1;
        if !x_q.len().is_multiple_of(width) {
            return Err(AgentError::Dimension { what: "x_q", expected: width, got: x_q.len() % width });
        }
        let q = self.critic.detached().forward(&matrix(x_q.to_vec(), x_q.len() / width, width)?)?;
        Ok([
            member(&q, 0)?.flatten_all()?.to_vec1()?,
            member(&q, 1)?.flatten_all()?.to_vec1()?,
            member(&q, 2)?.flatten_all()?.to_vec1()?,
        ])
    }

    /// The policy's actions for the rows `[s, w]` of `x_pi` with noise `eps`, and the
    /// deterministic actions: `(sampled, mean)`.
    ///
    /// # Errors
    /// Tensor errors.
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

/// The parameters of an ensemble in the order the optimisers keep.
pub(crate) fn params(net: &Ensemble) -> Vec<&Var> {
    net.named_params().into_iter().map(|(_, v)| v).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_critic_gradients_match_candle_autograd() {
        let config = DvacConfig {
            hidden: vec![8, 6],
            batch_size: 3,
            replay_capacity: 4,
            conservative_weight: 0.7,
            ..DvacConfig::default()
        };
        let agent = Dvac::new(config, 2, 1).expect("agent");
        let batch = Batch {
            obs: vec![0.1, 0.2, 0.3, -0.4, -0.5, 0.6],
            action: vec![0.5, -0.5, 0.9],
            reward: vec![1.0, 0.0, -0.3],
            cost: vec![0.0, 1.0, 0.4],
            next_obs: vec![0.2, 0.1, 0.4, 0.3, -0.2, 0.5],
            terminated: vec![0.0, 1.0, 0.0],
        };
        let w = [0.3f32, 0.6, 0.9];
        let inputs = agent.inputs(&batch, &w, vec![0.1, 0.2, -0.3], vec![0.3, 0.4, 0.5]).expect("inputs");
        let targets = agent.targets(&inputs).expect("targets");
        let pi = sample_policy(&agent.policy.detached(), &inputs.x_pi, &inputs.eps, agent.bounds()).expect("pi");
        let a_pi: Vec<f32> = pi.action.flatten_all().expect("f").to_vec1().expect("v");
        let xq_pi_rows = concat_rows(3, &[(&batch.obs, 2), (&a_pi, 1), (&w, 1)]);
        let manual = agent.critic_gradients(&inputs, &targets, &xq_pi_rows).expect("manual");

        let critic = agent.critic.tracked();
        let q = critic.forward(&inputs.x_q).expect("q");
        let bellman =
            ((&q - &targets.all).expect("d").sqr().expect("s").sum_all().expect("s") * (0.5 / 3.0)).expect("b");
        let xq_pi = matrix(xq_pi_rows, 3, 4).expect("x");
        let qc_policy = critic.members(COST_CRITIC, 1).expect("m").forward(&xq_pi).expect("f").mean_all().expect("m");
        let qc_replay = member(&q, COST_CRITIC).expect("m").mean_all().expect("m");
        let loss = (bellman + ((qc_replay - qc_policy).expect("c") * 0.7).expect("w")).expect("l");
        let grads = loss.backward().expect("backward");
        for (var, manual) in params(&agent.critic).into_iter().zip(&manual.grads) {
            let auto: Vec<f32> =
                grads.get(var.as_tensor()).expect("grad").flatten_all().expect("f").to_vec1().expect("v");
            assert_eq!(auto.len(), manual.len());
            for (a, m) in auto.iter().zip(manual) {
                assert!((a - m).abs() < 1e-5, "autograd {a} vs manual {m}");
            }
        }
        let bellman_value = f64::from(manual.stats.critic_loss + manual.stats.cost_critic_loss);
        let total = f64::from(
            ((&q - &targets.all).expect("d").sqr().expect("s").sum_all().expect("s") * (0.5 / 3.0))
                .expect("b")
                .to_scalar::<f32>()
                .expect("v"),
        );
        assert!((bellman_value - total).abs() < 1e-5, "{bellman_value} vs {total}");
    }

    #[test]
    fn bellman_targets_send_no_gradient_to_any_parameter() {
        let config = DvacConfig { hidden: vec![4], batch_size: 2, replay_capacity: 4, ..DvacConfig::default() };
        let agent = Dvac::new(config, 2, 1).expect("agent");
        let batch = Batch {
            obs: vec![0.1, 0.2, 0.3, 0.4],
            action: vec![0.5, -0.5],
            reward: vec![1.0, 0.0],
            cost: vec![0.0, 1.0],
            next_obs: vec![0.2, 0.1, 0.4, 0.3],
            terminated: vec![0.0, 0.0],
        };
        let inputs = agent.inputs(&batch, &[0.3, 0.6], vec![0.1, 0.2], vec![0.3, 0.4]).expect("inputs");
        // Move the target away from the online critic so a leak would show in the gradients.
        for t in &agent.critic_target.weights {
            crate::optim::polyak(t, &(t.ones_like().expect("ones")), 0.5).expect("polyak");
        }
        let targets = agent.targets(&inputs).expect("targets");
        let grads = targets.all.sum_all().expect("sum").backward().expect("backward");
        for var in params(&agent.critic).into_iter().chain(params(&agent.policy)) {
            assert!(grads.get(var.as_tensor()).is_none(), "a target leaked gradient into a parameter");
        }
    }
}
