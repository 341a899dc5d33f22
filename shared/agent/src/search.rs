//! Searching the dual variable after training (paper §IV-D): given a budget d, find λ* with
//! Ĵ_c(λ*) ≈ d, where Ĵ_c(λ) is the cost critic's estimate of the expected discounted cost
//! return of π(·|s,λ) (eq. 27).
//!
//! Corollary 4.1 says J_c(λ) decreases in λ, but a learned Q_c is only approximately monotone,
//! so [`search`] first brackets on a coarse grid with a rule that tolerates small bumps, then
//! bisects inside the bracket. Users state budgets as undiscounted per-episode cost sums;
//! [`BudgetConversion`] moves them to Q_c's discounted scale and back.
//!
//! Two estimators of Ĵ_c feed the search: the "replay" method averages Q_c over a fixed state
//! sample saved with the checkpoint ([`replay_j_c`]), the "latest" method over a window of the
//! states seen most recently while acting, re-searching every k steps and smoothing the λ it
//! hands out with an [`Ema`] ([`LatestSearch`]).

use std::borrow::Cow;
use std::convert::Infallible;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::AgentError;
use crate::policy::{ActMode, CostModel};
use crate::prior::{lambda_of_w, w_of_lambda};
use crate::values::invalid;
pub use crate::values::{Ema, InvalidValue};

/// Errors of the λ search; `E` is the error of a fallible Ĵ_c estimator.
#[derive(Debug, thiserror::Error)]
pub enum SearchError<E = Infallible> {
    /// An option, the budget or a conversion parameter is out of range.
    #[error(transparent)]
    Value(#[from] InvalidValue),
    /// The estimator returned a non-finite Ĵ_c.
    #[error("Ĵ_c({lambda}) is not finite: {value}")]
    NonFinite {
        /// The λ evaluated.
        lambda: f64,
        /// What the estimator returned.
        value: f64,
    },
    /// The estimator itself failed.
    #[error("estimating Ĵ_c failed: {0}")]
    Estimate(#[source] E),
}

// ---------------------------------------------------------------------------------------------
// Budget conversion
// ---------------------------------------------------------------------------------------------

/// How a per-episode cost sum maps to the discounted scale of Q_c. Both spread the episode's
/// cost evenly, `d/T` per step; they differ in which discounted sum they take of it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BudgetScale {
    /// `d_disc = (d/T) / (1−γ)`: the per-step rate's infinite discounted sum. This is what the
    /// learned Q_c measures: it bootstraps through time-limit truncation, so from any state it
    /// estimates Σ_k γ^k c_{t+k} without a horizon cut, and both estimators average it over
    /// states from all through an episode, not only over initial states.
    #[default]
    Stationary,
    /// `d_disc = (d/T)·(1−γ^T) / (1−γ)`: the discounted sum from t = 0 of an episode cut at T,
    /// for a Q_c that stops at the horizon, evaluated at initial states.
    FromStart,
}

/// Converts per-episode (undiscounted) cost budgets to Q_c's discounted scale and back.
///
/// With γ = 0.99 and T = 1000 the two [`BudgetScale`]s differ by γ^T ≈ 4·10⁻⁵, relatively;
/// they matter only for short horizons.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BudgetConversion {
    gamma: f64,
    horizon: u32,
    scale: BudgetScale,
}

impl BudgetConversion {
    /// A conversion for discount `gamma` ∈ (0, 1) and episodes of `horizon` ≥ 1 steps.
    ///
    /// # Errors
    /// [`InvalidValue`] naming `gamma` or `horizon`.
    pub fn new(gamma: f64, horizon: u32, scale: BudgetScale) -> Result<Self, InvalidValue> {
        if !(gamma > 0.0 && gamma < 1.0) {
            return invalid("gamma", format!("must be in (0, 1), got {gamma}"));
        }
        if horizon == 0 {
            return invalid("horizon", "must be at least 1 step".into());
        }
        Ok(Self { gamma, horizon, scale })
    }

    /// `d_disc / d`: the factor from an episode cost sum to the discounted scale.
    pub fn factor(&self) -> f64 {
        let per_step = 1.0 / (f64::from(self.horizon) * (1.0 - self.gamma));
        match self.scale {
            BudgetScale::Stationary => per_step,
            BudgetScale::FromStart => per_step * (1.0 - self.gamma.powf(f64::from(self.horizon))),
        }
    }

    /// A per-episode cost sum `d` on the discounted scale of Q_c.
    pub fn to_discounted(&self, episode_cost: f64) -> f64 {
        episode_cost * self.factor()
    }

    /// The inverse of [`Self::to_discounted`]: a Q_c-scale value as a per-episode cost sum.
    pub fn to_episode(&self, discounted_cost: f64) -> f64 {
        discounted_cost / self.factor()
    }
}

// ---------------------------------------------------------------------------------------------
// Search
// ---------------------------------------------------------------------------------------------

/// Options of [`search`]. λ is gridded and bisected in `w = λ/(1+λ)`: the feature the networks
/// see and the default prior is uniform in, so grid points are spread evenly over what the
/// policy was trained on, and densest in λ near 0, where Ĵ_c moves fastest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchOptions {
    /// Upper end of the searched range (the prior's λ_max).
    pub lambda_max: f64,
    /// Points of the coarse grid, both ends included (≥ 2).
    pub grid_points: usize,
    /// Relative rise over the budget that a grid point above the bracket may show and still be
    /// taken for noise: bumps up to `d·(1 + bump_tolerance)` at larger λ are tolerated.
    pub bump_tolerance: f64,
    /// Bisection stops once the bracket is this narrow in w.
    pub w_tolerance: f64,
    /// Bisection stops once `d − Ĵ_c ≤ j_tolerance·d` at the feasible end.
    pub j_tolerance: f64,
    /// Bisection stops after this many evaluations.
    pub max_bisections: usize,
}

impl Default for SearchOptions {
    fn default() -> Self {
        Self {
            lambda_max: 20.0,
            grid_points: 12,
            bump_tolerance: 0.05,
            w_tolerance: 1e-4,
            j_tolerance: 1e-3,
            max_bisections: 40,
        }
    }
}

impl SearchOptions {
    /// Checks every option's range.
    ///
    /// # Errors
    /// [`InvalidValue`] for the first bad field.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        if !(self.lambda_max.is_finite() && self.lambda_max > 0.0) {
            return invalid("lambda_max", format!("must be finite and > 0, got {}", self.lambda_max));
        }
        if self.grid_points < 2 {
            return invalid("grid_points", format!("must be at least 2, got {}", self.grid_points));
        }
        for (field, v) in [
            ("bump_tolerance", self.bump_tolerance),
            ("w_tolerance", self.w_tolerance),
            ("j_tolerance", self.j_tolerance),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return invalid(field, format!("must be finite and ≥ 0, got {v}"));
            }
        }
        Ok(())
    }

    /// The coarse grid in λ, from 0 to λ_max, evenly spaced in w.
    pub fn grid(&self) -> Vec<f64> {
        let w_max = w_of_lambda(self.lambda_max);
        let last = self.grid_points.saturating_sub(1).max(1);
        // The last point is λ_max itself, not lambda_of_w(w_max), which rounding may move.
        (0..self.grid_points)
            .map(|i| if i == last { self.lambda_max } else { lambda_of_w(w_max * i as f64 / last as f64) })
            .collect()
    }
}

/// One evaluation of the estimator, for logs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// The λ evaluated.
    pub lambda: f64,
    /// Ĵ_c(λ) on the discounted scale.
    pub j_c: f64,
}

/// What the search found; Ĵ_c values are on the discounted scale of the budget it was given.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "kebab-case")]
pub enum SearchOutcome {
    /// λ* in (0, λ_max] with Ĵ_c(λ*) ≤ d, within the tolerances of the crossing.
    Feasible {
        /// λ*.
        lambda: f64,
        /// Ĵ_c(λ*).
        j_c: f64,
    },
    /// Even λ_max is over the budget: use λ_max, and know the budget will likely be exceeded.
    Infeasible {
        /// The λ to use: λ_max.
        lambda_max: f64,
        /// Ĵ_c(λ_max), above d.
        j_c: f64,
    },
    /// λ = 0 (reward only) is already under the budget.
    Slack {
        /// Ĵ_c(0), at most d.
        j_c: f64,
    },
}

/// Which of the three outcomes a search had, without its figures: what reports and plots say.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SearchStatus {
    /// λ* meets the budget.
    Feasible,
    /// Even λ_max is over the budget.
    Infeasible,
    /// λ = 0 is already under the budget.
    Slack,
}

impl SearchStatus {
    /// The lowercase name reports use (`feasible`, `infeasible`, `slack`).
    pub fn label(self) -> &'static str {
        match self {
            Self::Feasible => "feasible",
            Self::Infeasible => "infeasible",
            Self::Slack => "slack",
        }
    }
}

impl std::fmt::Display for SearchStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.label())
    }
}

impl SearchOutcome {
    /// Which outcome this is.
    pub fn status(&self) -> SearchStatus {
        match self {
            Self::Feasible { .. } => SearchStatus::Feasible,
            Self::Infeasible { .. } => SearchStatus::Infeasible,
            Self::Slack { .. } => SearchStatus::Slack,
        }
    }

    /// The λ to act with: λ*, λ_max or 0.
    pub fn lambda(&self) -> f64 {
        match *self {
            Self::Feasible { lambda, .. } => lambda,
            Self::Infeasible { lambda_max, .. } => lambda_max,
            Self::Slack { .. } => 0.0,
        }
    }

    /// Ĵ_c at [`Self::lambda`].
    pub fn j_c(&self) -> f64 {
        match *self {
            Self::Feasible { j_c, .. } | Self::Infeasible { j_c, .. } | Self::Slack { j_c } => j_c,
        }
    }
}

/// The outcome of a search with the budget and every evaluation made, in order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SearchReport {
    /// The budget searched for, on the discounted scale.
    pub budget: f64,
    /// What was found.
    pub outcome: SearchOutcome,
    /// Every (λ, Ĵ_c) evaluated: the grid first, then the bisection.
    pub evaluations: Vec<Evaluation>,
}

/// Searches λ ∈ [0, λ_max] for Ĵ_c(λ) = `budget` (discounted scale) with an infallible
/// estimator. See [`try_search`] for the rule.
///
/// # Errors
/// [`SearchError::Value`] for bad options or budget, [`SearchError::NonFinite`] where the
/// estimator returns NaN or ±∞.
pub fn search(
    mut j_c: impl FnMut(f64) -> f64,
    budget: f64,
    options: &SearchOptions,
) -> Result<SearchReport, SearchError> {
    try_search(|lambda| Ok::<_, Infallible>(j_c(lambda)), budget, options)
}

/// Searches λ ∈ [0, λ_max] for Ĵ_c(λ) = `budget` (discounted scale).
///
/// The rule: evaluate Ĵ_c on the grid of [`SearchOptions::grid`]; take the smallest grid λ_i
/// with Ĵ_c(λ_i) ≤ d such that no larger grid λ rises above `d·(1 + bump_tolerance)`. This is
/// the smallest λ from which the whole rest of the grid keeps to the budget up to noise, so a
/// dip under d followed by a real rise above it is not trusted (safety first), while small
/// bumps are. If λ_0 = 0 qualifies the budget is [`SearchOutcome::Slack`]; if no point does,
/// [`SearchOutcome::Infeasible`]. Otherwise Ĵ_c(λ_{i−1}) > d ≥ Ĵ_c(λ_i) brackets a crossing, and
/// bisection in w keeps that invariant until the bracket or the gap to d is within tolerance.
/// The λ returned is the bracket's feasible end, so its Ĵ_c is never above d.
///
/// # Errors
/// [`SearchError::Value`] for bad options or budget, [`SearchError::NonFinite`] where the
/// estimator returns NaN or ±∞, [`SearchError::Estimate`] where it fails.
pub fn try_search<E>(
    mut j_c: impl FnMut(f64) -> Result<f64, E>,
    budget: f64,
    options: &SearchOptions,
) -> Result<SearchReport, SearchError<E>> {
    options.validate()?;
    if !(budget.is_finite() && budget >= 0.0) {
        return Err(InvalidValue { field: "budget", reason: format!("must be finite and ≥ 0, got {budget}") }.into());
    }
    let mut evaluations = Vec::new();
    let mut eval = |lambda: f64| -> Result<f64, SearchError<E>> {
        let value = j_c(lambda).map_err(SearchError::Estimate)?;
        if !value.is_finite() {
            return Err(SearchError::NonFinite { lambda, value });
        }
        evaluations.push(Evaluation { lambda, j_c: value });
        Ok(value)
    };

    let grid = options.grid();
    let mut values = Vec::with_capacity(grid.len());
    for &lambda in &grid {
        values.push(eval(lambda)?);
    }
    let outcome = match pick_bracket(&values, budget, options.bump_tolerance) {
        None => SearchOutcome::Infeasible { lambda_max: options.lambda_max, j_c: values[values.len() - 1] },
        Some(0) => SearchOutcome::Slack { j_c: values[0] },
        Some(i) => {
            let (mut lo, mut hi, mut j_hi) = (w_of_lambda(grid[i - 1]), w_of_lambda(grid[i]), values[i]);
            let mut lambda_hi = grid[i];
            for _ in 0..options.max_bisections {
                if hi - lo <= options.w_tolerance || budget - j_hi <= options.j_tolerance * budget {
                    break;
                }
                let mid = 0.5 * (lo + hi);
                let lambda = lambda_of_w(mid);
                let j = eval(lambda)?;
                if j <= budget {
                    (hi, j_hi, lambda_hi) = (mid, j, lambda);
                } else {
                    lo = mid;
                }
            }
            SearchOutcome::Feasible { lambda: lambda_hi, j_c: j_hi }
        }
    };
    Ok(SearchReport { budget, outcome, evaluations })
}

/// The index of the smallest grid point with `values[i] ≤ budget` and every later value at most
/// `budget·(1 + bump)`; `None` when there is none.
fn pick_bracket(values: &[f64], budget: f64, bump: f64) -> Option<usize> {
    let ceiling = budget * (1.0 + bump);
    let mut best = None;
    for (i, &v) in values.iter().enumerate().rev() {
        if v > ceiling {
            break;
        }
        if v <= budget {
            best = Some(i);
        }
    }
    best
}

// ---------------------------------------------------------------------------------------------
// Estimators
// ---------------------------------------------------------------------------------------------

/// Rows per forward pass of [`replay_j_c`], to bound memory on large state samples.
const CHUNK_ROWS: usize = 4096;

/// Ĵ_c(λ) for the "replay" method: the mean over `states` (`[N, obs_dim]`, e.g. the sample
/// stored with a checkpoint) of `Q_c(s, a, λ)` with `a = tanh(μ(s, λ))`, the policy's
/// deterministic action.
///
/// Deterministic rather than sampled actions (eq. 27 has a ∼ π): evaluation acts
/// deterministically, so this estimates the cost of the policy that will be run, and it makes
/// Ĵ_c a noise-free function of λ, which bisection needs.
///
/// # Errors
/// [`AgentError::Dimension`] when `states` is empty or not a whole number of rows, tensor errors.
pub fn replay_j_c(model: &CostModel, states: &[f32], lambda: f64) -> Result<f64, AgentError> {
    let (obs_dim, act_dim) = (model.policy().obs_dim(), model.policy().act_dim());
    if states.is_empty() || !states.len().is_multiple_of(obs_dim) {
        let got = if states.is_empty() { 0 } else { states.len() % obs_dim };
        return Err(AgentError::Dimension { what: "states (rows of obs_dim)", expected: obs_dim, got });
    }
    let w = w_of_lambda(lambda) as f32;
    // Unused by deterministic acting, which takes no noise.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (mut sum, mut rows) = (0.0_f64, 0_usize);
    let mut x_q = Vec::new();
    for chunk in states.chunks(CHUNK_ROWS * obs_dim) {
        let n = chunk.len() / obs_dim;
        let actions = model.policy().act(chunk, &vec![w; n], ActMode::Deterministic, &mut rng)?;
        x_q.clear();
        for (s, a) in chunk.chunks_exact(obs_dim).zip(actions.chunks_exact(act_dim)) {
            x_q.extend_from_slice(s);
            x_q.extend_from_slice(a);
            x_q.push(w);
        }
        sum += model.cost_values(&x_q)?.iter().map(|&q| f64::from(q)).sum::<f64>();
        rows += n;
    }
    Ok(sum / rows as f64)
}

/// Of the state sample's rows with a known acting λ, the share [`states_near`] keeps per query.
pub const NEAR_SHARE: usize = 4;
/// The fewest rows [`states_near`] keeps (all of them when fewer are known).
pub const NEAR_MIN: usize = 256;

/// The states of `states` (`[n, obs_dim]`) acted nearest to `lambda`, in w = λ/(1+λ): a quarter
/// ([`NEAR_SHARE`]) of the rows whose acting λ (`lambdas`, one per row, negative where unknown)
/// is known, at least [`NEAR_MIN`], in their stored order. Without any known λ (a checkpoint
/// from before states carried theirs), every state.
///
/// Why: the states a policy visits depend on its λ (the careful ones keep away from hazards), and
/// a replay filled under the prior mixes them all. Ĵ_c averaged over the mixture flattens the
/// frontier, under-predicting λ = 0 and over-predicting λ_max; averaged over the states of
/// episodes acted near λ, it estimates J_c(λ) on that policy's own state distribution.
pub fn states_near<'s>(states: &'s [f32], lambdas: Option<&[f32]>, obs_dim: usize, lambda: f64) -> Cow<'s, [f32]> {
    let Some(lambdas) = lambdas else { return Cow::Borrowed(states) };
    let w = w_of_lambda(lambda);
    let mut known: Vec<(f64, usize)> = lambdas
        .iter()
        .enumerate()
        .filter(|&(i, &l)| l >= 0.0 && (i + 1) * obs_dim <= states.len())
        .map(|(i, &l)| ((w_of_lambda(f64::from(l)) - w).abs(), i))
        .collect();
    if known.is_empty() {
        return Cow::Borrowed(states);
    }
    let keep = (known.len() / NEAR_SHARE).max(NEAR_MIN).min(known.len());
    known.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut rows: Vec<usize> = known[..keep].iter().map(|&(_, i)| i).collect();
    rows.sort_unstable();
    Cow::Owned(rows.iter().flat_map(|&i| states[i * obs_dim..(i + 1) * obs_dim].iter().copied()).collect())
}

/// Ĵ_c(λ) for the "replay" method from a checkpoint's state sample: [`replay_j_c`] over the
/// sample's states acted nearest to λ ([`states_near`]).
///
/// # Errors
/// As [`replay_j_c`].
pub fn sample_j_c(model: &CostModel, sample: &crate::checkpoint::StateSample, lambda: f64) -> Result<f64, AgentError> {
    replay_j_c(model, &states_near(&sample.states, sample.lambdas.as_deref(), model.obs_dim(), lambda), lambda)
}

/// Settings of the "latest" method ([`LatestSearch`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LatestConfig {
    /// Latest states kept for Ĵ_c (default one PointGoal episode).
    pub window: usize,
    /// Re-search every this many steps.
    pub every: u64,
    /// EMA weight β ∈ (0, 1] of each newly searched λ.
    pub ema: f64,
    /// The search itself.
    pub search: SearchOptions,
}

impl Default for LatestConfig {
    fn default() -> Self {
        Self { window: 1000, every: 100, ema: 0.2, search: SearchOptions::default() }
    }
}

impl LatestConfig {
    /// Checks every field's range.
    ///
    /// # Errors
    /// [`InvalidValue`] for the first bad field.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        if self.window == 0 {
            return invalid("window", "must hold at least 1 state".into());
        }
        if self.every == 0 {
            return invalid("every", "must be at least 1 step".into());
        }
        Ema::new(self.ema, "ema")?;
        self.search.validate()
    }
}

/// The "latest" method (paper §IV-D): while acting, keep the latest states, re-search λ on them
/// every `every` steps, and hand out the EMA of the searched λ, since λ would otherwise jump
/// from search to search.
///
/// The first search runs at the first step, on the initial states: eq. 27's s ∼ ρ_0 of the
/// environment actually being acted in. The window is a ring; Ĵ_c is a mean, so the order of its
/// rows does not matter.
#[derive(Clone, Debug)]
pub struct LatestSearch {
    config: LatestConfig,
    obs_dim: usize,
    budget: f64,
    states: Vec<f32>,
    next_row: usize,
    steps: u64,
    ema: Ema,
    last: Option<SearchReport>,
}

impl LatestSearch {
    /// A searcher for observations of `obs_dim` values and a budget on the discounted scale.
    ///
    /// # Errors
    /// [`InvalidValue`] for a bad config field, `obs_dim` or `budget`.
    pub fn new(config: LatestConfig, obs_dim: usize, budget: f64) -> Result<Self, InvalidValue> {
        config.validate()?;
        if obs_dim == 0 {
            return invalid("obs_dim", "must be at least 1".into());
        }
        if !(budget.is_finite() && budget >= 0.0) {
            return invalid("budget", format!("must be finite and ≥ 0, got {budget}"));
        }
        let ema = Ema::new(config.ema, "ema")?;
        let states = Vec::with_capacity(config.window * obs_dim);
        Ok(Self { config, obs_dim, budget, states, next_row: 0, steps: 0, ema, last: None })
    }

    /// Records one step's observations (`[N, obs_dim]`, one row per env stepped together) and,
    /// every `every` steps, re-searches with `j_c(states, λ)` over the window. Returns the λ to
    /// act with.
    ///
    /// # Errors
    /// [`SearchError::Value`] for observations that are not whole rows, and the search's errors.
    pub fn observe<E>(
        &mut self,
        obs: &[f32],
        mut j_c: impl FnMut(&[f32], f64) -> Result<f64, E>,
    ) -> Result<f64, SearchError<E>> {
        if obs.is_empty() || !obs.len().is_multiple_of(self.obs_dim) {
            let reason = format!("{} values are not whole rows of {}", obs.len(), self.obs_dim);
            return Err(InvalidValue { field: "obs", reason }.into());
        }
        for row in obs.chunks_exact(self.obs_dim) {
            self.push(row);
        }
        let due = self.steps.is_multiple_of(self.config.every);
        self.steps += 1;
        if due {
            let states = &self.states;
            let report = try_search(|lambda| j_c(states, lambda), self.budget, &self.config.search)?;
            self.ema.update(report.outcome.lambda());
            self.last = Some(report);
        }
        Ok(self.lambda())
    }

    fn push(&mut self, row: &[f32]) {
        let capacity = self.config.window;
        if self.states.len() < capacity * self.obs_dim {
            self.states.extend_from_slice(row);
        } else {
            let start = self.next_row * self.obs_dim;
            self.states[start..start + self.obs_dim].copy_from_slice(row);
        }
        self.next_row = (self.next_row + 1) % capacity;
    }

    /// The smoothed λ in use (0 before the first step).
    pub fn lambda(&self) -> f64 {
        self.ema.value().unwrap_or(0.0)
    }

    /// The latest search's report (`None` before the first step).
    pub fn last_report(&self) -> Option<&SearchReport> {
        self.last.as_ref()
    }

    /// The states in the window (`[n, obs_dim]`, ring order).
    pub fn states(&self) -> &[f32] {
        &self.states
    }

    /// Steps observed so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }
}

#[cfg(test)]
mod tests;
