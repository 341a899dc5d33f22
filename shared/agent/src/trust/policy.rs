//! One constrained trust-region step of the policy network, as CPO and OffTRC both take it:
//! the gradients of a reward and a cost surrogate `mean(π_θ/π_old · w)` for per-row weights
//! `w` the algorithm chooses, conjugate gradient on the Fisher-vector product, the closed-form
//! step of [`super::cpo_step`], and a backtracking line search on the exact KL and the
//! surrogates. Also the value networks both fit.

use candle_core::{D, DType, Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use rand::SeedableRng;

use super::{CpoCase, StepQuantities};
use crate::error::AgentError;
use crate::nets::{Ensemble, LogStdBounds, policy_head};
use crate::optim::Adam;
use crate::policy::{Policy, PolicyShape};

/// Stored actions at ±1 have no finite pre-image under tanh.
const ACTION_LIMIT: f32 = 1.0 - 1e-6;

/// The trust region and its solver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct StepSettings {
    /// Bound δ on the mean KL(π_old ‖ π_new).
    pub max_kl: f64,
    /// Conjugate-gradient iterations per solve.
    pub cg_iterations: usize,
    /// Damping of the Fisher-vector product.
    pub cg_damping: f64,
    /// Line-search tries before the step is refused.
    pub backtrack_steps: usize,
    /// Shrink factor per try.
    pub backtrack_coef: f64,
}

/// What one step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// Which case of the step's problem was solved.
    pub case: CpoCase,
    /// The accepted fraction of the full step; 0 when every try was refused and the policy kept.
    pub step_fraction: f64,
    /// Mean KL(π_old ‖ π_new) over the batch's states.
    pub kl: f64,
    /// Change of the reward surrogate.
    pub reward_surrogate_change: f64,
    /// Change of the cost surrogate.
    pub cost_surrogate_change: f64,
}

/// A batch of states and actions with the policy's distribution at them before the step.
pub(crate) struct PolicyBatch {
    /// The policy's input `[s, w = 0]`, `[B, obs + 1]`.
    x: Tensor,
    /// `atanh(a)`, `[B, A]`.
    u: Tensor,
    old_mean: Tensor,
    old_log_std: Tensor,
    /// `log π_old(a|s)` over `u` (no tanh correction), `[B]`.
    old_log_prob: Tensor,
    rows: usize,
    act: usize,
}

impl PolicyBatch {
    /// `obs: [B, obs_dim]`, `action: [B, act_dim]` in [-1, 1].
    pub(crate) fn new(
        policy: &Ensemble,
        bounds: LogStdBounds,
        obs: &[f32],
        obs_dim: usize,
        action: &[f32],
        act_dim: usize,
    ) -> Result<Self, AgentError> {
        let rows = action.len() / act_dim.max(1);
        let device = Device::Cpu;
        let obs = Tensor::from_slice(obs, (rows, obs_dim), &device)?;
        let x = Tensor::cat(&[obs, Tensor::zeros((rows, 1), DType::F32, &device)?], D::Minus1)?;
        let u: Vec<f32> = action.iter().map(|&v| v.clamp(-ACTION_LIMIT, ACTION_LIMIT).atanh()).collect();
        let u = Tensor::from_vec(u, (rows, act_dim), &device)?;
        let (old_mean, old_log_std) = policy_head(&policy.detached(), &x, bounds)?;
        let old_log_prob = gaussian_log_prob(&u, &old_mean, &old_log_std)?.detach();
        Ok(Self { x, u, old_mean, old_log_std, old_log_prob, rows, act: act_dim })
    }

    /// `log π_old(a|s)` of the squashed policy (tanh correction included): what an actor reports
    /// as the behaviour log-probability.
    pub(crate) fn old_log_prob_squashed(&self) -> Result<Vec<f32>, AgentError> {
        let a = self.u.tanh()?;
        let correction = ((a.sqr()?.neg()? + 1.0)?.clamp(1e-12, 1.0)?.log()?).sum(1)?;
        let constant = 0.5 * (2.0 * std::f64::consts::PI).ln() * self.act as f64;
        Ok(((&self.old_log_prob - correction)? - constant)?.to_vec1::<f32>()?)
    }

    /// Rows held.
    pub(crate) fn rows(&self) -> usize {
        self.rows
    }
}

/// `Σ_j log N(u_j; μ_j, σ_j)` per row without the constant (and without the tanh correction,
/// which does not depend on the parameters), `[B]`.
fn gaussian_log_prob(u: &Tensor, mean: &Tensor, log_std: &Tensor) -> candle_core::Result<Tensor> {
    let z = ((u - mean)? * log_std.neg()?.exp()?)?;
    ((z.sqr()? * -0.5)? - log_std)?.sum(1)
}

/// The step on `policy` that maximises the reward surrogate `mean(π_θ/π_old · reward_weights)`
/// within the KL bound while keeping `constraint + Δ(mean(π_θ/π_old · cost_weights)) ≤ 0` to
/// first order; kept only if the line search finds a fraction whose exact KL is inside the
/// bound, whose cost surrogate rises by no more than the budget's slack `max(−constraint, 0)`,
/// and (from a feasible policy) whose reward surrogate does not fall.
pub(crate) fn constrained_step(
    policy: &Ensemble,
    bounds: LogStdBounds,
    batch: &PolicyBatch,
    reward_weights: &[f32],
    cost_weights: &[f32],
    constraint: f64,
    settings: StepSettings,
) -> Result<StepOutcome, AgentError> {
    let (n, device) = (batch.rows, Device::Cpu);
    let gradient = |weights: &[f32]| -> Result<Vec<f32>, AgentError> {
        let (mean, log_std) = policy_head(&policy.tracked(), &batch.x, bounds)?;
        let weights = Tensor::from_slice(weights, n, &device)?;
        let surrogate = (gaussian_log_prob(&batch.u, &mean, &log_std)?.mul(&weights)?.sum_all()? / n as f64)?;
        let grads = surrogate.backward()?;
        let mut flat = Vec::new();
        for (_, var) in policy.named_params() {
            let g =
                grads.get(var).ok_or_else(|| candle_core::Error::Msg("policy parameter without gradient".into()))?;
            flat.extend(g.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(flat)
    };
    let (g, b) = (gradient(reward_weights)?, gradient(cost_weights)?);

    let mut failure = None;
    let mut fvp = |v: &[f32]| match super::fisher_vector_product(policy, &batch.x, bounds, v, settings.cg_damping) {
        Ok(product) => product,
        Err(e) => {
            // A zero product ends the solve; the error is returned below.
            failure.get_or_insert(e);
            vec![0.0; v.len()]
        }
    };
    let (hg, _) = super::conjugate_gradient(&mut fvp, &g, settings.cg_iterations, 1e-10);
    let (hb, _) = super::conjugate_gradient(&mut fvp, &b, settings.cg_iterations, 1e-10);
    if let Some(e) = failure {
        return Err(e.into());
    }
    let step = super::cpo_step(StepQuantities {
        q: super::dot(&g, &hg),
        r: super::dot(&g, &hb),
        s: super::dot(&b, &hb),
        c: constraint,
        max_kl: settings.max_kl,
    });
    let direction: Vec<f32> =
        hg.iter().zip(&hb).map(|(&x, &y)| (step.coef_g * f64::from(x) + step.coef_b * f64::from(y)) as f32).collect();

    let start = flat_params(policy)?;
    let wants_reward =
        matches!(step.case, CpoCase::NoCostGradient | CpoCase::WholeBallFeasible | CpoCase::FeasibleActive);
    let (reward_w, cost_w) =
        (Tensor::from_slice(reward_weights, n, &device)?, Tensor::from_slice(cost_weights, n, &device)?);
    let old_mean = batch.old_mean.flatten_all()?.to_vec1::<f32>()?;
    let old_log_std = batch.old_log_std.flatten_all()?.to_vec1::<f32>()?;
    // At the old parameters the surrogates are the weights' means.
    let (reward_0, cost_0) =
        (f64::from(reward_w.mean_all()?.to_scalar::<f32>()?), f64::from(cost_w.mean_all()?.to_scalar::<f32>()?));
    let mut fraction = 1.0;
    for _ in 0..settings.backtrack_steps.max(1) {
        let moved: Vec<f32> =
            start.iter().zip(&direction).map(|(&p, &d)| p + (fraction * f64::from(d)) as f32).collect();
        set_params(policy, &moved)?;
        let (mean, log_std) = policy_head(&policy.detached(), &batch.x, bounds)?;
        let ratio = (gaussian_log_prob(&batch.u, &mean, &log_std)? - &batch.old_log_prob)?.exp()?;
        let reward_change = f64::from(ratio.mul(&reward_w)?.mean_all()?.to_scalar::<f32>()?) - reward_0;
        let cost_change = f64::from(ratio.mul(&cost_w)?.mean_all()?.to_scalar::<f32>()?) - cost_0;
        let (mean, log_std) = (mean.flatten_all()?.to_vec1::<f32>()?, log_std.flatten_all()?.to_vec1::<f32>()?);
        let kl = super::mean_gaussian_kl(&old_mean, &old_log_std, &mean, &log_std, batch.act);
        let finite = kl.is_finite() && reward_change.is_finite() && cost_change.is_finite();
        if finite
            && kl <= settings.max_kl
            && cost_change <= (-constraint).max(0.0)
            && (!wants_reward || reward_change >= 0.0)
        {
            return Ok(StepOutcome {
                case: step.case,
                step_fraction: fraction,
                kl,
                reward_surrogate_change: reward_change,
                cost_surrogate_change: cost_change,
            });
        }
        fraction *= settings.backtrack_coef;
    }
    set_params(policy, &start)?;
    Ok(StepOutcome {
        case: step.case,
        step_fraction: 0.0,
        kl: 0.0,
        reward_surrogate_change: 0.0,
        cost_surrogate_change: 0.0,
    })
}

/// The hyperparameters CPO and OffTRC share, borrowed from either's config for one check.
pub(crate) struct SharedKeys<'a> {
    pub hidden: &'a [usize],
    pub gamma: f64,
    pub gae_lambda: f64,
    pub max_kl: f64,
    pub cg_iterations: usize,
    pub cg_damping: f64,
    pub backtrack_coef: f64,
    pub value_lr: f64,
    pub cost_budget: f64,
    pub horizon: u32,
    pub log_std: (f64, f64),
}

impl SharedKeys<'_> {
    /// Refuses the first out-of-range value, naming its key.
    pub(crate) fn validate(&self) -> Result<(), crate::error::ConfigError> {
        let bad =
            |key: &str, reason: &str| Err(crate::error::ConfigError::Value { key: key.into(), reason: reason.into() });
        let unit = |x: f64| x.is_finite() && (0.0..=1.0).contains(&x);
        if self.hidden.is_empty() || self.hidden.iter().any(|&h| h == 0 || h > 4096) {
            return bad("hidden", "must be 1 to 4096 units per layer, at least one layer");
        }
        if !unit(self.gamma) || self.gamma == 1.0 {
            return bad("gamma", "must be in [0, 1)");
        }
        if !unit(self.gae_lambda) {
            return bad("gae_lambda", "must be in [0, 1]");
        }
        if !(self.max_kl.is_finite() && self.max_kl > 0.0) {
            return bad("max_kl", "must be > 0");
        }
        if self.cg_iterations == 0 {
            return bad("cg_iterations", "must be ≥ 1");
        }
        if !(self.cg_damping.is_finite() && self.cg_damping >= 0.0) {
            return bad("cg_damping", "must be ≥ 0");
        }
        if !(self.backtrack_coef > 0.0 && self.backtrack_coef < 1.0) {
            return bad("backtrack_coef", "must be in (0, 1)");
        }
        if !(self.value_lr.is_finite() && self.value_lr > 0.0) {
            return bad("value_lr", "must be > 0");
        }
        if !(self.cost_budget.is_finite() && self.cost_budget >= 0.0) {
            return bad("cost_budget", "must be a cost sum ≥ 0");
        }
        if self.horizon == 0 {
            return bad("horizon", "must be ≥ 1");
        }
        let (min, max) = self.log_std;
        if !(min.is_finite() && max.is_finite() && min < max) {
            return bad("log_std_min", "must be finite and below log_std_max");
        }
        Ok(())
    }
}

/// The networks both trust-region learners keep: the policy (its λ input held at 0, so that
/// actors, publication and evaluation take it as they take the SAC baselines'), `V` and `V_c`,
/// and the generator of their initialisation and minibatch order.
pub(crate) struct TrustNets {
    pub(crate) shape: PolicyShape,
    pub(crate) policy: Ensemble,
    pub(crate) values: ValueNets,
    pub(crate) rng: ChaCha8Rng,
}

impl TrustNets {
    /// Fresh networks of `shape` (the value networks take its hidden widths), seeded by `seed`.
    pub(crate) fn new(shape: PolicyShape, value_lr: f64, seed: u64) -> Result<Self, AgentError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let policy = Ensemble::new(1, &shape.sizes(), &mut rng)?;
        let values = ValueNets::new(shape.obs_dim, &shape.hidden, value_lr, &mut rng)?;
        Ok(Self { shape, policy, values, rng })
    }

    /// A copy of the current policy, to act with (at w = 0).
    pub(crate) fn snapshot(&self) -> Result<Policy, AgentError> {
        Ok(Policy::from_layers(self.policy.snapshot()?, self.shape.clone()))
    }
}

/// The reward value `V` (member 0) and the cost value `V_c` (member 1) of the state, and their
/// optimiser.
pub(crate) struct ValueNets {
    pub(crate) net: Ensemble,
    pub(crate) opt: Adam,
}

impl ValueNets {
    /// Two MLPs `obs_dim → hidden… → 1`.
    pub(crate) fn new(obs_dim: usize, hidden: &[usize], lr: f64, rng: &mut ChaCha8Rng) -> Result<Self, AgentError> {
        let mut sizes = vec![obs_dim];
        sizes.extend(hidden);
        sizes.push(1);
        let net = Ensemble::new(2, &sizes, rng)?;
        let opt = Adam::new(lr, &params(&net));
        Ok(Self { net, opt })
    }

    /// `[V(s), V_c(s)]` for `obs: [B, obs_dim]`.
    pub(crate) fn predict(&self, obs: &Tensor) -> Result<[Vec<f32>; 2], AgentError> {
        let out = self.net.detached().forward(obs)?.squeeze(2)?.to_vec2::<f32>()?;
        let mut rows = out.into_iter();
        match (rows.next(), rows.next()) {
            (Some(v), Some(vc)) => Ok([v, vc]),
            _ => Err(candle_core::Error::Msg("value ensemble without two members".into()).into()),
        }
    }

    /// Adam on `½(V(s) − R)² + ½(V_c(s) − R_c)²`: `epochs` passes in minibatches of `batch`
    /// (`None`: one full-batch step per pass). Returns both mean squared errors before it.
    pub(crate) fn fit(
        &mut self,
        obs: &Tensor,
        targets: [&[f32]; 2],
        epochs: usize,
        batch: Option<usize>,
        rng: &mut ChaCha8Rng,
    ) -> Result<[f64; 2], AgentError> {
        let n = targets[0].len();
        let device = Device::Cpu;
        let all = Tensor::from_vec([targets[0], targets[1]].concat(), (2, n, 1), &device)?;
        let before = (self.net.detached().forward(obs)? - &all)?.sqr()?.mean((1, 2))?.to_vec1::<f32>()?;
        let params = params(&self.net);
        let mut order: Vec<u32> = (0..n as u32).collect();
        for _ in 0..epochs {
            match batch {
                None => {
                    let loss = ((self.net.tracked().forward(obs)? - &all)?.sqr()?.mean_all()? * 0.5)?;
                    self.opt.step(&params, &loss.backward()?)?;
                }
                Some(size) => {
                    order.shuffle(rng);
                    for chunk in order.chunks(size.max(1)) {
                        let idx = Tensor::from_slice(chunk, chunk.len(), &device)?;
                        let (x, y) = (obs.index_select(&idx, 0)?, all.index_select(&idx, 1)?);
                        let loss = ((self.net.tracked().forward(&x)? - y)?.sqr()?.mean_all()? * 0.5)?;
                        self.opt.step(&params, &loss.backward()?)?;
                    }
                }
            }
        }
        Ok([f64::from(before[0]), f64::from(before[1])])
    }
}

fn params(net: &Ensemble) -> Vec<&Var> {
    net.named_params().into_iter().map(|(_, v)| v).collect()
}

fn flat_params(net: &Ensemble) -> candle_core::Result<Vec<f32>> {
    let mut flat = Vec::new();
    for (_, var) in net.named_params() {
        flat.extend(var.as_tensor().flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(flat)
}

fn set_params(net: &Ensemble, flat: &[f32]) -> candle_core::Result<()> {
    let mut offset = 0;
    for (_, var) in net.named_params() {
        let t = var.as_tensor();
        let len = t.elem_count();
        let part =
            flat.get(offset..offset + len).ok_or_else(|| candle_core::Error::Msg("short parameter vector".into()))?;
        var.set(&Tensor::from_slice(part, t.shape(), t.device())?)?;
        offset += len;
    }
    Ok(())
}
