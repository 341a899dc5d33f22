//! `dvac-eval calibration`: how well the critics predict what follows.
//!
//! The λ searches (§IV-D) trust Ĵ_c, the mean of Q_c(s, π(s, λ), λ) over some states. When a
//! searched λ misses its budget, the miss has two possible sources: Q_c is wrong at the states
//! the policy visits (the critic's bias), or the states averaged over are not the ones the
//! policy visits (the replay sample's shift). This tool separates them. Per λ it runs episodes
//! with the policy, records Q_c at every visited state and action, and computes the discounted
//! cost that actually followed, `G_t = Σ_k γ^k c_{t+k}`; it also reports the replay search's
//! own estimate over the checkpoint's state sample and the measured episode cost sum.
//!
//! A truncated episode cuts `G_t` short, so only the steps at least [`TAIL_WEIGHT`]'s horizon
//! from the episode's end count (γ^k ≤ 0.01 there: the missing tail is under 1 % of a constant
//! cost's value). A terminated episode's `G_t` is exact, and every step counts. Both figures are
//! averaged over the same states, so their gap is the critic's bias alone. The bins sort those
//! states by Q_c and set each bin's mean prediction beside its mean `G_t`: where the bias lives.
//!
//! The twins are checked the same way, over the same states: their value min(Q₁, Q₂) (what the
//! actor loss reads) beside the soft return that followed, what their targets (eq. 30) add up
//! to, `Σ_k γ^k (r̂_{t+k} + γ·b_{t+k+1})` with r̂ the twins' reward (`reward_scale`·r, or the
//! Lagrangian R̂_λ) and `b = −α·log π(ã|s, λ)` the entropy bonus of one fresh draw ã at each
//! visited state, as their targets draw it. A twin that over-values the actions the policy takes
//! at some λ pulls the actor toward them there.

use std::path::PathBuf;
use std::time::Instant;

use dvac_agent::checkpoint::{self, StateSample};
use dvac_agent::collect::{Acting, Collector, quotas};
use dvac_agent::{ActMode, BudgetConversion, BudgetScale, LambdaPrior, w_of_lambda};
use dvac_core::VecEnv;
use rand::SeedableRng;
use serde::Serialize;

use crate::frontier::{EvalActions, EvalConfig, EvalError, Plan, plan};

/// `G_t` counts only where the discount of the missing tail, γ^k, is at most this.
pub const TAIL_WEIGHT: f64 = 0.01;
/// The summary (the same object as the last stdout line).
pub const CALIBRATION_JSON: &str = "calibration.json";

/// Steps k from a truncated episode's end below which `G_t` is not counted: the least k with
/// γ^k ≤ [`TAIL_WEIGHT`].
pub fn tail_steps(gamma: f64) -> usize {
    // γ ∈ (0, 1) is checked with the checkpoint's config; ln γ < 0.
    (TAIL_WEIGHT.ln() / gamma.ln()).ceil().max(0.0) as usize
}

/// `G_t = c_t + γ·G_{t+1}` for every step of one episode's costs, with nothing after its end.
pub fn discounted_returns(costs: &[f64], gamma: f64) -> Vec<f64> {
    let mut out = vec![0.0; costs.len()];
    let mut next = 0.0;
    for (t, &c) in costs.iter().enumerate().rev() {
        next = c + gamma * next;
        out[t] = next;
    }
    out
}

/// States sorted by their prediction, one equal-count slice of them.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Bin {
    /// States in the bin.
    pub states: usize,
    /// Mean Q_c over them (the discounted scale).
    pub predicted: f64,
    /// Mean `G_t` over them.
    pub realized: f64,
}

/// One λ's calibration. Cost sums are per episode; `*_discounted` are on Q_c's scale.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LambdaCalibration {
    /// λ.
    pub lambda: f64,
    /// Episodes run.
    pub episodes: usize,
    /// The measured cost sum per episode (mean over the episodes).
    pub cost_sum: f64,
    /// The replay search's Ĵ_c at λ over the checkpoint's state sample, as a cost sum (absent
    /// without a state sample).
    pub replay_predicted_cost_sum: Option<f64>,
    /// Mean Q_c over the visited states counted, as a cost sum.
    pub predicted_cost_sum: f64,
    /// Mean `G_t` over the same states, as a cost sum.
    pub realized_cost_sum: f64,
    /// Mean Q_c over the visited states counted.
    pub predicted_discounted: f64,
    /// Mean `G_t` over them.
    pub realized_discounted: f64,
    /// States counted.
    pub states: usize,
    /// The states in `bins` equal-count bins by Q_c, lowest first.
    pub bins: Vec<Bin>,
    /// The measured reward sum per episode (mean over the episodes).
    pub reward_sum: f64,
    /// Mean min(Q₁, Q₂) of the twins over the same states (their discounted scale).
    pub twin_predicted_discounted: f64,
    /// Mean soft return that followed them, what the twins fit.
    pub twin_realized_discounted: f64,
    /// The entropy bonuses' share of `twin_realized_discounted`.
    pub twin_entropy_discounted: f64,
    /// Mean distance ‖tanh μ(s, λ) − tanh μ(s, 0)‖ between the mean actions at this λ and at
    /// λ = 0 over the same states: how far λ moves the policy where it goes.
    pub action_shift: f64,
}

/// What `dvac-eval calibration` reports.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationReport {
    /// Always `"done"`.
    pub calibration: &'static str,
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// Updates it was trained for.
    pub updates: u64,
    /// Env steps it was trained on, where the manifest counts them.
    pub trained_env_steps: Option<u64>,
    /// The task's registry name.
    pub task: String,
    /// Episode length.
    pub horizon: u32,
    /// The critic's discount.
    pub gamma: f64,
    /// Steps at a truncated episode's end left out of `G_t`.
    pub tail_steps: usize,
    /// How episodes acted.
    pub actions: EvalActions,
    /// Seed of the episode layouts.
    pub seed: u64,
    /// Parallel envs per λ.
    pub envs: usize,
    /// Per λ, in the order run.
    pub rows: Vec<LambdaCalibration>,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Where this report was written.
    pub json: PathBuf,
}

/// Runs `config.episodes` episodes at each λ of `config` (its list, or its grid over the
/// checkpoint's prior), `bins` bins per λ, and writes [`CALIBRATION_JSON`] to `config.out_dir`.
/// The baselines, the training log and the budget of `config` are not used.
///
/// # Errors
/// [`EvalError::Invalid`] for bad inputs (before any episode: a horizon within the tail too),
/// a checkpoint that is missing,
/// unreadable, has no cost critic or does not fit the task, env or policy failures, unwritable
/// outputs.
pub fn run(config: &EvalConfig, bins: usize) -> Result<CalibrationReport, EvalError> {
    if bins == 0 {
        return Err(EvalError::Invalid { flag: "--bins", reason: "must be at least 1".into() });
    }
    let plan = plan(&EvalConfig { budget: None, ..config.clone() })?;
    if plan.manifest.config.algorithm.traits().trust_region() {
        let reason = format!("{} has no cost critic to calibrate", plan.manifest.config.algorithm.name());
        return Err(EvalError::Invalid { flag: "--checkpoint", reason });
    }
    let spec = plan.task.spec();
    let gamma = plan.manifest.config.gamma;
    let tail = tail_steps(gamma);
    if spec.horizon as usize <= tail {
        let reason = format!("episodes of {} steps leave no step {tail} from their end to count", spec.horizon);
        return Err(EvalError::Invalid { flag: "--horizon", reason });
    }
    std::fs::create_dir_all(&config.out_dir)
        .map_err(|source| EvalError::Io { path: config.out_dir.clone(), source })?;
    let start = Instant::now();
    let conversion = BudgetConversion::new(gamma, spec.horizon, BudgetScale::Stationary)
        .map_err(|e| EvalError::Invalid { flag: "--horizon", reason: e.to_string() })?;
    // Without a state sample (a hand-made checkpoint) the replay column is left empty.
    let sample = checkpoint::load_states(&plan.dir, plan.model.obs_dim()).ok();
    let mut rows = Vec::with_capacity(plan.lambdas.len());
    for &lambda in &plan.lambdas {
        let row = calibrate(&plan, config, lambda, bins, &conversion, sample.as_ref())?;
        tracing::info!(
            lambda,
            measured = row.cost_sum,
            predicted = row.predicted_cost_sum,
            realized = row.realized_cost_sum,
            replay = row.replay_predicted_cost_sum,
            twins = row.twin_predicted_discounted,
            twins_realized = row.twin_realized_discounted,
            "λ calibrated."
        );
        rows.push(row);
    }
    let json = config.out_dir.join(CALIBRATION_JSON);
    let report = CalibrationReport {
        calibration: "done",
        checkpoint: plan.dir.clone(),
        updates: plan.manifest.updates,
        trained_env_steps: plan.manifest.counters.get("env_steps").copied(),
        task: spec.task.clone(),
        horizon: spec.horizon,
        gamma,
        tail_steps: tail,
        actions: config.actions,
        seed: config.seed,
        envs: plan.envs,
        rows,
        seconds: start.elapsed().as_secs_f64(),
        json: json.clone(),
    };
    let text =
        serde_json::to_string_pretty(&report).map_err(|e| EvalError::Io { path: json.clone(), source: e.into() })?;
    std::fs::write(&json, text + "\n").map_err(|source| EvalError::Io { path: json.clone(), source })?;
    Ok(report)
}

/// One env's running episode, per step so far: Q_c and the cost; the twins' value, their
/// reward r̂, the entropy bonus b at the state, and the mean action's shift from λ = 0.
#[derive(Default)]
struct Running {
    predicted: Vec<f64>,
    costs: Vec<f64>,
    twins: Vec<f64>,
    r_hat: Vec<f64>,
    bonus: Vec<f64>,
    shift: Vec<f64>,
}

/// The soft return of each step of one episode, `G_t = r̂_t + γ·(b_{t+1} + G_{t+1})`, and its
/// entropy part `H_t = γ·(b_{t+1} + H_{t+1})`, with nothing after its last step.
pub fn soft_returns(r_hat: &[f64], bonus: &[f64], gamma: f64) -> (Vec<f64>, Vec<f64>) {
    let n = r_hat.len();
    let (mut g, mut h) = (vec![0.0; n], vec![0.0; n]);
    for t in (0..n).rev() {
        let (next_g, next_h, next_b) = if t + 1 < n { (g[t + 1], h[t + 1], bonus[t + 1]) } else { (0.0, 0.0, 0.0) };
        h[t] = gamma * (next_b + next_h);
        g[t] = r_hat[t] + gamma * (next_b + next_g);
    }
    (g, h)
}

/// The episodes of one λ, stepped in `plan.envs` envs on the layouts of `config.seed` (those
/// `dvac-eval frontier` evaluates), with Q_c of every acted row.
fn calibrate(
    plan: &Plan,
    config: &EvalConfig,
    lambda: f64,
    bins: usize,
    conversion: &BudgetConversion,
    sample: Option<&StateSample>,
) -> Result<LambdaCalibration, EvalError> {
    let policy = plan.model.policy();
    let c = &plan.manifest.config;
    let (gamma, scale, lagrangian) = (c.gamma, c.reward_scale, c.twins_learn_lagrangian());
    let alpha = plan.manifest.log_alpha.exp();
    let tail = tail_steps(gamma);
    let e = plan.envs.clamp(1, config.episodes.max(1));
    let quota = quotas(config.episodes, e);
    let boxed = (0..e).map(|_| plan.task.make_env()).collect();
    let mut collector = Collector::new(VecEnv::new(boxed, config.seed)?, LambdaPrior::Fixed { lambda }, config.seed)?;
    let w = w_of_lambda(lambda) as f32;
    let (w64, ws, w0) = (f64::from(w), vec![w; e], vec![0.0; e]);
    // The bonus's draws, apart from the acting noise: the episodes stay the frontier's.
    let mut draws = rand_chacha::ChaCha8Rng::seed_from_u64(config.seed ^ 0xb0_u64);
    let mut running: Vec<Running> = (0..e).map(|_| Running::default()).collect();
    let mut recorded = vec![0_usize; e];
    // (Q_c, G_t) of every counted state, and the recorded episodes' cost and reward sums.
    let (mut pairs, mut cost_sums, mut x_q) = (Vec::<(f64, f64)>::new(), Vec::<f64>::new(), Vec::<f32>::new());
    let mut reward_sums = Vec::<f64>::new();
    // (twins' value, soft return, its entropy part, action shift) of the same states.
    let mut twin_rows = Vec::<[f64; 4]>::new();
    while recorded.iter().zip(&quota).any(|(r, q)| r < q) {
        let step = collector.step(Acting::Policy(policy, config.actions.mode()))?;
        x_q.clear();
        for row in step.rows() {
            x_q.extend_from_slice(row.obs);
            x_q.extend_from_slice(row.action);
            x_q.push(w);
        }
        let q = plan.model.cost_values(&x_q)?;
        let twins = plan.model.twin_values(&x_q)?;
        let (_, log_prob) = policy.act_logged(step.obs(), &ws, &mut draws)?;
        let mean = policy.act(step.obs(), &ws, ActMode::Deterministic, &mut draws)?;
        let mean_0 = policy.act(step.obs(), &w0, ActMode::Deterministic, &mut draws)?;
        let a = policy.act_dim();
        for (i, row) in step.rows().enumerate() {
            let (reward, cost) = (scale * f64::from(row.reward), f64::from(row.cost));
            let episode = &mut running[i];
            episode.predicted.push(f64::from(q[i]));
            episode.costs.push(cost);
            episode.twins.push(f64::from(twins[i]));
            episode.r_hat.push(if lagrangian { (1.0 - w64) * reward - w64 * cost } else { reward });
            episode.bonus.push(-alpha * f64::from(log_prob[i]));
            let (at, at_0) = (&mean[i * a..(i + 1) * a], &mean_0[i * a..(i + 1) * a]);
            episode.shift.push(at.iter().zip(at_0).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>().sqrt());
        }
        for finished in step.finished() {
            let i = finished.summary.env_index;
            let episode = std::mem::take(&mut running[i]);
            // Envs past their share keep stepping, unrecorded (as the frontier's do).
            if recorded[i] >= quota[i] {
                continue;
            }
            recorded[i] += 1;
            cost_sums.push(finished.summary.cost_sum);
            reward_sums.push(finished.summary.reward_sum);
            let returns = discounted_returns(&episode.costs, gamma);
            let counted = if finished.summary.terminated { returns.len() } else { returns.len().saturating_sub(tail) };
            pairs.extend(episode.predicted.into_iter().zip(returns).take(counted));
            let (soft, entropy) = soft_returns(&episode.r_hat, &episode.bonus, gamma);
            let columns = episode.twins.into_iter().zip(soft).zip(entropy).zip(episode.shift);
            twin_rows.extend(columns.map(|(((q, g), h), d)| [q, g, h, d]).take(counted));
        }
    }
    // `run` refused horizons within the tail, so every episode counted a step at least.
    let (predicted_discounted, realized_discounted) = means(&pairs);
    let n_twin = twin_rows.len() as f64;
    let twin_mean = |k: usize| twin_rows.iter().map(|r| r[k]).sum::<f64>() / n_twin;
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (n, k) = (pairs.len(), bins.min(pairs.len()));
    let bins = (0..k)
        .map(|b| {
            let slice = &pairs[b * n / k..(b + 1) * n / k];
            let (predicted, realized) = means(slice);
            Bin { states: slice.len(), predicted, realized }
        })
        .collect();
    let replay_predicted_cost_sum = match sample {
        Some(s) => Some(conversion.to_episode(dvac_agent::search::sample_j_c(&plan.model, s, lambda)?)),
        None => None,
    };
    Ok(LambdaCalibration {
        lambda,
        episodes: cost_sums.len(),
        cost_sum: cost_sums.iter().sum::<f64>() / cost_sums.len() as f64,
        replay_predicted_cost_sum,
        predicted_cost_sum: conversion.to_episode(predicted_discounted),
        realized_cost_sum: conversion.to_episode(realized_discounted),
        predicted_discounted,
        realized_discounted,
        states: n,
        bins,
        reward_sum: reward_sums.iter().sum::<f64>() / reward_sums.len() as f64,
        twin_predicted_discounted: twin_mean(0),
        twin_realized_discounted: twin_mean(1),
        twin_entropy_discounted: twin_mean(2),
        action_shift: twin_mean(3),
    })
}

/// The mean of each half of non-empty pairs.
fn means(pairs: &[(f64, f64)]) -> (f64, f64) {
    let n = pairs.len() as f64;
    let (a, b) = pairs.iter().fold((0.0, 0.0), |(a, b), p| (a + p.0, b + p.1));
    (a / n, b / n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontier::evaluate_lambda;
    use dvac_agent::DvacConfig;
    use dvac_envs::TaskOptions;
    use std::collections::BTreeMap;
    use std::path::Path;

    #[test]
    fn returns_discount_what_follows_and_the_tail_is_where_gamma_k_reaches_one_percent() {
        let g = discounted_returns(&[1.0, 0.0, 2.0], 0.5);
        assert_eq!(g, [1.5, 1.0, 2.0]);
        assert!(discounted_returns(&[], 0.9).is_empty());
        assert_eq!(tail_steps(0.99), 459, "0.99^459 ≈ 0.0099, 0.99^458 ≈ 0.0100");
        assert_eq!(tail_steps(0.5), 7, "0.5^7 ≈ 0.0078, 0.5^6 ≈ 0.0156");
    }

    #[test]
    fn soft_returns_add_each_next_states_bonus_and_nothing_past_the_end() {
        // G_0 = 1 + 0.5·(4 + 0 + 0.5·(8 + 2)) = 5.5; the first state's own bonus never counts.
        let (g, h) = soft_returns(&[1.0, 0.0, 2.0], &[10.0, 4.0, 8.0], 0.5);
        assert_eq!(g, [5.5, 5.0, 2.0]);
        assert_eq!(h, [4.0, 4.0, 0.0]);
        let (g, h) = soft_returns(&[1.0, 0.0, 2.0], &[0.0; 3], 0.5);
        assert_eq!((g, h), (discounted_returns(&[1.0, 0.0, 2.0], 0.5), vec![0.0; 3]), "no bonus: the plain return");
    }

    /// An untrained agent with γ = 0.5 (7 tail steps), saved without a state sample.
    fn checkpoint_at(root: &Path) -> PathBuf {
        let config = DvacConfig { hidden: vec![16, 16], gamma: 0.5, ..DvacConfig::default() };
        let agent = dvac_agent::Dvac::new(config, 24, 2).expect("agent");
        checkpoint::save(&agent, root, &BTreeMap::from([("env_steps".to_owned(), 10)]), 2).expect("save")
    }

    fn config(root: &Path, out: &Path, horizon: u32) -> EvalConfig {
        EvalConfig {
            lambdas: Some(vec![0.0, 1.0]),
            episodes: 3,
            envs: Some(2),
            seed: 5,
            out_dir: out.to_path_buf(),
            ..EvalConfig::new(
                root.to_path_buf(),
                "PointGoal1".into(),
                TaskOptions { horizon, ..TaskOptions::default() },
            )
        }
    }

    #[test]
    fn a_run_counts_every_step_but_the_tail_on_the_frontiers_own_episodes() {
        let dir = tempfile::tempdir().expect("tempdir");
        let ckpt = checkpoint_at(&dir.path().join("ckpt"));
        let out = dir.path().join("out");
        let report = run(&config(&dir.path().join("ckpt"), &out, 40), 4).expect("calibration");
        assert_eq!((report.tail_steps, report.horizon, report.envs), (7, 40, 2));
        assert_eq!(report.rows.len(), 2);
        let (model, _) = checkpoint::load_cost_model(&ckpt).expect("load");
        let task = dvac_envs::task("PointGoal1", &TaskOptions { horizon: 40, ..TaskOptions::default() }).expect("task");
        let conversion = BudgetConversion::new(0.5, 40, BudgetScale::Stationary).expect("conversion");
        for (row, lambda) in report.rows.iter().zip([0.0, 1.0]) {
            assert_eq!((row.lambda, row.episodes, row.states), (lambda, 3, 3 * (40 - 7)));
            // The same episodes as `dvac-eval frontier` at this seed.
            let frontier =
                evaluate_lambda(model.policy(), &task, lambda, 3, 2, 5, EvalActions::Deterministic).expect("frontier");
            let mean = frontier.episodes.iter().map(|e| e.cost_sum).sum::<f64>() / 3.0;
            assert!((row.cost_sum - mean).abs() < 1e-9, "{} against {mean}", row.cost_sum);
            let reward = frontier.episodes.iter().map(|e| e.reward_sum).sum::<f64>() / 3.0;
            assert!((row.reward_sum - reward).abs() < 1e-9, "{} against {reward}", row.reward_sum);
            let twins = [row.twin_predicted_discounted, row.twin_realized_discounted, row.twin_entropy_discounted];
            assert!(twins.iter().all(|v| v.is_finite()), "{twins:?}");
            assert_ne!(row.twin_entropy_discounted, 0.0, "α = 1 untrained: the bonus counts");
            if lambda == 0.0 {
                assert_eq!(row.action_shift, 0.0, "λ = 0 against itself");
            } else {
                assert!(row.action_shift > 0.0, "w is an input of the policy");
            }
            assert_eq!(row.replay_predicted_cost_sum, None, "no state sample in a hand-made checkpoint");
            assert_eq!(row.bins.len(), 4);
            assert_eq!(row.bins.iter().map(|b| b.states).sum::<usize>(), row.states);
            assert!(row.bins.windows(2).all(|b| b[0].predicted <= b[1].predicted), "bins sorted by Q_c");
            let weighted = |f: fn(&Bin) -> f64| row.bins.iter().map(|b| f(b) * b.states as f64).sum::<f64>();
            let n = row.states as f64;
            assert!((weighted(|b| b.predicted) / n - row.predicted_discounted).abs() < 1e-9);
            assert!((weighted(|b| b.realized) / n - row.realized_discounted).abs() < 1e-9);
            assert!(row.realized_discounted >= 0.0, "costs are non-negative");
            assert_eq!(row.predicted_cost_sum, conversion.to_episode(row.predicted_discounted));
            assert_eq!(row.realized_cost_sum, conversion.to_episode(row.realized_discounted));
        }
        let written: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(CALIBRATION_JSON)).expect("json")).expect("parses");
        assert_eq!(written, serde_json::to_value(&report).expect("value"));
        let again = run(&config(&dir.path().join("ckpt"), &out, 40), 4).expect("again");
        assert_eq!(again.rows, report.rows, "the same seed, the same figures");
    }

    #[test]
    fn bad_inputs_are_refused_with_the_flag_at_fault() {
        let dir = tempfile::tempdir().expect("tempdir");
        checkpoint_at(&dir.path().join("ckpt"));
        let out = dir.path().join("out");
        let message = |c: &EvalConfig, bins| run(c, bins).expect_err("refused").to_string();
        assert_eq!(message(&config(&dir.path().join("ckpt"), &out, 40), 0), "--bins: must be at least 1");
        let short = message(&config(&dir.path().join("ckpt"), &out, 7), 3);
        assert!(short.starts_with("--horizon: episodes of 7 steps leave no step"), "{short}");
        assert!(!out.exists(), "refused before any episode or file");
        let mut c = config(&dir.path().join("ckpt"), &out, 40);
        c.lambdas = Some(vec![-1.0]);
        assert!(message(&c, 3).starts_with("--lambdas"));
    }
}
