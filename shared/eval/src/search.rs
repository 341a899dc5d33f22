//! The λ that meets a per-episode cost budget (paper §IV-D), by two methods, the first with two
//! estimators:
//!
//! - **replay**: from the checkpoint alone — Ĵ_c over the state sample the learner stores with
//!   every checkpoint, bracketed and bisected once ([`search_replay`]). For each λ it averages
//!   the states acted nearest λ; **replay-all** averages every stored state, as eq. 27 reads
//!   with states from the replay;
//! - **latest**: online while acting — Ĵ_c over a window of the latest states, re-searched every
//!   k steps and smoothed by an EMA ([`act_latest`], which runs the episodes it adapts in).
//!
//! The budget d is an undiscounted per-episode cost sum; it is converted to Q_c's discounted
//! scale with [`BudgetConversion`] (γ from the checkpoint's config, the task's horizon),
//! searched there, and Ĵ_c is reported on both scales.

use dvac_agent::checkpoint::Manifest;
use dvac_agent::collect::{Acting, CollectError, Collector};
use dvac_agent::policy::CostModel;
use dvac_agent::search::{
    BudgetConversion, BudgetScale, LatestConfig, LatestSearch, SearchOptions, SearchReport, SearchStatus,
};
use dvac_agent::{ActMode, LambdaPrior};
use dvac_core::{EpisodeSummary, VecEnv};
use dvac_envs::Task;
use serde::Serialize;

use crate::serve::MetricsServer;

/// Why a search could not run.
#[derive(Debug, thiserror::Error)]
pub enum SearchCmdError {
    /// An argument is out of range, naming it.
    #[error("{0}")]
    Argument(String),
    /// The checkpoint has no state sample (or an unusable one).
    #[error("state sample: {0}")]
    States(#[from] dvac_agent::checkpoint::CheckpointError),
    /// The search failed (non-finite Ĵ_c, an agent error).
    #[error("λ search: {0}")]
    Search(String),
    /// Stepping the envs failed.
    #[error(transparent)]
    Env(#[from] dvac_core::EnvError),
    /// Acting failed.
    #[error(transparent)]
    Agent(#[from] dvac_agent::AgentError),
    /// Acting in the envs failed.
    #[error(transparent)]
    Collect(#[from] CollectError),
}

/// Which estimator of Ĵ_c feeds the search.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SearchMethod {
    /// The checkpoint's stored state sample: for each λ, the quarter of the states acted
    /// nearest it.
    Replay,
    /// The checkpoint's stored state sample, every state for every λ: the paper's replay
    /// method as eq. 27 states it. Its Ĵ_c mixes the states of the whole prior, so it reads
    /// the careful λs on riskier states than they visit.
    #[serde(rename = "replay-all")]
    ReplayAll,
    /// A window of the latest states while acting.
    Latest,
}

/// The outcome of a search, on both scales.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Searched {
    /// `"replay"`, `"replay-all"` or `"latest"`.
    pub method: SearchMethod,
    /// The per-episode budget d.
    pub budget: f64,
    /// d on Q_c's discounted scale.
    pub budget_discounted: f64,
    /// `feasible`, `infeasible` (even λ_max is over d: λ = λ_max) or `slack` (λ = 0 is under d);
    /// for "latest", of its last search.
    pub status: SearchStatus,
    /// The λ chosen (for "latest": the smoothed λ at the end).
    pub lambda: f64,
    /// Ĵ_c at `lambda` converted back to a per-episode cost sum: the cost the critic predicts
    /// for the λ reported (for "latest": over the final window).
    pub predicted_cost_sum: f64,
    /// States the (last) estimate averaged over.
    pub states: usize,
    /// The (last) search's evaluations.
    pub report: SearchReport,
}

/// The conversion for `manifest`'s γ and an episode horizon, and the default search options
/// (λ_max of the checkpoint's prior).
///
/// # Errors
/// [`SearchCmdError::Argument`] for a bad budget or horizon.
pub fn setup(
    manifest: &Manifest,
    budget: f64,
    horizon: u32,
) -> Result<(BudgetConversion, SearchOptions), SearchCmdError> {
    if !(budget.is_finite() && budget >= 0.0) {
        return Err(SearchCmdError::Argument(format!("--budget: {budget} is not a finite cost sum ≥ 0")));
    }
    let conversion = BudgetConversion::new(manifest.config.gamma, horizon, BudgetScale::Stationary)
        .map_err(|e| SearchCmdError::Argument(format!("--horizon: {e}")))?;
    let options = SearchOptions { lambda_max: manifest.config.lambda_prior.lambda_max(), ..SearchOptions::default() };
    options.validate().map_err(|e| SearchCmdError::Argument(format!("checkpoint λ prior: {e}")))?;
    Ok((conversion, options))
}

/// Methods "replay" and "replay-all" (`method`): searches λ for `budget` over the state sample
/// stored in checkpoint `dir`.
///
/// # Errors
/// [`SearchCmdError`] for a bad budget or horizon, a missing or unusable state sample, a
/// failed estimate, or `method` = latest.
pub fn search_replay(
    dir: &std::path::Path,
    model: &CostModel,
    manifest: &Manifest,
    budget: f64,
    horizon: u32,
    method: SearchMethod,
) -> Result<Searched, SearchCmdError> {
    let near = match method {
        SearchMethod::Replay => true,
        SearchMethod::ReplayAll => false,
        SearchMethod::Latest => {
            return Err(SearchCmdError::Argument("search_replay: method latest acts, it has no state sample".into()));
        }
    };
    let (conversion, options) = setup(manifest, budget, horizon)?;
    let sample = dvac_agent::checkpoint::load_states(dir, model.obs_dim())?;
    let budget_discounted = conversion.to_discounted(budget);
    let obs_dim = model.obs_dim().max(1);
    // Without acting λs, `states_near` keeps every state: that is replay-all.
    let lambdas = if near { sample.lambdas.as_deref() } else { None };
    let states_at = |lambda: f64| dvac_agent::search::states_near(&sample.states, lambdas, obs_dim, lambda);
    let report = dvac_agent::search::try_search(
        |lambda| dvac_agent::search::replay_j_c(model, &states_at(lambda), lambda),
        budget_discounted,
        &options,
    )
    .map_err(|e| SearchCmdError::Search(e.to_string()))?;
    let lambda = report.outcome.lambda();
    Ok(Searched {
        method,
        budget,
        budget_discounted,
        status: report.outcome.status(),
        lambda,
        predicted_cost_sum: conversion.to_episode(report.outcome.j_c()),
        states: states_at(lambda).len() / obs_dim,
        report,
    })
}

/// The gauges of method "latest" while it acts, served on `/metrics` by
/// `dvac-eval search --metrics-addr`.
#[derive(Clone)]
pub struct LatestMetrics {
    /// The registry they are in.
    pub registry: prometheus::Registry,
    /// The smoothed λ the policy acts with now.
    pub lambda: prometheus::Gauge,
    /// The cost sum the critic predicts at the latest search's λ (episode scale).
    pub predicted_cost_sum: prometheus::Gauge,
    /// The budget d searched for.
    pub budget: prometheus::Gauge,
    /// Episodes finished while adapting.
    pub episodes: prometheus::IntCounter,
    /// Cost sum per finished episode.
    pub episode_cost: prometheus::Histogram,
}

impl Default for LatestMetrics {
    fn default() -> Self {
        use dvac_transport::telemetry::{exponential, register};
        let registry = prometheus::Registry::new();
        let gauge = |name: &str, help: &str| register(&registry, prometheus::Gauge::new(name, help));
        Self {
            lambda: gauge("dvac_actor_search_lambda", "λ in use by the online (latest-state) search."),
            predicted_cost_sum: gauge(
                "dvac_actor_search_predicted_cost_sum",
                "Per-episode cost sum the cost critic predicts for the λ in use, over the window.",
            ),
            budget: gauge("dvac_actor_search_budget", "Per-episode cost budget d the search aims at."),
            episodes: register(
                &registry,
                prometheus::IntCounter::new("dvac_actor_search_episodes_total", "Episodes finished while λ adapts."),
            ),
            episode_cost: register(
                &registry,
                prometheus::Histogram::with_opts(
                    prometheus::HistogramOpts::new(
                        "dvac_actor_search_episode_cost",
                        "Cost sum per episode finished while λ adapts.",
                    )
                    .buckets(exponential(1.0, 2.0, 10)),
                ),
            ),
            registry,
        }
    }
}

/// What [`act_latest`] measured.
#[derive(Clone, Debug)]
pub struct LatestRun {
    /// The search outcome at the end.
    pub searched: Searched,
    /// The episodes acted while λ adapted, in order of completion.
    pub episodes: Vec<EpisodeSummary>,
    /// `(env step, λ in use)` after every re-search.
    pub lambda_trace: Vec<(u64, f64)>,
}

/// How many episodes "latest" acts, in how many parallel envs, from which seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodePlan {
    /// Episodes.
    pub episodes: usize,
    /// Parallel envs.
    pub envs: usize,
    /// Seed of the layouts.
    pub seed: u64,
}

/// Method "latest": acts `plan.episodes` deterministic episodes in `plan.envs` envs of `task`
/// (seeded by `plan.seed`), re-searching λ for `budget` every `config.every` steps over the latest
/// `config.window` states and acting with the EMA-smoothed λ.
///
/// # Errors
/// [`SearchCmdError`] for bad arguments, env or policy failures, or a failed estimate.
pub fn act_latest(
    model: &CostModel,
    manifest: &Manifest,
    task: &Task,
    budget: f64,
    config: &LatestConfig,
    plan: EpisodePlan,
    metrics: Option<&LatestMetrics>,
) -> Result<LatestRun, SearchCmdError> {
    let EpisodePlan { episodes, envs, seed } = plan;
    let horizon = task.spec().horizon;
    let (conversion, options) = setup(manifest, budget, horizon)?;
    let config = LatestConfig { search: options, ..config.clone() };
    let budget_discounted = conversion.to_discounted(budget);
    let mut latest = LatestSearch::new(config, model.obs_dim(), budget_discounted)
        .map_err(|e| SearchCmdError::Argument(format!("latest search: {e}")))?;
    let e = envs.clamp(1, episodes.max(1));
    let boxed = (0..e).map(|_| task.make_env()).collect();
    let mut collector = Collector::new(VecEnv::new(boxed, seed)?, LambdaPrior::Fixed { lambda: 0.0 }, seed)?;
    let (mut done, mut trace, mut steps) = (Vec::with_capacity(episodes), Vec::new(), 0u64);
    let mut last_lambda = f64::NAN;
    if let Some(m) = metrics {
        m.budget.set(budget);
    }
    // Ĵ_c of the smoothed λ in use, which the last raw search need not have evaluated.
    let predict = |states: &[f32], lambda: f64| {
        dvac_agent::search::replay_j_c(model, states, lambda).map_err(|e| SearchCmdError::Search(e.to_string()))
    };
    while done.len() < episodes {
        let lambda = latest
            .observe(collector.obs(), |states, l| dvac_agent::search::replay_j_c(model, states, l))
            .map_err(|e| SearchCmdError::Search(e.to_string()))?;
        if lambda.to_bits() != last_lambda.to_bits() {
            trace.push((steps, lambda));
            last_lambda = lambda;
            if let Some(m) = metrics {
                m.lambda.set(lambda);
                m.predicted_cost_sum.set(conversion.to_episode(predict(latest.states(), lambda)?));
            }
        }
        // The searched λ acts from this step on, in the running episodes too.
        collector.set_lambda_everywhere(lambda);
        let step = collector.step(Acting::Policy(model.policy(), ActMode::Deterministic))?;
        if let Some(m) = metrics {
            for e in step.finished() {
                m.episodes.inc();
                m.episode_cost.observe(e.summary.cost_sum);
            }
        }
        done.extend(step.finished().iter().map(|f| f.summary.clone()));
        steps += e as u64;
    }
    done.truncate(episodes);
    let report = latest.last_report().cloned().ok_or_else(|| SearchCmdError::Search("no search ran".into()))?;
    let searched = Searched {
        method: SearchMethod::Latest,
        budget,
        budget_discounted,
        status: report.outcome.status(),
        lambda: latest.lambda(),
        predicted_cost_sum: conversion.to_episode(predict(latest.states(), latest.lambda())?),
        states: latest.states().len() / model.obs_dim().max(1),
        report,
    };
    Ok(LatestRun { searched, episodes: done, lambda_trace: trace })
}

/// What `dvac-eval search` runs.
#[derive(Clone, Debug)]
pub struct SearchArgs {
    /// A checkpoint directory, or a checkpoint root whose `LATEST` names the newest.
    pub checkpoint: std::path::PathBuf,
    /// Per-episode cost budget d.
    pub budget: f64,
    /// Estimator.
    pub method: SearchMethod,
    /// Task (for the horizon; "latest" acts in it).
    pub task: String,
    /// Task variant.
    pub options: dvac_envs::TaskOptions,
    /// Episodes acted by "latest".
    pub episodes: usize,
    /// Parallel envs of "latest".
    pub envs: usize,
    /// Seed of "latest"'s episodes.
    pub seed: u64,
    /// Window, cadence and smoothing of "latest".
    pub latest: LatestConfig,
    /// Where "latest" serves its gauges (λ in use, predicted cost) on `/metrics` while it acts.
    pub metrics_addr: Option<std::net::SocketAddr>,
}

/// The last stdout line of `dvac-eval search`.
#[derive(Clone, Debug, Serialize)]
pub struct SearchCommandReport {
    /// Always `"done"`.
    pub search: &'static str,
    /// The checkpoint searched.
    pub checkpoint: std::path::PathBuf,
    /// The outcome.
    #[serde(flatten)]
    pub searched: Searched,
    /// For "latest": mean cost sum of the episodes acted while λ adapted.
    pub measured_cost_sum: Option<f64>,
    /// For "latest": mean reward sum of those episodes.
    pub measured_reward_sum: Option<f64>,
    /// For "latest": `(env step, λ)` after every change.
    pub lambda_trace: Vec<(u64, f64)>,
}

/// Why a checkpoint cannot be searched, if it cannot: the trust-region baselines have no cost
/// critic over λ, and trained to their one budget.
pub(crate) fn unsearchable(manifest: &Manifest) -> Option<String> {
    let config = &manifest.config;
    config.algorithm.traits().trust_region().then(|| {
        let budget = config.trained_budget().unwrap_or_default();
        format!(
            "{} has no cost critic over λ to search with: it trained to its own budget d = {budget}",
            config.algorithm.name()
        )
    })
}

/// Runs `dvac-eval search`; `on_serving` gets the metrics address once "latest" serves it.
///
/// # Errors
/// [`SearchCmdError`] for bad arguments or checkpoints and failed searches or episodes.
pub fn run(
    args: &SearchArgs,
    on_serving: impl FnOnce(std::net::SocketAddr),
) -> Result<SearchCommandReport, SearchCmdError> {
    let bad = |e: dvac_agent::checkpoint::CheckpointError| {
        SearchCmdError::Argument(format!("checkpoint {}: {e}", args.checkpoint.display()))
    };
    let dir = dvac_agent::checkpoint::resolve(&args.checkpoint).map_err(bad)?;
    let (model, manifest) = dvac_agent::checkpoint::load_cost_model(&dir).map_err(bad)?;
    dvac_agent::checkpoint::check_task(&dir, &args.task).map_err(bad)?;
    if let Some(reason) = unsearchable(&manifest) {
        return Err(SearchCmdError::Argument(format!("checkpoint {}: {reason}", dir.display())));
    }
    let task = dvac_envs::task(&args.task, &args.options)
        .map_err(|e| SearchCmdError::Argument(format!("--task {}: {e}", args.task)))?;
    let spec = task.spec();
    if (model.obs_dim(), model.act_dim()) != (spec.obs_dim(), spec.act_dim()) {
        return Err(SearchCmdError::Argument(format!(
            "checkpoint {} was trained for obs {} × act {}, but {} has obs {} × act {}",
            dir.display(),
            model.obs_dim(),
            model.act_dim(),
            args.task,
            spec.obs_dim(),
            spec.act_dim()
        )));
    }
    match args.method {
        SearchMethod::Replay | SearchMethod::ReplayAll => {
            let searched = search_replay(&dir, &model, &manifest, args.budget, spec.horizon, args.method)?;
            Ok(SearchCommandReport {
                search: "done",
                checkpoint: dir,
                searched,
                measured_cost_sum: None,
                measured_reward_sum: None,
                lambda_trace: Vec::new(),
            })
        }
        SearchMethod::Latest => {
            if args.episodes == 0 || args.envs == 0 {
                return Err(SearchCmdError::Argument("--episodes and --envs must be at least 1".into()));
            }
            let plan = EpisodePlan { episodes: args.episodes, envs: args.envs, seed: args.seed };
            let metrics = LatestMetrics::default();
            let server = args
                .metrics_addr
                .map(|addr| {
                    MetricsServer::start(addr, metrics.registry.clone())
                        .map_err(|e| SearchCmdError::Argument(format!("--metrics-addr {addr}: {e}")))
                })
                .transpose()?;
            let server = server.map(|(server, bound)| {
                on_serving(bound);
                server
            });
            let run = act_latest(&model, &manifest, &task, args.budget, &args.latest, plan, Some(&metrics));
            if let Some(server) = server {
                server.stop();
            }
            let run = run?;
            let mean = |f: fn(&EpisodeSummary) -> f64| {
                run.episodes.iter().map(f).sum::<f64>() / run.episodes.len().max(1) as f64
            };
            Ok(SearchCommandReport {
                search: "done",
                checkpoint: dir,
                measured_cost_sum: Some(mean(|e| e.cost_sum)),
                measured_reward_sum: Some(mean(|e| e.reward_sum)),
                lambda_trace: run.lambda_trace,
                searched: run.searched,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use dvac_agent::checkpoint;
    use dvac_agent::search::{NEAR_MIN, replay_j_c, states_near};

    use super::*;

    /// A checkpoint of untrained [16, 16] networks whose state sample holds 300 states acted at
    /// λ = 0 and 100 at λ = 2, each its own point of the 24-wide observation space.
    fn checkpoint_with_states(root: &std::path::Path) -> (std::path::PathBuf, Vec<f32>, Vec<f32>) {
        let config = dvac_agent::DvacConfig { hidden: vec![16, 16], ..dvac_agent::DvacConfig::default() };
        let agent = dvac_agent::Dvac::new(config, 24, 2).expect("agent");
        let states: Vec<f32> = (0..400 * 24).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let lambdas: Vec<f32> = (0..400).map(|i| if i < 300 { 0.0 } else { 2.0 }).collect();
        let bytes = checkpoint::encode_states(&states, &lambdas, 24).expect("encode");
        let counters = BTreeMap::from([("env_steps".to_owned(), 400)]);
        let extra = [(checkpoint::STATES_FILE, checkpoint::Extra::Bytes(&bytes))];
        (checkpoint::save_with(&agent, root, &counters, 1, &extra).expect("save"), states, lambdas)
    }

    #[test]
    fn replay_all_averages_every_stored_state_and_replay_those_acted_near() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (ckpt, states, lambdas) = checkpoint_with_states(dir.path());
        let (model, manifest) = checkpoint::load_cost_model(&ckpt).expect("load");
        let near = search_replay(&ckpt, &model, &manifest, 10.0, 1000, SearchMethod::Replay).expect("replay");
        let all = search_replay(&ckpt, &model, &manifest, 10.0, 1000, SearchMethod::ReplayAll).expect("replay-all");
        assert_eq!((near.method, all.method), (SearchMethod::Replay, SearchMethod::ReplayAll));
        assert_eq!(all.states, 400, "every stored state");
        assert_eq!(near.states, NEAR_MIN, "a quarter of 400, raised to the floor");
        // Each evaluation of replay-all is Ĵ_c over the whole sample at its λ; replay's over
        // the states acted nearest it, which at λ = 0 are the first 256 (all acted at 0).
        for e in &all.report.evaluations {
            assert_eq!(e.j_c, replay_j_c(&model, &states, e.lambda).expect("Ĵ_c"), "λ {}", e.lambda);
        }
        let first = &near.report.evaluations[0];
        assert_eq!(first.lambda, 0.0, "the grid starts at λ = 0");
        let nearest = states_near(&states, Some(&lambdas), 24, 0.0);
        assert_eq!(&nearest[..], &states[..NEAR_MIN * 24]);
        assert_eq!(first.j_c, replay_j_c(&model, &nearest, 0.0).expect("Ĵ_c"));
        assert_ne!(first.j_c, all.report.evaluations[0].j_c, "the two estimators read different states");
        assert_eq!(serde_json::to_value(&all).expect("json")["method"], "replay-all");

        let err = search_replay(&ckpt, &model, &manifest, 10.0, 1000, SearchMethod::Latest).expect_err("latest acts");
        assert!(err.to_string().contains("latest"), "{err}");
    }
}
