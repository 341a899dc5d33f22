//! The universal policy π(a|s,λ) alone: what actors, evaluation and the λ search act with.
//!
//! A [`Policy`] is built from the blob the learner publishes (`PolicyWeights.safetensors` in
//! `dvac.v1`: float32 tensors `policy.w<i>` of shape `[1, in_i, out_i]` and `policy.b<i>` of
//! shape `[1, 1, out_i]`; input `[s, w]`, output `[μ, raw log σ]`), from a checkpoint, or copied
//! from a learner's networks. It holds no critics, optimiser state or replay, so a process that
//! only acts never allocates them.

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;
use safetensors::{Dtype, SafeTensors};

use crate::error::AgentError;
use crate::nets::{Layers, LogStdBounds, PolicySample, concat_rows, mean_action, sample_policy};

/// How a policy picks actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// Sample from π(·|s,λ) (training).
    Sample,
    /// The mean action `tanh(μ)` (evaluation).
    Deterministic,
}

/// The shape of a policy network and its log σ bounds: what the learner and a process that
/// loads its weights must agree on.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyShape {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// Bounds of log σ.
    pub bounds: LogStdBounds,
}

impl PolicyShape {
    /// Layer widths, input `[s, w]` first, output `[μ, log σ]` last.
    pub fn sizes(&self) -> Vec<usize> {
        let mut sizes = vec![self.obs_dim + 1];
        sizes.extend(&self.hidden);
        sizes.push(2 * self.act_dim);
        sizes
    }

    /// The published tensors' names and shapes, in the order w0, b0, w1, b1, ….
    pub fn tensors(&self) -> Vec<(String, Vec<usize>)> {
        let sizes = self.sizes();
        let mut out = Vec::with_capacity(2 * (sizes.len() - 1));
        for (i, pair) in sizes.windows(2).enumerate() {
            out.push((format!("policy.w{i}"), vec![1, pair[0], pair[1]]));
            out.push((format!("policy.b{i}"), vec![1, 1, pair[1]]));
        }
        out
    }
}

/// Why policy weights could not be loaded. A failed load leaves nothing half-replaced.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// The bytes are not a safetensors file.
    #[error("the policy weights are not safetensors: {0}")]
    Format(String),
    /// A tensor is missing, of the wrong type or shape, or holds a non-finite value.
    #[error("tensor {name}: {reason}")]
    Tensor {
        /// The tensor at fault.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// The file holds other tensors besides the policy's.
    #[error("{got} tensors, the policy has {expected}")]
    Count {
        /// Tensors in the file.
        got: usize,
        /// Tensors of the policy.
        expected: usize,
    },
    /// Building a tensor failed (allocation).
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// The tensor `name` of `file` as float32 values, checked against `shape` and for finiteness.
pub(crate) fn read_f32(file: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Vec<f32>, WeightsError> {
    let bad = |reason: String| WeightsError::Tensor { name: name.to_owned(), reason };
    let view = file.tensor(name).map_err(|_| bad("missing".into()))?;
    if view.dtype() != Dtype::F32 {
        return Err(bad(format!("dtype {:?}, expected F32", view.dtype())));
    }
    if view.shape() != shape {
        return Err(bad(format!("shape {:?}, expected {shape:?}", view.shape())));
    }
    let values: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if values.iter().any(|v| !v.is_finite()) {
        return Err(bad("holds a non-finite value".into()));
    }
    Ok(values)
}

/// The policy tensors of a published blob, in [`PolicyShape::tensors`] order, each checked.
///
/// # Errors
/// [`WeightsError`] naming what is wrong; nothing is built then.
pub(crate) fn decode(bytes: &[u8], shape: &PolicyShape) -> Result<Vec<Tensor>, WeightsError> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| WeightsError::Format(e.to_string()))?;
    let expected = shape.tensors();
    if file.len() != expected.len() {
        return Err(WeightsError::Count { got: file.len(), expected: expected.len() });
    }
    expected
        .iter()
        .map(|(name, dims)| Ok(Tensor::from_vec(read_f32(&file, name, dims)?, dims.as_slice(), &Device::Cpu)?))
        .collect()
}

/// The universal policy network, for acting only.
#[derive(Clone)]
pub struct Policy {
    layers: Layers,
    shape: PolicyShape,
}

impl Policy {
    /// The policy in a published blob, checked against `shape` (every tensor present, float32,
    /// of the shape, finite; nothing else in the file).
    ///
    /// # Errors
    /// [`WeightsError`] naming the first fault.
    pub fn from_safetensors(bytes: &[u8], shape: PolicyShape) -> Result<Self, WeightsError> {
        let tensors = decode(bytes, &shape)?;
        Ok(Self::from_tensors(tensors, shape))
    }

    /// A policy of `shape` from its tensors in [`PolicyShape::tensors`] order.
    pub(crate) fn from_tensors(tensors: Vec<Tensor>, shape: PolicyShape) -> Self {
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for (i, t) in tensors.into_iter().enumerate() {
            if i % 2 == 0 { weights.push(t) } else { biases.push(t) }
        }
        Self { layers: Layers { weights, biases }, shape }
    }

    /// A policy of `shape` over `layers` (an `E = 1` ensemble's layers).
    pub(crate) fn from_layers(layers: Layers, shape: PolicyShape) -> Self {
        Self { layers, shape }
    }

    /// The network's shape.
    pub fn shape(&self) -> &PolicyShape {
        &self.shape
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.shape.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.shape.act_dim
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
        let PolicyShape { obs_dim, act_dim, bounds, .. } = self.shape;
        act_with(&self.layers, (obs_dim, act_dim, bounds), obs, w, mode, rng)
    }

    /// Sampled actions for `obs` at `w`, as [`Policy::act`] with [`ActMode::Sample`], and each
    /// one's log-density `log π(a|s, λ)` (tanh correction included, `[N]`): the behaviour
    /// log-probability off-policy trust-region updates weigh replayed actions by.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for mismatched inputs.
    pub fn act_logged<R: Rng + ?Sized>(
        &self,
        obs: &[f32],
        w: &[f32],
        rng: &mut R,
    ) -> Result<(Vec<f32>, Vec<f32>), AgentError> {
        let PolicyShape { obs_dim, act_dim, bounds, .. } = self.shape;
        let x = policy_input(obs_dim, obs, w)?;
        let sample = draw(&self.layers, &x, act_dim, bounds, rng)?;
        Ok((sample.action.flatten_all()?.to_vec1::<f32>()?, sample.log_prob.flatten_all()?.to_vec1::<f32>()?))
    }
}

/// [`Policy::act`] on the policy layers `layers` for observations of `obs_dim`, actions of
/// `act_dim` and log σ in `bounds`: the one acting path, which the learner's own
/// [`Dvac::act`](crate::Dvac::act) takes too.
pub(crate) fn act_with<R: Rng + ?Sized>(
    layers: &Layers,
    (o, a, bounds): (usize, usize, LogStdBounds),
    obs: &[f32],
    w: &[f32],
    mode: ActMode,
    rng: &mut R,
) -> Result<Vec<f32>, AgentError> {
    let x = policy_input(o, obs, w)?;
    let action = match mode {
        ActMode::Deterministic => mean_action(layers, &x, bounds)?,
        ActMode::Sample => draw(layers, &x, a, bounds, rng)?.action,
    };
    Ok(action.flatten_all()?.to_vec1::<f32>()?)
}

/// The policy's input rows `[s, w]` for `obs` (`[N, obs_dim]`) at `w` (`[N]`).
fn policy_input(obs_dim: usize, obs: &[f32], w: &[f32]) -> Result<Tensor, AgentError> {
    let n = w.len();
    if obs.len() != n * obs_dim {
        return Err(AgentError::Dimension { what: "obs", expected: n * obs_dim, got: obs.len() });
    }
    Ok(Tensor::from_vec(concat_rows(n, &[(obs, obs_dim), (w, 1)]), (n, obs_dim + 1), &Device::Cpu)?)
}

/// One draw of the policy at the rows `x`, noise from `rng`.
fn draw<R: Rng + ?Sized>(
    layers: &Layers,
    x: &Tensor,
    act_dim: usize,
    bounds: LogStdBounds,
    rng: &mut R,
) -> Result<PolicySample, AgentError> {
    let n = x.dim(0)?;
    let eps: Vec<f32> = (0..n * act_dim).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    Ok(sample_policy(layers, x, &Tensor::from_vec(eps, (n, act_dim), &Device::Cpu)?, bounds)?)
}

/// The policy and the cost critic Q_c(s,a,λ): all that the λ search's Ĵ_c needs (paper §IV-D),
/// and the twin critics beside them for `dvac-eval calibration`; without the targets,
/// optimisers or replay of the learner.
#[derive(Clone)]
pub struct CostModel {
    policy: Policy,
    /// The layers of Q_c (`E = 1`, or 2 for a pessimistic pair), input `[s, a, w]` (none for
    /// the trust-region baselines).
    cost_critic: Option<Layers>,
    /// The twins (`E = 2`), input `[s, a, w]`: the reward critic of the decomposed form, R̂_λ's
    /// of the Lagrangian one (none for the trust-region baselines).
    twins: Option<Layers>,
}

impl CostModel {
    /// Pairs `policy` with the twins' and the cost critic's layers.
    pub(crate) fn new(policy: Policy, twins: Layers, cost_critic: Layers) -> Self {
        Self { policy, cost_critic: Some(cost_critic), twins: Some(twins) }
    }

    /// A policy without a cost critic (CPO, OffTRC): evaluated, never searched.
    pub(crate) fn policy_only(policy: Policy) -> Self {
        Self { policy, cost_critic: None, twins: None }
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.policy.obs_dim()
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.policy.act_dim()
    }

    /// Q_c at the rows `[s, a, w]` of `x_q` (`[N, obs+act+1]`), `[N]`: a pair's larger value.
    ///
    /// # Errors
    /// [`AgentError::Dimension`] for a ragged `x_q`, [`AgentError::WrongLearner`] without
    /// critics (a trust-region baseline), tensor errors.
    pub fn cost_values(&self, x_q: &[f32]) -> Result<Vec<f32>, AgentError> {
        // `[members, N, 1]`: a pessimistic pair is read as its larger member, as it trains.
        Ok(self.read(self.cost_critic.as_ref(), x_q)?.max(0)?.flatten_all()?.to_vec1()?)
    }

    /// The twins at the rows `[s, a, w]` of `x_q`, `[N]`: the smaller of the two, as the actor
    /// loss reads them (eq. 33), on the twins' scale (soft values of `reward_scale`·r, or of
    /// R̂_λ for the Lagrangian critic).
    ///
    /// # Errors
    /// As [`CostModel::cost_values`].
    pub fn twin_values(&self, x_q: &[f32]) -> Result<Vec<f32>, AgentError> {
        Ok(self.read(self.twins.as_ref(), x_q)?.min(0)?.flatten_all()?.to_vec1()?)
    }

    /// `critic`'s `[members, N, 1]` at the rows of `x_q`.
    fn read(&self, critic: Option<&Layers>, x_q: &[f32]) -> Result<Tensor, AgentError> {
        let width = self.policy.obs_dim() + self.policy.act_dim() + 1;
        if !x_q.len().is_multiple_of(width) {
            return Err(AgentError::Dimension { what: "x_q", expected: width, got: x_q.len() % width });
        }
        let critic = critic.ok_or(AgentError::WrongLearner {
            algorithm: "a trust-region baseline",
            expected: "searchable: its checkpoint has no cost critic Q_c",
        })?;
        let x = Tensor::from_vec(x_q.to_vec(), (x_q.len() / width, width), &Device::Cpu)?;
        Ok(critic.forward(&x)?)
    }
}
