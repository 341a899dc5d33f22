//! The passes of one update, differentiated by hand on gemm, with every buffer kept in a
//! [`Workspace`] that lives across updates. An update is three passes, in order:
//!
//! 1. [`Nets::draw`], row by row: the policy's samples at s′ and the twins' Bellman targets
//!    from them (eq. 30), and the policy's samples at s (for the conservative term and the
//!    actor loss);
//! 2. the critic's gradients, in two halves that share no parameter: [`Nets::twin_pass`]
//!    (the twins' residuals, eq. 28) and [`Nets::cost_pass`] (Q_c's target and residuals,
//!    eq. 29 and 31, with eq. 32's term), each over the whole batch;
//! 3. [`Nets::actor_gradients`] through the stepped critic, row by row.
//!
//! One thread runs them one after the other; [`super::split`] runs the row-wise passes on
//! parts of the batch and the two critic halves side by side.

use std::ops::Range;

use super::{Dvac, Inputs, UpdateStats, mean};
use crate::config::CostPairTarget;
use crate::ensemble::{EnsembleData, EnsembleGrads, Pass, Scratch};
use crate::error::AgentError;
use crate::head::Head;
use crate::nets::{COST_CRITIC, Layers, LogStdBounds, critic_members};

/// The twin members of the critic ensemble; [`COST_CRITIC`] follows them.
const TWINS: usize = 2;

/// What the passes read: the networks, as tensor handles that share the agent's storage (an
/// optimiser step in place is seen by every holder), and the figures of the losses. Cheap to
/// build and to send to a worker thread.
#[derive(Clone)]
pub(crate) struct Nets {
    obs_dim: usize,
    act_dim: usize,
    policy: Layers,
    critic: Layers,
    critic_target: Layers,
    bounds: LogStdBounds,
    /// α of the targets' soft value.
    alpha: f32,
    gamma: f32,
    reward_scale: f32,
    /// Eq. 32's weight (DVAC's alone; 0 for the baselines).
    beta: f32,
    /// How the actor loss weighs reward and cost.
    actor_weight: ActorWeight,
    /// Members of Q_c after the twins: 1, or 2 read as their larger value.
    cost_members: usize,
    /// A pair's members each fit their own target (`CostPairTarget::Own`), not one shared.
    cost_own_targets: bool,
}

/// The w = λ/(1+λ) with which the actor loss `(1 − w)(α log π − min Q) + w·Q_c` weighs its
/// terms.
#[derive(Clone, Copy, Debug, PartialEq)]
enum ActorWeight {
    /// DVAC's Lagrangian critic: λ lives inside the twins, the loss reads them alone (w = 0).
    InCritic,
    /// The baselines' one λ.
    Fixed(f32),
    /// DVAC's decomposed critic: each row's own drawn w.
    PerRow,
}

impl Dvac {
    /// The passes' view of the agent as it is now.
    pub(crate) fn nets(&self) -> Nets {
        let traits = self.config.algorithm.traits();
        let actor_weight = if traits.actor_reads_cost_critic {
            ActorWeight::Fixed(self.lambda().map_or(0.0, |l| crate::prior::w_of_lambda(l) as f32))
        } else if self.config.twins_learn_lagrangian() {
            ActorWeight::InCritic
        } else {
            ActorWeight::PerRow
        };
        Nets {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            policy: self.policy.detached(),
            critic: self.critic.detached(),
            critic_target: self.critic_target.clone(),
            bounds: self.bounds(),
            alpha: self.alpha() as f32,
            gamma: self.config.gamma as f32,
            reward_scale: self.config.reward_scale as f32,
            beta: if traits.conservative { self.config.conservative_weight as f32 } else { 0.0 },
            actor_weight,
            cost_members: self.config.cost_critics,
            cost_own_targets: self.config.cost_pair_target == CostPairTarget::Own,
        }
    }
}

/// Rows of a batch's [`Inputs`] as slices: the whole batch, or one thread's part of it.
#[derive(Clone, Copy)]
pub(crate) struct Rows<'a> {
    pub(crate) batch: usize,
    obs: &'a [f32],
    next_obs: &'a [f32],
    reward: &'a [f32],
    cost: &'a [f32],
    not_done: &'a [f32],
    w: &'a [f32],
    x_q: &'a [f32],
    x_pi: &'a [f32],
    x_pi_next: &'a [f32],
    eps: &'a [f32],
    eps_next: &'a [f32],
}

impl Inputs {
    /// Rows `range` of the batch (`range` within `0..batch`).
    pub(crate) fn rows(&self, range: Range<usize>, obs_dim: usize, act_dim: usize) -> Rows<'_> {
        let (start, end) = (range.start.min(self.batch), range.end.min(self.batch));
        let end = end.max(start);
        fn cut(v: &[f32], width: usize, start: usize, end: usize) -> &[f32] {
            v.get(start * width..end * width).unwrap_or(&[])
        }
        Rows {
            batch: end - start,
            obs: cut(&self.obs, obs_dim, start, end),
            next_obs: cut(&self.next_obs, obs_dim, start, end),
            reward: cut(&self.reward, 1, start, end),
            cost: cut(&self.cost, 1, start, end),
            not_done: cut(&self.not_done, 1, start, end),
            w: cut(&self.w, 1, start, end),
            x_q: cut(&self.x_q, obs_dim + act_dim + 1, start, end),
            x_pi: cut(&self.x_pi, obs_dim + 1, start, end),
            x_pi_next: cut(&self.x_pi_next, obs_dim + 1, start, end),
            eps: cut(&self.eps, act_dim, start, end),
            eps_next: cut(&self.eps_next, act_dim, start, end),
        }
    }
}

/// What [`Nets::draw`] yields on some rows: the policy's passes (kept for the actor's
/// backward) and the twins' targets.
#[derive(Default)]
pub(crate) struct Samples {
    /// π at s′.
    pi_next: Pass,
    pub(crate) head_next: Head,
    /// `[s′, a′, w]` rows.
    x_q_next: Vec<f32>,
    /// The target twins at `(s′, a′)`.
    target: Pass,
    /// Q̂ of eq. 30, `[B]`.
    pub(crate) q_hat: Vec<f32>,
    /// π at s.
    pi: Pass,
    pub(crate) head: Head,
}

impl Samples {
    /// The samples as the critic passes read them.
    pub(crate) fn drawn(&self) -> Drawn<'_> {
        Drawn { next_action: &self.head_next.action, q_hat: &self.q_hat, action: &self.head.action }
    }
}

/// What the critic passes read of [`Nets::draw`]'s results over the whole batch.
#[derive(Clone, Copy)]
pub(crate) struct Drawn<'a> {
    /// `a′ ~ π(·|s′, λ)`, `[B, A]`.
    pub(crate) next_action: &'a [f32],
    /// Q̂ of eq. 30, `[B]`.
    pub(crate) q_hat: &'a [f32],
    /// `a_π ~ π(·|s, λ)`, `[B, A]`.
    pub(crate) action: &'a [f32],
}

/// The buffers of the critic passes.
#[derive(Default)]
pub(crate) struct CriticWork {
    /// `[s′, a′, w]` rows.
    x_q_next: Vec<f32>,
    /// The target Q_c at `(s′, a′)`.
    target: Pass,
    /// Q̂_c of eq. 31, `[B]`.
    pub(crate) y: Vec<f32>,
    /// `[s, a_π, w]` rows.
    x_q_pi: Vec<f32>,
    /// The critics at replay pairs, and Q_c at the policy's actions.
    replay: Pass,
    policy: Pass,
    grad_q: Vec<f32>,
    grad_qc: Vec<f32>,
    pub(crate) grads: EnsembleGrads,
    scratch: Scratch,
}

/// The buffers of the actor pass.
#[derive(Default)]
pub(crate) struct ActorWork {
    /// `[s, a_π, w]` rows.
    x_q_pi: Vec<f32>,
    /// The stepped critic at `(s, a_π)`.
    q: Pass,
    pick: Vec<f32>,
    /// Each row's weight on `log π` in the loss's gradient, `(1 − w)·α/B`.
    log_prob_weight: Vec<f32>,
    dq_da: Vec<f32>,
    grad_head: Vec<f32>,
    pub(crate) grads: EnsembleGrads,
    scratch: Scratch,
}

/// The buffers of one update; they grow on the first update and are reused after.
#[derive(Default)]
pub(crate) struct Workspace {
    pub(crate) samples: Samples,
    pub(crate) critic: CriticWork,
    pub(crate) actor: ActorWork,
}

impl Nets {
    pub(crate) fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub(crate) fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Members of Q_c (1, or 2 for the pessimistic pair).
    pub(crate) fn cost_members(&self) -> usize {
        self.cost_members
    }

    /// `a ~ π(·|s, λ)` for the rows `x_pi = [s, w]` and noise `eps`, into `pass` and `head`.
    fn sample_policy_into(
        &self,
        x_pi: &[f32],
        eps: &[f32],
        pass: &mut Pass,
        head: &mut Head,
    ) -> Result<(), AgentError> {
        EnsembleData::new(&self.policy.weights, &self.policy.biases)?.forward(0, 1, x_pi, pass)?;
        head.forward(pass.output(), eps, self.act_dim, self.bounds);
        Ok(())
    }

    /// Pass 1 on the rows of `x`: one policy sample at s′ and the twins' targets from it,
    /// and one policy sample at s.
    pub(crate) fn draw(&self, x: &Rows, samples: &mut Samples) -> Result<(), AgentError> {
        self.sample_policy_into(x.x_pi_next, x.eps_next, &mut samples.pi_next, &mut samples.head_next)?;
        self.twin_targets(x, samples)?;
        self.sample_policy_into(x.x_pi, x.eps, &mut samples.pi, &mut samples.head)
    }

    /// The whole critic half of an update on one thread: [`Nets::draw`], then both critic
    /// passes (lines 11–12).
    pub(crate) fn critic_pass(&self, x: &Rows, work: &mut Workspace) -> Result<UpdateStats, AgentError> {
        self.draw(x, &mut work.samples)?;
        let twins = self.twin_pass(x, work.samples.drawn(), &mut work.critic)?;
        let cost = self.cost_pass(x, work.samples.drawn(), &mut work.critic)?;
        Ok(merged(twins, cost))
    }

    /// The target critics' members `members` at `(s′, a′)` (rows `x_q_next`, built here) into
    /// `target`; nothing here is differentiated (targets are constants of the critic loss:
    /// semi-gradient).
    fn target_values(
        &self,
        x: &Rows,
        next_action: &[f32],
        members: Range<usize>,
        x_q_next: &mut Vec<f32>,
        target: &mut Pass,
    ) -> Result<(), AgentError> {
        let blocks = [(x.next_obs, self.obs_dim), (next_action, self.act_dim), (x.w, 1)];
        crate::nets::concat_rows_into(x_q_next, x.batch, &blocks);
        let data = EnsembleData::new(&self.critic_target.weights, &self.critic_target.biases)?;
        data.forward(members.start, members.len(), x_q_next, target)?;
        Ok(())
    }

    /// Q̂ of eq. 30 (and 11) into `samples.q_hat`, from the policy's sample at s′ in
    /// `samples` and the target twins.
    fn twin_targets(&self, x: &Rows, samples: &mut Samples) -> Result<(), AgentError> {
        let b = x.batch;
        let Samples { head_next, x_q_next, target, q_hat, .. } = samples;
        self.target_values(x, &head_next.action, 0..TWINS, x_q_next, target)?;
        let q_next = target.output();
        let (alpha, gamma, scale) = (self.alpha, self.gamma, self.reward_scale);
        // Only the Lagrangian critic's twins learn R̂_λ; the others learn the reward alone.
        let lagrangian = self.actor_weight == ActorWeight::InCritic;
        q_hat.clear();
        for r in 0..b {
            let soft_v = q_next[r].min(q_next[b + r]) - alpha * head_next.log_prob[r];
            // DVAC: the Lagrangian reward R̂_λ = (1 − w)·r − w·c (eq. 5 with w = λ/(1+λ)). The
            // decomposed critic's and the baselines' twins learn the reward alone; λ enters
            // their actor loss.
            let w = x.w[r];
            let reward = scale * x.reward[r];
            let r_hat = if lagrangian { (1.0 - w) * reward - w * x.cost[r] } else { reward };
            // `not_done` masks only true termination: truncated transitions bootstrap.
            q_hat.push(r_hat + gamma * x.not_done[r] * soft_v);
        }
        Ok(())
    }

    /// Q̂_c of eq. 31 (and 12) into `work.y`, from the current policy at s′ and the target Q_c:
    /// one target `[B]` (a pair's larger value: the mirror of the twins' `min`), or for a pair
    /// on its own targets one per member, `[members, B]`, each from its own target member.
    pub(crate) fn cost_targets(&self, x: &Rows, drawn: Drawn, work: &mut CriticWork) -> Result<(), AgentError> {
        let members = COST_CRITIC..critic_members(self.cost_members);
        self.target_values(x, drawn.next_action, members, &mut work.x_q_next, &mut work.target)?;
        let q_next = work.target.output();
        let rows = x.batch;
        // No entropy term: Q_c estimates the plain discounted cost. Costs are non-negative, so
        // is their discounted sum: the target is held at ≥ 0. Without it a critic the policy
        // exploits (it picks actions where Q, and so −w·Q_c, is optimistic) drifts below any
        // possible cost; measured: Q_c ≈ −4 on replay pairs.
        let target = |r: usize, q: f32| (x.cost[r] + self.gamma * x.not_done[r] * q).max(0.0);
        work.y.clear();
        if self.cost_own_targets {
            for e in 0..self.cost_members {
                work.y.extend((0..rows).map(|r| target(r, q_next[e * rows + r])));
            }
        } else {
            work.y.extend((0..rows).map(|r| target(r, pessimistic(q_next, rows, self.cost_members, r).1)));
        }
        Ok(())
    }

    /// The twins' half of the critic gradients (line 11, eq. 28 for both): `∂L/∂q = (q − Q̂)/B`
    /// per twin by a manual backward into their slots of `work.grads`. Returns the twins' loss
    /// figures.
    pub(crate) fn twin_pass(&self, x: &Rows, drawn: Drawn, work: &mut CriticWork) -> Result<UpdateStats, AgentError> {
        let data = EnsembleData::new(&self.critic.weights, &self.critic.biases)?;
        data.forward(0, TWINS, x.x_q, &mut work.replay)?;
        let sq = residuals(work.replay.output(), drawn.q_hat, x.batch, TWINS, 0.0, &mut work.grad_q);
        data.backward(&work.replay, x.x_q, &work.grad_q, &mut work.scratch, &mut work.grads, false)?;
        let half_over_b = 0.5 / x.batch as f64;
        Ok(UpdateStats {
            critic_loss: (half_over_b * sq) as f32,
            q_mean: mean(work.replay.output()) as f32,
            ..UpdateStats::default()
        })
    }

    /// Q_c's half of the critic gradients (line 12, eq. 29 with eq. 32's term): its target,
    /// then by a manual backward into its slots of `work.grads` `∂L/∂q = (q − y)/B + β/B` at
    /// replay actions and `−β/B` at the policy's actions (rows `[s, a_π, w]`), for each member
    /// of a pair alike (against the one target, or each its own). Returns Q_c's loss figures:
    /// its loss summed over members, and its values as read (a pair's larger one).
    pub(crate) fn cost_pass(&self, x: &Rows, drawn: Drawn, work: &mut CriticWork) -> Result<UpdateStats, AgentError> {
        let rows = x.batch;
        let inv_b = 1.0 / rows as f32;
        // The conservative term is DVAC's (eq. 32); the baselines fit Q_c by Bellman alone.
        let beta = self.beta;
        self.cost_targets(x, drawn, work)?;
        let data = EnsembleData::new(&self.critic.weights, &self.critic.biases)?;
        let members = self.cost_members;
        data.forward(COST_CRITIC, members, x.x_q, &mut work.replay)?;
        let blocks = [(x.obs, self.obs_dim), (drawn.action, self.act_dim), (x.w, 1)];
        crate::nets::concat_rows_into(&mut work.x_q_pi, rows, &blocks);
        data.forward(COST_CRITIC, members, &work.x_q_pi, &mut work.policy)?;
        let sq = residuals(work.replay.output(), &work.y, rows, members, beta * inv_b, &mut work.grad_q);
        data.backward(&work.replay, x.x_q, &work.grad_q, &mut work.scratch, &mut work.grads, false)?;
        if beta > 0.0 {
            work.grad_qc.clear();
            work.grad_qc.resize(members * rows, -beta * inv_b);
            // Q_c's gradients at the policy's actions add onto its replay-pair gradients.
            data.backward(&work.policy, &work.x_q_pi, &work.grad_qc, &mut work.scratch, &mut work.grads, true)?;
        }
        let read = |pass: &Pass| {
            let values = pass.output();
            (0..rows).map(|r| f64::from(pessimistic(values, rows, members, r).1)).sum::<f64>() / rows.max(1) as f64
        };
        let qc_replay = read(&work.replay);
        Ok(UpdateStats {
            cost_critic_loss: (0.5 / rows as f64 * sq) as f32,
            conservative: (qc_replay - read(&work.policy)) as f32,
            qc_mean: qc_replay as f32,
            ..UpdateStats::default()
        })
    }

    /// Gradients of the actor loss with respect to the policy's parameters into `work.grads`,
    /// for the rows of `x` and their samples in `samples`, and the loss's value.
    ///
    /// DVAC's Lagrangian critic: `E[α log π − min_i Q_i(s, a_π, λ)]` (eq. 33). The baselines,
    /// at their one λ with w = λ/(1+λ): `E[(α log π − min_i Q_r,i + λ Q_c)/(1+λ)]`
    /// `= E[(1 − w)(α log π − min_i Q_r,i) + w Q_c]`; DVAC's decomposed critic, the same with
    /// each row's own w (eq. 33 with Q of eq. 23). The critics (as they are now) enter only
    /// through `∂Q/∂a`, from a backward to the action columns of their input that forms no
    /// weight gradient.
    pub(crate) fn actor_gradients(
        &self,
        x: &Rows,
        alpha: f64,
        samples: &Samples,
        work: &mut ActorWork,
    ) -> Result<f64, AgentError> {
        let rows = x.batch;
        let inv_b = 1.0 / rows as f32;
        // The weights on the reward and cost terms; the Lagrangian critic holds λ inside.
        let members =
            if self.actor_weight == ActorWeight::InCritic { TWINS } else { critic_members(self.cost_members) };
        let w_of = |r: usize| match self.actor_weight {
            ActorWeight::InCritic => 0.0,
            ActorWeight::Fixed(w) => w,
            ActorWeight::PerRow => x.w[r],
        };
        let blocks = [(x.obs, self.obs_dim), (&samples.head.action[..], self.act_dim), (x.w, 1)];
        crate::nets::concat_rows_into(&mut work.x_q_pi, rows, &blocks);
        let data = EnsembleData::new(&self.critic.weights, &self.critic.biases)?;
        data.forward(0, members, &work.x_q_pi, &mut work.q)?;
        let q = work.q.output();
        // ∂ min(Q₁, Q₂)/∂Q_i picks the smaller twin (the first on ties), over B for the mean;
        // the loss is `… − Σ pick·Q`, so Q_c's `+w` weight enters as a pick of `−w/B` (on a
        // pair's larger member, the first on ties).
        work.pick.clear();
        work.pick.resize(members * rows, 0.0);
        work.log_prob_weight.clear();
        let mut loss = 0.0f64;
        for r in 0..rows {
            let w = w_of(r);
            let first_is_min = q[r] <= q[rows + r];
            let q_min = q[r].min(q[rows + r]);
            work.pick[if first_is_min { r } else { rows + r }] = (1.0 - w) * inv_b;
            let mut row_loss = f64::from(1.0 - w) * (alpha * f64::from(samples.head.log_prob[r]) - f64::from(q_min));
            if members > TWINS {
                let (member, q_c) = pessimistic(&q[COST_CRITIC * rows..], rows, self.cost_members, r);
                row_loss += f64::from(w * q_c);
                work.pick[(COST_CRITIC + member) * rows + r] = -w * inv_b;
            }
            loss += row_loss;
            work.log_prob_weight.push((f64::from(1.0 - w) * alpha / rows as f64) as f32);
        }
        work.dq_da.resize(rows * self.act_dim, 0.0);
        let actions = self.obs_dim..self.obs_dim + self.act_dim;
        data.input_gradient(&work.q, &work.pick, actions, &mut work.scratch, &mut work.dq_da)?;
        drop(data);

        samples.head.backward(&work.dq_da, &work.log_prob_weight, self.bounds, &mut work.grad_head);
        let data = EnsembleData::new(&self.policy.weights, &self.policy.biases)?;
        data.backward(&samples.pi, x.x_pi, &work.grad_head, &mut work.scratch, &mut work.grads, false)?;
        Ok(loss / rows.max(1) as f64)
    }
}

/// The larger of Q_c's `members` values in row `r` of `values` (`[members, rows]`), and which
/// member holds it (the first on ties): a pair is read pessimistically, one member as it is.
fn pessimistic(values: &[f32], rows: usize, members: usize, r: usize) -> (usize, f32) {
    let mut best = (0, values[r]);
    for e in 1..members {
        let v = values[e * rows + r];
        if v > best.1 {
            best = (e, v);
        }
    }
    best
}

/// `∂L/∂q = (q − y)/B + shift` into `grad` for each of `members` blocks of `q` (`[members, B]`)
/// against one target `y` for all (`[B]`) or each block's own (`[members, B]`); returns
/// `Σ (q − y)²` over them.
fn residuals(q: &[f32], y: &[f32], rows: usize, members: usize, shift: f32, grad: &mut Vec<f32>) -> f64 {
    let inv_b = 1.0 / rows as f32;
    let own = y.len() == members * rows && members > 1;
    grad.clear();
    let mut total = 0.0f64;
    for e in 0..members {
        let mut sq = 0.0f64;
        let y = if own { &y[e * rows..(e + 1) * rows] } else { &y[..rows] };
        for (qv, yv) in q[e * rows..(e + 1) * rows].iter().zip(y) {
            let d = qv - yv;
            sq += f64::from(d * d);
            grad.push(d * inv_b + shift);
        }
        total += sq;
    }
    total
}

/// The twins' figures and Q_c's, as one update's critic figures.
pub(crate) fn merged(twins: UpdateStats, cost: UpdateStats) -> UpdateStats {
    UpdateStats { critic_loss: twins.critic_loss, q_mean: twins.q_mean, ..cost }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::*;
    use crate::config::{CriticForm, DvacConfig};
    use crate::dvac::{matrix, member, params};
    use crate::nets::concat_rows;
    use crate::nets::sample_policy;
    use crate::replay::Batch;

    fn small_agent() -> Dvac {
        let config = DvacConfig {
            // A layer wider than `THIN` runs on gemm, the narrower ones on the thin kernels.
            hidden: vec![12, 6],
            batch_size: 3,
            replay_capacity: 4,
            conservative_weight: 0.7,
            ..DvacConfig::default()
        };
        Dvac::new(config, 2, 1).expect("agent")
    }

    fn small_batch() -> Batch {
        Batch {
            obs: vec![0.1, 0.2, 0.3, -0.4, -0.5, 0.6],
            action: vec![0.5, -0.5, 0.9],
            reward: vec![1.0, 0.0, -0.3],
            cost: vec![0.0, 1.0, 0.4],
            next_obs: vec![0.2, 0.1, 0.4, 0.3, -0.2, 0.5],
            terminated: vec![0.0, 1.0, 0.0],
            lambda: Vec::new(),
        }
    }

    /// The ensemble on candle's own ops (the fused layer forms no gradient for its first
    /// input, which this test needs to reach the actions).
    fn plain_forward(layers: &crate::nets::Layers, x: &Tensor) -> Tensor {
        let members = layers.weights[0].dim(0).expect("members");
        let (rows, cols) = x.dims2().expect("x");
        let broadcast = x.unsqueeze(0).and_then(|u| u.broadcast_as((members, rows, cols)));
        let mut h = broadcast.and_then(|b| b.contiguous()).expect("broadcast");
        let last = layers.weights.len() - 1;
        for (i, (w, b)) in layers.weights.iter().zip(&layers.biases).enumerate() {
            let z = h.matmul(w).expect("mm").broadcast_add(b).expect("add");
            h = if i == last { z } else { z.relu().expect("relu") };
        }
        h
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().expect("flat").to_vec1().expect("f32")
    }

    fn assert_close(auto: &[f32], manual: &[f32], tolerance: f32) {
        assert_eq!(auto.len(), manual.len());
        for (a, m) in auto.iter().zip(manual) {
            assert!((a - m).abs() < tolerance, "autograd {a} vs manual {m}");
        }
    }

    /// The policy's sample at the batch's states on candle's autograd (noise `eps`, `[B, 1]`),
    /// and the critic's members `0..members` at `(s, a_π, w)` with their weights detached.
    fn autograd_actor_terms(
        agent: &Dvac,
        inputs: &Inputs,
        batch: &Batch,
        w: &[f32],
        eps: Vec<f32>,
        members: usize,
    ) -> (crate::nets::PolicySample, Tensor) {
        let rows = w.len();
        let x_pi = matrix(inputs.x_pi.clone(), rows, 3).expect("x");
        let pi = sample_policy(&agent.policy.tracked(), &x_pi, &matrix(eps, rows, 1).expect("e"), agent.bounds())
            .expect("sample");
        let obs = matrix(batch.obs.clone(), rows, 2).expect("obs");
        let xq_pi = Tensor::cat(&[&obs, &pi.action, &matrix(w.to_vec(), rows, 1).expect("w")], 1).expect("cat");
        let q = plain_forward(&agent.critic.detached().members(0, members).expect("members"), &xq_pi);
        (pi, q)
    }

    /// The autograd `loss` equals the manual one, and its policy gradients equal the manual
    /// pass's `manual` and those of the batch split over 2 and 3 workers. Returns the gradients.
    fn assert_policy_gradients_match(
        agent: &Dvac,
        inputs: &Inputs,
        alpha: f64,
        loss: &Tensor,
        loss_manual: f64,
        manual: &EnsembleGrads,
    ) -> candle_core::backprop::GradStore {
        let loss_auto = f64::from(loss.to_scalar::<f32>().expect("v"));
        assert!((loss_auto - loss_manual).abs() < 1e-5, "{loss_auto} vs {loss_manual}");
        let grads = loss.backward().expect("backward");
        for (var, manual) in params(&agent.policy).into_iter().zip(manual.slices()) {
            assert_close(&values(grads.get(var.as_tensor()).expect("grad")), manual, 1e-5);
        }
        for threads in [2, 3] {
            let (_, split) = agent.split_gradients(inputs, alpha, threads).expect("split");
            for (var, manual) in params(&agent.policy).into_iter().zip(split.slices()) {
                assert_close(&values(grads.get(var.as_tensor()).expect("grad")), manual, 1e-5);
            }
        }
        grads
    }

    /// The autograd critic gradients `grads` equal the manual pass's `manual` and those of the
    /// batch split over 2 and 3 workers (uneven parts of 3 rows), reduced.
    fn assert_critic_gradients_match(
        agent: &Dvac,
        inputs: &Inputs,
        grads: &candle_core::backprop::GradStore,
        manual: &EnsembleGrads,
    ) {
        for (var, manual) in params(&agent.critic).into_iter().zip(manual.slices()) {
            assert_close(&values(grads.get(var.as_tensor()).expect("grad")), manual, 1e-5);
        }
        for threads in [2, 3] {
            let (split, _) = agent.split_gradients(inputs, agent.alpha(), threads).expect("split");
            for (var, manual) in params(&agent.critic).into_iter().zip(split.slices()) {
                assert_close(&values(grads.get(var.as_tensor()).expect("grad")), manual, 1e-5);
            }
        }
    }

    /// Eq. 33 with each row's own w on candle: the mean of `(1 − w)(α log π − min Q_r) + w·Q_c`.
    fn per_row_loss(pi: &crate::nets::PolicySample, q_min: &Tensor, q_c: &Tensor, w: &[f32], alpha: f64) -> Tensor {
        let w_column = matrix(w.to_vec(), w.len(), 1).expect("w");
        let one_minus_w = matrix(w.iter().map(|w| 1.0 - w).collect(), w.len(), 1).expect("1 - w");
        let reward_part = ((&pi.log_prob * alpha).expect("a") - q_min).expect("r");
        let rows_loss = ((reward_part * &one_minus_w).expect("rw") + (q_c * &w_column).expect("cw")).expect("l");
        rows_loss.mean_all().expect("mean")
    }

    #[test]
    fn manual_critic_gradients_match_candle_autograd() {
        let agent = small_agent();
        let batch = small_batch();
        let w = [0.3f32, 0.6, 0.9];
        let inputs = agent.inputs(&batch, &w, vec![0.1, 0.2, -0.3], vec![0.3, 0.4, 0.5]).expect("inputs");
        let targets = agent.targets(&inputs).expect("targets");
        let mut work = Workspace::default();
        let stats = agent.nets().critic_pass(&inputs.rows(0..3, 2, 1), &mut work).expect("manual");
        let x_q_pi = concat_rows(3, &[(&batch.obs, 2), (&work.samples.head.action, 1), (&w, 1)]);

        let critic = agent.critic.tracked();
        let q = critic.forward(&matrix(inputs.x_q.clone(), 3, 4).expect("x")).expect("q");
        let bellman =
            ((&q - &targets.all).expect("d").sqr().expect("s").sum_all().expect("s") * (0.5 / 3.0)).expect("b");
        let xq_pi = matrix(x_q_pi, 3, 4).expect("x");
        let qc_policy = critic.members(COST_CRITIC, 1).expect("m").forward(&xq_pi).expect("f").mean_all().expect("m");
        let qc_replay = member(&q, COST_CRITIC).expect("m").mean_all().expect("m");
        let loss = (&bellman + ((qc_replay - qc_policy).expect("c") * 0.7).expect("w")).expect("l");
        let grads = loss.backward().expect("backward");
        assert_critic_gradients_match(&agent, &inputs, &grads, &work.critic.grads);
        let bellman_value = f64::from(stats.critic_loss + stats.cost_critic_loss);
        let total = f64::from(bellman.to_scalar::<f32>().expect("v"));
        assert!((bellman_value - total).abs() < 1e-5, "{bellman_value} vs {total}");
    }

    #[test]
    fn manual_policy_gradients_match_candle_autograd() {
        let mut agent = small_agent();
        // Large noise pushes the actions towards ±1, where the tanh terms matter.
        agent.log_alpha = 0.4f64.ln();
        let batch = small_batch();
        let w = [0.2f32, 0.5, 0.8];
        let eps = vec![1.3f32, -0.7, 2.1];
        let inputs = agent.inputs(&batch, &w, eps.clone(), vec![0.0; 3]).expect("inputs");
        let (mut work, nets, rows) = (Workspace::default(), agent.nets(), inputs.rows(0..3, 2, 1));
        nets.draw(&rows, &mut work.samples).expect("pi");
        let loss_manual = nets.actor_gradients(&rows, 0.4, &work.samples, &mut work.actor).expect("manual");

        // The actor loss of eq. 33 on candle's autograd, through the whole graph: policy,
        // tanh-Gaussian head, and the twin critics with their weights detached.
        let (pi, q) = autograd_actor_terms(&agent, &inputs, &batch, &w, eps, TWINS);
        assert_close(&values(&pi.action), &work.samples.head.action, 1e-6);
        assert_close(&values(&pi.log_prob), &work.samples.head.log_prob, 1e-5);
        let q_min = member(&q, 0).expect("q1").minimum(&member(&q, 1).expect("q2")).expect("min");
        let loss = ((pi.log_prob.mean_all().expect("m") * 0.4).expect("a") - q_min.mean_all().expect("m")).expect("l");
        let grads = assert_policy_gradients_match(&agent, &inputs, 0.4, &loss, loss_manual, &work.actor.grads);
        // No gradient reaches the critic through the actor loss.
        for var in params(&agent.critic) {
            assert!(grads.get(var.as_tensor()).is_none(), "the actor loss sent a gradient into the critic");
        }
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
            lambda: Vec::new(),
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

    #[test]
    fn the_decomposed_critic_weighs_each_row_by_its_own_w() {
        // Eq. 23 as the parameterisation: per row, (1 − w)(α log π − min Q_r) + w·Q_c.
        let config = DvacConfig { critic: CriticForm::Decomposed, ..small_agent().config.clone() };
        let agent = Dvac::new(config, 2, 1).expect("agent");
        let batch = small_batch();
        let w = [0.1f32, 0.5, 0.9];
        let eps = vec![0.4f32, -1.2, 0.8];
        let inputs = agent.inputs(&batch, &w, eps.clone(), vec![0.2, -0.1, 0.3]).expect("inputs");
        let (mut work, nets, rows) = (Workspace::default(), agent.nets(), inputs.rows(0..3, 2, 1));
        nets.draw(&rows, &mut work.samples).expect("pi");

        // The twins' targets are the reward's alone: those of the Lagrangian critic at w = 0.
        let lagrangian = Dvac::new(small_agent().config.clone(), 2, 1).expect("agent");
        let at_zero = lagrangian.inputs(&batch, &[0.0; 3], eps.clone(), vec![0.2, -0.1, 0.3]).expect("inputs");
        let mut plain = Workspace::default();
        lagrangian.nets().draw(&at_zero.rows(0..3, 2, 1), &mut plain.samples).expect("pi");
        let target_q = |agent: &Dvac, x: &Inputs, work: &Workspace| -> Vec<f32> {
            let next = concat_rows(3, &[(&batch.next_obs, 2), (&work.samples.head_next.action, 1), (&x.w, 1)]);
            let q = plain_forward(&agent.critic_target.members(0, 2).expect("twins"), &matrix(next, 3, 4).expect("x"));
            let (q1, q2) = (values(&member(&q, 0).expect("q1")), values(&member(&q, 1).expect("q2")));
            q1.iter().zip(&q2).map(|(a, b)| a.min(*b)).collect()
        };
        let (alpha, gamma) = (agent.alpha() as f32, 0.99f32);
        for (work, agent, x) in [(&work, &agent, &inputs), (&plain, &lagrangian, &at_zero)] {
            let q_next = target_q(agent, x, work);
            let next_log_prob = &work.samples.head_next.log_prob;
            let rows = q_next.iter().zip(next_log_prob).zip(&batch.reward).zip(&batch.terminated);
            for ((((q, log_prob), reward), terminated), got) in rows.zip(&work.samples.q_hat) {
                let want = reward + gamma * (1.0 - terminated) * (q - alpha * log_prob);
                assert!((got - want).abs() < 1e-5, "{got} vs {want}");
            }
        }

        let alpha = 0.3;
        let loss_manual = nets.actor_gradients(&rows, alpha, &work.samples, &mut work.actor).expect("manual");
        let (pi, q) = autograd_actor_terms(&agent, &inputs, &batch, &w, eps, critic_members(1));
        let q_min = member(&q, 0).expect("q1").minimum(&member(&q, 1).expect("q2")).expect("min");
        let q_c = member(&q, COST_CRITIC).expect("qc");
        let loss = per_row_loss(&pi, &q_min, &q_c, &w, alpha);
        assert_policy_gradients_match(&agent, &inputs, alpha, &loss, loss_manual, &work.actor.grads);
    }

    #[test]
    fn the_baselines_actor_gradients_match_candle_autograd() {
        // sac-lag at λ = 1.5 (w = 0.6): (α log π − min Q_r + λ Q_c)/(1+λ).
        let config = DvacConfig {
            algorithm: crate::config::Algorithm::SacLag,
            lambda_prior: crate::LambdaPrior::Fixed { lambda: 1.5 },
            ..small_agent().config.clone()
        };
        let agent = Dvac::new(config, 2, 1).expect("agent");
        let batch = small_batch();
        let w = [0.6f32; 3];
        let eps = vec![0.4f32, -1.2, 0.8];
        let inputs = agent.inputs(&batch, &w, eps.clone(), vec![0.0; 3]).expect("inputs");
        let (mut work, nets, rows) = (Workspace::default(), agent.nets(), inputs.rows(0..3, 2, 1));
        nets.draw(&rows, &mut work.samples).expect("pi");
        let alpha = 0.3;
        let loss_manual = nets.actor_gradients(&rows, alpha, &work.samples, &mut work.actor).expect("manual");

        let (pi, q) = autograd_actor_terms(&agent, &inputs, &batch, &w, eps, critic_members(1));
        let q_min = member(&q, 0).expect("q1").minimum(&member(&q, 1).expect("q2")).expect("min");
        let q_c = member(&q, COST_CRITIC).expect("qc");
        let lambda = 1.5;
        let inner = ((pi.log_prob.mean_all().expect("m") * alpha).expect("a") - q_min.mean_all().expect("m"))
            .and_then(|t| t + (q_c.mean_all().expect("m") * lambda).expect("c"))
            .expect("l");
        let loss = (inner / (1.0 + lambda)).expect("scaled");
        assert_policy_gradients_match(&agent, &inputs, alpha, &loss, loss_manual, &work.actor.grads);
    }

    fn pair_agent(cost_pair_target: CostPairTarget) -> Dvac {
        let config = DvacConfig {
            cost_critics: 2,
            cost_pair_target,
            critic: CriticForm::Decomposed,
            ..small_agent().config.clone()
        };
        Dvac::new(config, 2, 1).expect("agent")
    }

    #[test]
    fn a_pessimistic_pair_s_critic_gradients_match_candle_autograd() {
        for target in [CostPairTarget::Max, CostPairTarget::Own] {
            pair_critic_gradients_match_candle_autograd(target);
        }
    }

    fn pair_critic_gradients_match_candle_autograd(cost_pair_target: CostPairTarget) {
        let agent = pair_agent(cost_pair_target);
        let batch = small_batch();
        let w = [0.3f32, 0.6, 0.9];
        let inputs = agent.inputs(&batch, &w, vec![0.1, 0.2, -0.3], vec![0.3, 0.4, 0.5]).expect("inputs");
        let mut work = Workspace::default();
        let stats = agent.nets().critic_pass(&inputs.rows(0..3, 2, 1), &mut work).expect("manual");

        // Q̂_c by hand from the two target members: the larger, held at ≥ 0, which both members
        // fit; or on their own targets each member's own.
        let next = concat_rows(3, &[(&batch.next_obs, 2), (&work.samples.head_next.action, 1), (&w, 1)]);
        let pair_target = agent.critic_target.members(COST_CRITIC, 2).expect("pair");
        let target = plain_forward(&pair_target, &matrix(next, 3, 4).expect("x"));
        let (t1, t2) = (values(&member(&target, 0).expect("first")), values(&member(&target, 1).expect("second")));
        assert!(t1.iter().zip(&t2).all(|(a, b)| (a - b).abs() > 1e-4), "the members start apart");
        let y = |q: &dyn Fn(usize) -> f32| -> Vec<f32> {
            (0..3).map(|r| (batch.cost[r] + 0.99 * (1.0 - batch.terminated[r]) * q(r)).max(0.0)).collect()
        };
        let (y1, y2) = match cost_pair_target {
            CostPairTarget::Max => (y(&|r| t1[r].max(t2[r])), y(&|r| t1[r].max(t2[r]))),
            CostPairTarget::Own => (y(&|r| t1[r]), y(&|r| t2[r])),
        };
        let stacked = [work.samples.q_hat.as_slice(), &work.samples.q_hat, &y1, &y2].concat();
        let all = Tensor::from_vec(stacked, (4, 3, 1), &Device::Cpu).expect("targets");

        let critic = agent.critic.tracked();
        let q = critic.forward(&matrix(inputs.x_q.clone(), 3, 4).expect("x")).expect("q");
        let bellman = ((&q - &all).expect("d").sqr().expect("s").sum_all().expect("s") * (0.5 / 3.0)).expect("b");
        let x_q_pi = concat_rows(3, &[(&batch.obs, 2), (&work.samples.head.action, 1), (&w, 1)]);
        let pair = critic.members(COST_CRITIC, 2).expect("pair");
        let at_pi = pair.forward(&matrix(x_q_pi, 3, 4).expect("x")).expect("pi");
        let at_replay = pair.forward(&matrix(inputs.x_q.clone(), 3, 4).expect("x")).expect("replay");
        // Each member carries eq. 32's term at β = 0.7: the sum of the two members' means.
        let term = ((at_replay.mean_all().expect("m") - at_pi.mean_all().expect("m")).expect("c") * (2.0 * 0.7))
            .expect("term");
        let grads = (&bellman + term).expect("loss").backward().expect("backward");
        assert_critic_gradients_match(&agent, &inputs, &grads, &work.critic.grads);
        // The reported Q_c is the pair as read: each row's larger member.
        let (q1, q2) = (values(&member(&at_replay, 0).expect("1")), values(&member(&at_replay, 1).expect("2")));
        let read = q1.iter().zip(&q2).map(|(a, b)| a.max(*b)).sum::<f32>() / 3.0;
        assert!((stats.qc_mean - read).abs() < 1e-5, "{} vs {read}", stats.qc_mean);
    }

    #[test]
    fn a_pessimistic_pair_s_actor_reads_its_larger_member() {
        let agent = pair_agent(CostPairTarget::Max);
        let batch = small_batch();
        let w = [0.1f32, 0.5, 0.9];
        let eps = vec![0.4f32, -1.2, 0.8];
        let inputs = agent.inputs(&batch, &w, eps.clone(), vec![0.2, -0.1, 0.3]).expect("inputs");
        let (mut work, nets, rows) = (Workspace::default(), agent.nets(), inputs.rows(0..3, 2, 1));
        nets.draw(&rows, &mut work.samples).expect("pi");
        let alpha = 0.3;
        let loss_manual = nets.actor_gradients(&rows, alpha, &work.samples, &mut work.actor).expect("manual");

        let (pi, q) = autograd_actor_terms(&agent, &inputs, &batch, &w, eps.clone(), critic_members(2));
        let q_min = member(&q, 0).expect("q1").minimum(&member(&q, 1).expect("q2")).expect("min");
        let (c1, c2) = (member(&q, COST_CRITIC).expect("c1"), member(&q, COST_CRITIC + 1).expect("c2"));
        assert!(values(&c1).iter().zip(values(&c2)).all(|(a, b)| (a - b).abs() > 1e-4), "the members differ");
        let q_c = c1.maximum(&c2).expect("max");
        let loss = per_row_loss(&pi, &q_min, &q_c, &w, alpha);
        assert_policy_gradients_match(&agent, &inputs, alpha, &loss, loss_manual, &work.actor.grads);

        // The same agent with its two cost members swapped: the pair reads the same, so the
        // actor's loss and gradients do not move (reading one member alone, they would).
        let swapped = pair_agent(CostPairTarget::Max);
        for var in params(&swapped.critic) {
            let t = var.as_tensor();
            let parts = [t.narrow(0, 0, 2), t.narrow(0, 3, 1), t.narrow(0, 2, 1)];
            let parts: Vec<Tensor> = parts.into_iter().map(|p| p.expect("narrow")).collect();
            var.set(&Tensor::cat(&parts, 0).expect("cat")).expect("set");
        }
        let (mut other, nets, x) = (Workspace::default(), swapped.nets(), inputs.rows(0..3, 2, 1));
        nets.draw(&x, &mut other.samples).expect("pi");
        let loss_swapped = nets.actor_gradients(&x, alpha, &other.samples, &mut other.actor).expect("swapped");
        assert!((loss_swapped - loss_manual).abs() < 1e-6, "{loss_swapped} vs {loss_manual}");
        for (a, b) in work.actor.grads.slices().into_iter().zip(other.actor.grads.slices()) {
            assert_close(a, b, 1e-6);
        }
    }
}
