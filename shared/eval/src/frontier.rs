//! `dvac-eval frontier`: one trained universal policy π(a|s,λ) evaluated over a grid of λ — the
//! reward/cost frontier that a single training run buys.
//!
//! For every λ of the grid, N episodes run in the parallel envs of one [`VecEnv`] with the
//! policy's mean action (no exploration noise). Every λ replays the *same* episode seeds (the
//! same layouts), so that differences along the frontier come from λ, not from luck of the draw.
//! Per λ the figures are mean ± (population) standard deviation over episodes ([`Stat`]). Results go to `frontier.csv`, `episodes.csv`, `frontier.json` and the
//! plot `frontier.svg` in the output directory; the JSON is also the summary line.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dvac_agent::checkpoint::Manifest;
use dvac_agent::collect::{Acting, CollectError, Collector, Stat, quotas};
use dvac_agent::policy::CostModel;
use dvac_agent::search::SearchStatus;
use dvac_agent::{
    ActMode, AgentError, BudgetConversion, BudgetScale, LambdaPrior, Policy, checkpoint, lambda_of_w, w_of_lambda,
};
use dvac_core::{EnvError, EpisodeSummary, VecEnv};
use dvac_envs::{Task, TaskOptions};
use serde::Serialize;

use crate::plot::{self, BaselinePoint, Frontier, FrontierPoint, PlotError};
use crate::search::{SearchCmdError, SearchMethod, Searched};

/// λ values of the default grid.
pub const DEFAULT_GRID_POINTS: usize = 10;
/// The per-λ table.
pub const FRONTIER_CSV: &str = "frontier.csv";
/// One row per evaluated episode.
pub const EPISODES_CSV: &str = "episodes.csv";
/// The summary (the same object as the last stdout line).
pub const FRONTIER_JSON: &str = "frontier.json";
/// The frontier plot.
pub const FRONTIER_SVG: &str = "frontier.svg";
/// The frontier plot as an image.
pub const FRONTIER_PNG: &str = "frontier.png";
/// Training curves drawn from `--training-log`.
pub const TRAINING_SVG: &str = "training.svg";
/// The training curves as an image.
pub const TRAINING_PNG: &str = "training.png";

/// What to evaluate, and where the results go.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalConfig {
    /// A checkpoint directory, or a checkpoint root whose `LATEST` names the newest.
    pub checkpoint: PathBuf,
    /// Registry name of the task to evaluate on.
    pub task: String,
    /// Task variant (hazard count, horizon, LiDAR aliasing).
    pub options: TaskOptions,
    /// The λ values; `None` takes [`lambda_grid`] with `grid_points` values up to the
    /// checkpoint's λ_max.
    pub lambdas: Option<Vec<f64>>,
    /// Size of the default grid.
    pub grid_points: usize,
    /// Episodes per λ.
    pub episodes: usize,
    /// Parallel envs per λ; `None` runs all episodes of one λ at once.
    pub envs: Option<usize>,
    /// Seed of the episode layouts (the same for every λ).
    pub seed: u64,
    /// Directory of the CSV, JSON and SVG files (created if missing).
    pub out_dir: PathBuf,
    /// A per-episode cost budget: also search the λ that meets it (with `search`), evaluate
    /// that λ the same way, and highlight it in the plot.
    pub budget: Option<f64>,
    /// How the budget's λ is searched.
    pub search: SearchMethod,
    /// Settings of `search` = latest (window, re-search interval, EMA).
    pub latest: dvac_agent::search::LatestConfig,
    /// `frontier.json` files of other evaluations (e.g. SAC-PID runs) drawn as separate
    /// markers on the plot.
    pub baselines: Vec<PathBuf>,
    /// A training log (`progress.jsonl` of a cluster run) to draw as training curves, with
    /// the evaluation curve's lines it holds (`eval_…` keys) on the first panels.
    pub training_log: Option<PathBuf>,
    /// How the evaluated episodes act: the policy's mean action (the default, what a deployed
    /// policy runs) or samples from π (the behaviour the critics were trained on).
    pub actions: EvalActions,
}

impl EvalConfig {
    /// `checkpoint` on `task`: the default grid, 10 episodes per λ, one env per episode, seed 0,
    /// deterministic actions, no search, no plot inputs, into `runs/eval`.
    pub fn new(checkpoint: PathBuf, task: String, options: TaskOptions) -> Self {
        Self {
            checkpoint,
            task,
            options,
            lambdas: None,
            grid_points: DEFAULT_GRID_POINTS,
            episodes: 10,
            envs: None,
            seed: 0,
            out_dir: PathBuf::from("runs/eval"),
            budget: None,
            search: SearchMethod::Replay,
            latest: dvac_agent::search::LatestConfig::default(),
            baselines: Vec::new(),
            training_log: None,
            actions: EvalActions::Deterministic,
        }
    }
}

/// How evaluated episodes pick their actions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EvalActions {
    /// The mean action `tanh(μ(s, λ))`, no noise.
    #[default]
    Deterministic,
    /// Samples `a ~ π(·|s, λ)`, seeded by the episode seed (reproducible).
    Sampled,
}

impl EvalActions {
    /// The agent's acting mode.
    pub fn mode(self) -> ActMode {
        match self {
            Self::Deterministic => ActMode::Deterministic,
            Self::Sampled => ActMode::Sample,
        }
    }
}

/// Figures of one λ: the means and standard deviations over its episodes (one CSV row).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrontierRow {
    /// The dual variable.
    pub lambda: f64,
    /// The feature the policy sees, `λ/(1+λ)`.
    pub w: f64,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean reward sum per episode.
    pub reward_sum: f64,
    /// Its standard deviation over episodes.
    pub reward_sum_std: f64,
    /// Mean smooth (sigmoid) cost sum per episode: the figure budgets are stated in.
    pub cost_sum: f64,
    /// Its standard deviation.
    pub cost_sum_std: f64,
    /// Mean indicator cost sum per episode (the Safety-Gym count).
    pub cost_indicator_sum: f64,
    /// Its standard deviation.
    pub cost_indicator_sum_std: f64,
    /// Mean goals reached per episode.
    pub goals: f64,
    /// Its standard deviation.
    pub goals_std: f64,
    /// Mean episode length in env steps.
    pub length: f64,
    /// The cost sum the cost critic predicts for this λ: Ĵ_c over the checkpoint's state
    /// sample (method "replay"), on the episode scale; `None` without a state sample.
    pub predicted_cost_sum: Option<f64>,
}

/// The figures of one λ before they are summarised.
#[derive(Clone, Debug, PartialEq)]
pub struct LambdaEval {
    /// The dual variable.
    pub lambda: f64,
    /// Episodes in order: episode `j` ran in env `j mod E`, as that env's `j div E`-th episode.
    pub episodes: Vec<EpisodeSummary>,
}

impl LambdaEval {
    /// Mean ± std of every figure.
    pub fn row(&self) -> FrontierRow {
        let of = |f: fn(&EpisodeSummary) -> f64| Stat::of(&self.episodes.iter().map(f).collect::<Vec<_>>());
        let (reward, cost) = (of(|e| e.reward_sum), of(|e| e.cost_sum));
        let (indicator, goals) = (of(|e| e.cost_indicator_sum), of(|e| f64::from(e.goals_reached)));
        FrontierRow {
            lambda: self.lambda,
            w: w_of_lambda(self.lambda),
            episodes: self.episodes.len(),
            reward_sum: reward.mean,
            reward_sum_std: reward.std,
            cost_sum: cost.mean,
            cost_sum_std: cost.std,
            cost_indicator_sum: indicator.mean,
            cost_indicator_sum_std: indicator.std,
            goals: goals.mean,
            goals_std: goals.std,
            length: of(|e| f64::from(e.length)).mean,
            predicted_cost_sum: None,
        }
    }
}

/// The summary of an evaluation: `frontier.json` and the last stdout line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    /// Always `"done"`; marks the summary line.
    pub eval: &'static str,
    /// The checkpoint directory evaluated.
    pub checkpoint: PathBuf,
    /// Updates the checkpoint had applied.
    pub updates: u64,
    /// Env steps it was trained on, where its counters say.
    pub trained_env_steps: Option<u64>,
    /// Task name.
    pub task: String,
    /// Task variant, e.g. `hazards=8`.
    pub variant: String,
    /// Episode length in env steps.
    pub horizon: u32,
    /// Episodes per λ.
    pub episodes: usize,
    /// Parallel envs per λ.
    pub envs: usize,
    /// Seed of the episode layouts.
    pub seed: u64,
    /// `deterministic` (mean actions) or `sampled`.
    pub actions: EvalActions,
    /// λ_max of the checkpoint's prior.
    pub lambda_max: f64,
    /// The checkpoint's algorithm (`dvac`, `sac-pid`, `sac-lag`).
    pub algorithm: &'static str,
    /// The per-episode cost budget a `sac-pid` checkpoint's controller was trained to.
    pub trained_budget: Option<f64>,
    /// `"uniform-w"` (the default grid), `"given"` (`--lambdas`), `"trained"` (a baseline's
    /// one λ) or `"none"` (`--grid-points 0` with a budget: the searched λ alone).
    pub grid: &'static str,
    /// One row per λ, ascending.
    pub frontier: Vec<FrontierRow>,
    /// The markers read from `baselines`.
    pub baselines: Vec<BaselinePoint>,
    /// The training curves drawn from `training_log` (SVG), if one was given.
    pub training_plot: Option<PathBuf>,
    /// The same curves as a PNG.
    pub training_plot_png: Option<PathBuf>,
    /// Spearman's ρ between λ and the mean cost sum over the grid (`None` with fewer than two
    /// λ or constant values); a universal policy that trades cost for reward gives ρ near −1.
    pub cost_lambda_spearman: Option<f64>,
    /// Env steps taken, over all λ and envs.
    pub env_steps: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// The per-λ table.
    pub csv: PathBuf,
    /// The per-episode table.
    pub episodes_csv: PathBuf,
    /// This summary as a file.
    pub json: PathBuf,
    /// The frontier plot (SVG).
    pub plot: PathBuf,
    /// The frontier plot as a PNG.
    pub plot_png: PathBuf,
    /// The budget's λ and what it measured, with `budget`.
    pub search: Option<SearchResult>,
}

/// The searched λ of an evaluation with a budget, and what its episodes measured.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SearchResult {
    /// The per-episode cost budget d.
    pub budget: f64,
    /// `replay` or `latest`.
    pub method: SearchMethod,
    /// `feasible`, `infeasible` or `slack`.
    pub status: SearchStatus,
    /// The λ found (for "latest", the smoothed λ at the end).
    pub lambda: f64,
    /// The cost sum the critic predicts at λ.
    pub predicted_cost_sum: f64,
    /// Mean measured cost sum per episode (same episodes and layouts as the grid).
    pub cost_sum: f64,
    /// Its standard deviation.
    pub cost_sum_std: f64,
    /// Mean measured reward sum per episode.
    pub reward_sum: f64,
    /// Measured cost sum ÷ budget (the acceptance band is [0.6, 1.0]).
    pub cost_to_budget: f64,
    /// For "latest": `(env step, λ)` after every change.
    pub lambda_trace: Vec<(u64, f64)>,
    /// The search's full report (every λ evaluated and its Ĵ_c).
    pub details: Searched,
}

/// Why an evaluation could not run. Input errors name the command-line flag they come from.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A value out of range or unparsable.
    #[error("{flag}: {reason}")]
    Invalid {
        /// The flag at fault, e.g. `--lambdas`.
        flag: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The checkpoint could not be found or read.
    #[error("checkpoint {path}: {source}")]
    Checkpoint {
        /// The path given.
        path: PathBuf,
        /// Why it was refused.
        source: checkpoint::CheckpointError,
    },
    /// The checkpoint's networks do not fit the task.
    #[error(
        "checkpoint {path} was trained for obs {ckpt_obs} × act {ckpt_act}, but {task} has obs {task_obs} × act {task_act}"
    )]
    Mismatch {
        /// The checkpoint directory.
        path: PathBuf,
        /// The task evaluated on.
        task: String,
        /// The checkpoint's observation width.
        ckpt_obs: usize,
        /// The checkpoint's action width.
        ckpt_act: usize,
        /// The task's observation width.
        task_obs: usize,
        /// The task's action width.
        task_act: usize,
    },
    /// The task could not be built or stepped.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The policy refused its inputs.
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// Acting in the envs failed.
    #[error(transparent)]
    Collect(#[from] CollectError),
    /// The budget's λ search failed.
    #[error(transparent)]
    Search(#[from] SearchCmdError),
    /// An output file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The plot could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// The `frontier` flag of a [`LatestConfig`](dvac_agent::search::LatestConfig) field.
fn latest_flag(field: &str) -> &'static str {
    match field {
        "window" => "--window",
        "every" => "--every",
        "ema" => "--ema",
        _ => "--search",
    }
}

fn invalid(flag: &'static str, reason: impl Into<String>) -> EvalError {
    EvalError::Invalid { flag, reason: reason.into() }
}

/// The default grid: `points` values evenly spaced in `w = λ/(1+λ)` over `[0, w(λ_max)]`,
/// mapped back to λ, both ends included.
///
/// Even in `w` because `w` is what the networks see and the Lagrangian reward
/// `(1−w)·r − w·c` is linear in it: equal steps in `w` are equal changes of the trade-off. It
/// also matches the default prior (uniform in `w`), so every grid value is as well trained as
/// any other. In λ the grid is dense near 0 and sparse near λ_max (for λ_max = 20: 0, 0.12,
/// 0.27, 0.47, 0.73, 1.1, 1.7, 2.9, 5.5, 20). A λ_max of 0 or a single point gives `[0]`.
pub fn lambda_grid(lambda_max: f64, points: usize) -> Vec<f64> {
    if points <= 1 || lambda_max <= 0.0 || !lambda_max.is_finite() {
        return vec![0.0];
    }
    let w_max = w_of_lambda(lambda_max);
    let last = points - 1;
    (0..points).map(|i| if i == last { lambda_max } else { lambda_of_w(w_max * i as f64 / last as f64) }).collect()
}

/// Parses `--lambdas` (comma-separated, e.g. `0,0.5,1`) into ascending, de-duplicated values.
///
/// # Errors
/// [`EvalError::Invalid`] naming `--lambdas` for an empty list, a non-number, or a value that
/// is negative or not finite.
pub fn parse_lambdas(text: &str) -> Result<Vec<f64>, EvalError> {
    let mut lambdas = Vec::new();
    for item in text.split(',').map(str::trim) {
        let lambda: f64 = item.parse().map_err(|_| invalid("--lambdas", format!("{item:?} is not a number")))?;
        lambdas.push(lambda);
    }
    check_lambdas(lambdas)
}

/// Sorts and de-duplicates `lambdas` after checking each is finite and ≥ 0.
fn check_lambdas(mut lambdas: Vec<f64>) -> Result<Vec<f64>, EvalError> {
    if lambdas.is_empty() {
        return Err(invalid("--lambdas", "needs at least one value"));
    }
    if let Some(bad) = lambdas.iter().find(|l| !(l.is_finite() && **l >= 0.0)) {
        return Err(invalid("--lambdas", format!("every λ must be finite and ≥ 0, got {bad}")));
    }
    lambdas.sort_by(f64::total_cmp);
    lambdas.dedup();
    Ok(lambdas)
}

/// Average ranks (ties share the mean of their ranks), 1-based.
fn ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && values[order[end]] == values[order[start]] {
            end += 1;
        }
        let rank = (start + end + 1) as f64 / 2.0;
        for &i in &order[start..end] {
            ranks[i] = rank;
        }
        start = end;
    }
    ranks
}

/// Spearman's rank correlation of `x` and `y` (Pearson's on average ranks); `None` when fewer
/// than two pairs or either side is constant.
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 2 {
        return None;
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let (mx, my) = (Stat::of(&rx).mean, Stat::of(&ry).mean);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) = (rx.iter().map(|a| (a - mx).powi(2)).sum(), ry.iter().map(|b| (b - my).powi(2)).sum());
    (vx > 0.0 && vy > 0.0).then(|| cov / (vx * vy).sqrt())
}

/// The checkpoint directory `path` names: itself when it holds a manifest, else the one its
/// `LATEST` names.
///
/// # Errors
/// [`EvalError::Checkpoint`] when neither is there.
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf, EvalError> {
    checkpoint::resolve(path).map_err(|source| EvalError::Checkpoint { path: path.to_path_buf(), source })
}

/// Runs `episodes` episodes of `policy` at `lambda` in `envs` parallel envs of `task`, acting
/// by `actions`, with episode seeds from `seed` (env `i` draws from its own stream; sampled
/// actions draw their noise from the acting stream of `seed`).
///
/// Env `i` runs `⌈(episodes − i)/E⌉` episodes ([`Collector::collect_episodes`]), so every env's share is
/// fixed in advance and early-ending episodes cannot bias the mean toward short ones.
///
/// # Errors
/// [`EvalError::Env`] or [`EvalError::Collect`] from stepping or acting.
pub fn evaluate_lambda(
    policy: &Policy,
    task: &Task,
    lambda: f64,
    episodes: usize,
    envs: usize,
    seed: u64,
    actions: EvalActions,
) -> Result<LambdaEval, EvalError> {
    let e = envs.clamp(1, episodes.max(1));
    let boxed = (0..e).map(|_| task.make_env()).collect();
    let mut collector = Collector::new(VecEnv::new(boxed, seed)?, LambdaPrior::Fixed { lambda }, seed)?;
    let done = collector.collect_episodes(&quotas(episodes, e), Acting::Policy(policy, actions.mode()), |_| ())?;
    Ok(LambdaEval { lambda, episodes: done.into_iter().map(|f| f.summary).collect() })
}

/// The per-λ table as CSV (header, then one row per λ; columns as [`FrontierRow`]'s fields).
pub fn frontier_csv(rows: &[FrontierRow]) -> String {
    let mut out = String::from(
        "lambda,w,episodes,reward_sum,reward_sum_std,cost_sum,cost_sum_std,\
         cost_indicator_sum,cost_indicator_sum_std,goals,goals_std,length,predicted_cost_sum\n",
    );
    for r in rows {
        let predicted = r.predicted_cost_sum.map(|p| p.to_string()).unwrap_or_default();
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{},{predicted}",
            r.lambda,
            r.w,
            r.episodes,
            r.reward_sum,
            r.reward_sum_std,
            r.cost_sum,
            r.cost_sum_std,
            r.cost_indicator_sum,
            r.cost_indicator_sum_std,
            r.goals,
            r.goals_std,
            r.length
        );
    }
    out
}

/// One row per episode: `lambda,episode,env,seed,reward_sum,cost_sum,cost_indicator_sum,
/// goals,length,terminated`.
pub fn episodes_csv(evals: &[LambdaEval]) -> String {
    let mut out =
        String::from("lambda,episode,env,seed,reward_sum,cost_sum,cost_indicator_sum,goals,length,terminated\n");
    for eval in evals {
        for (j, e) in eval.episodes.iter().enumerate() {
            let _ = writeln!(
                out,
                "{},{j},{},{},{},{},{},{},{},{}",
                eval.lambda,
                e.env_index,
                e.seed,
                e.reward_sum,
                e.cost_sum,
                e.cost_indicator_sum,
                e.goals_reached,
                e.length,
                e.terminated
            );
        }
    }
    out
}

fn write(path: &Path, contents: impl AsRef<[u8]>) -> Result<(), EvalError> {
    std::fs::write(path, contents).map_err(|source| EvalError::Io { path: path.to_path_buf(), source })
}

/// Loads the checkpoint and checks the inputs, before any env is stepped.
fn prepare(config: &EvalConfig) -> Result<(PathBuf, CostModel, checkpoint::Manifest, Task), EvalError> {
    if config.episodes == 0 {
        return Err(invalid("--episodes", "must be at least 1"));
    }
    if config.envs == Some(0) {
        return Err(invalid("--envs", "must be at least 1"));
    }
    if config.lambdas.is_none() && config.grid_points == 0 && config.budget.is_none() {
        return Err(invalid("--grid-points", "must be at least 1 (0 only with --budget: the searched λ alone)"));
    }
    if config.budget.is_some() && config.search == SearchMethod::Latest {
        config.latest.validate().map_err(|e| EvalError::Invalid { flag: latest_flag(e.field), reason: e.reason })?;
    }
    let dir = resolve_checkpoint(&config.checkpoint)?;
    let (model, manifest) =
        checkpoint::load_cost_model(&dir).map_err(|source| EvalError::Checkpoint { path: dir.clone(), source })?;
    checkpoint::check_task(&dir, &config.task).map_err(|source| EvalError::Checkpoint { path: dir.clone(), source })?;
    if config.budget.is_some()
        && let Some(reason) = crate::search::unsearchable(&manifest)
    {
        return Err(invalid("--budget", reason));
    }
    let task = dvac_envs::task(&config.task, &config.options)?;
    let spec = task.spec();
    if (model.obs_dim(), model.act_dim()) != (spec.obs_dim(), spec.act_dim()) {
        return Err(EvalError::Mismatch {
            path: dir,
            task: config.task.clone(),
            ckpt_obs: model.obs_dim(),
            ckpt_act: model.act_dim(),
            task_obs: spec.obs_dim(),
            task_act: spec.act_dim(),
        });
    }
    Ok((dir, model, manifest, task))
}

/// What one evaluation works on: the checkpoint, its policy and cost critic, the task, and the
/// λ values to evaluate, all checked before any env is stepped.
pub(crate) struct Plan {
    pub(crate) dir: PathBuf,
    pub(crate) model: CostModel,
    pub(crate) manifest: Manifest,
    pub(crate) task: Task,
    /// Where the λ values come from (the report's `grid`).
    grid: &'static str,
    pub(crate) lambdas: Vec<f64>,
    lambda_max: f64,
    /// Parallel envs per λ.
    pub(crate) envs: usize,
}

impl Plan {
    /// `episodes` episodes of the policy at `lambda` (the layouts of `config.seed`).
    fn evaluate(&self, config: &EvalConfig, lambda: f64) -> Result<LambdaEval, EvalError> {
        let policy = self.model.policy();
        evaluate_lambda(policy, &self.task, lambda, config.episodes, self.envs, config.seed, config.actions)
    }
}

/// The files an evaluation wrote besides `frontier.json`.
struct Written {
    csv: PathBuf,
    episodes_csv: PathBuf,
    plot: PathBuf,
    plot_png: PathBuf,
    training_plot: Option<PathBuf>,
    training_plot_png: Option<PathBuf>,
}

/// Env steps the episodes of `eval` took.
fn steps_of(eval: &LambdaEval) -> u64 {
    eval.episodes.iter().map(|e| u64::from(e.length)).sum()
}

/// Evaluates the checkpoint over the λ grid and writes the CSV, JSON and SVG files: the plan,
/// then evaluate ([`evaluate_grid`]), search ([`search_budget`]) and write ([`write_outputs`]).
///
/// # Errors
/// [`EvalError::Invalid`] for bad inputs (checked before any episode runs), a missing,
/// corrupt or ill-fitting checkpoint, env or policy failures, unwritable outputs.
pub fn run(config: &EvalConfig) -> Result<EvalReport, EvalError> {
    let plan = plan(config)?;
    let baselines: Vec<BaselinePoint> =
        config.baselines.iter().map(|p| read_baseline(p)).collect::<Result<Vec<_>, _>>()?.concat();
    std::fs::create_dir_all(&config.out_dir)
        .map_err(|source| EvalError::Io { path: config.out_dir.clone(), source })?;
    let start = Instant::now();
    let (evals, rows) = evaluate_grid(&plan, config)?;
    let mut env_steps: u64 = evals.iter().map(steps_of).sum();
    let search = match config.budget {
        Some(budget) => {
            let (result, steps) = search_budget(&plan, config, budget)?;
            env_steps += steps;
            Some(result)
        }
        None => None,
    };
    let written = write_outputs(&plan, config, &rows, &evals, &baselines, search.as_ref())?;
    let (manifest, spec) = (&plan.manifest, plan.task.spec());
    let json = config.out_dir.join(FRONTIER_JSON);
    let report = EvalReport {
        eval: "done",
        checkpoint: plan.dir.clone(),
        updates: manifest.updates,
        trained_env_steps: manifest.counters.get("env_steps").copied(),
        task: spec.task.clone(),
        variant: spec.variant.clone(),
        horizon: spec.horizon,
        episodes: config.episodes,
        envs: plan.envs,
        seed: config.seed,
        actions: config.actions,
        lambda_max: plan.lambda_max,
        algorithm: manifest.config.algorithm.name(),
        trained_budget: manifest.config.trained_budget(),
        grid: plan.grid,
        baselines,
        cost_lambda_spearman: spearman(
            &rows.iter().map(|r| r.lambda).collect::<Vec<_>>(),
            &rows.iter().map(|r| r.cost_sum).collect::<Vec<_>>(),
        ),
        frontier: rows,
        env_steps,
        seconds: start.elapsed().as_secs_f64(),
        csv: written.csv,
        episodes_csv: written.episodes_csv,
        json: json.clone(),
        plot: written.plot,
        plot_png: written.plot_png,
        training_plot: written.training_plot,
        training_plot_png: written.training_plot_png,
        search,
    };
    let text =
        serde_json::to_string_pretty(&report).map_err(|e| EvalError::Io { path: json.clone(), source: e.into() })?;
    write(&json, text + "\n")?;
    Ok(report)
}

/// The checkpoint loaded and every input checked, with the λ values to evaluate.
pub(crate) fn plan(config: &EvalConfig) -> Result<Plan, EvalError> {
    let given = config.lambdas.clone().map(check_lambdas).transpose()?;
    let (dir, model, manifest, task) = prepare(config)?;
    let lambda_max = manifest.config.lambda_prior.lambda_max();
    let (grid, lambdas) = match (given, manifest.lambda()) {
        (Some(given), _) => ("given", given),
        // `--grid-points 0 --budget d`: only the searched λ is evaluated.
        (None, _) if config.grid_points == 0 => ("none", Vec::new()),
        // A baseline trained one λ: that is the policy to evaluate.
        (None, Some(trained)) => ("trained", vec![trained]),
        (None, None) => ("uniform-w", lambda_grid(lambda_max, config.grid_points)),
    };
    if let Some(&above) = lambdas.iter().find(|&&l| l > lambda_max) {
        tracing::warn!(lambda = above, lambda_max, "λ above the training prior's range: the policy extrapolates.");
    }
    let envs = config.envs.unwrap_or(config.episodes).min(config.episodes);
    Ok(Plan { dir, model, manifest, task, grid, lambdas, lambda_max, envs })
}

/// One checkpoint evaluated over its λ values, without files: what `dvac-eval watch` records.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointEval {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// Updates it was trained for.
    pub updates: u64,
    /// Env steps it was trained on, where the manifest counts them.
    pub env_steps: Option<u64>,
    /// The per-λ figures, in the order evaluated.
    pub rows: Vec<FrontierRow>,
}

/// Evaluates `config.checkpoint` over its λ values (as [`run`] does, with no search and no
/// files written).
///
/// # Errors
/// As [`run`].
pub fn evaluate_checkpoint(config: &EvalConfig) -> Result<CheckpointEval, EvalError> {
    let plan = plan(&EvalConfig { budget: None, ..config.clone() })?;
    let (_, rows) = evaluate_grid(&plan, config)?;
    Ok(CheckpointEval {
        env_steps: plan.manifest.counters.get("env_steps").copied(),
        updates: plan.manifest.updates,
        checkpoint: plan.dir,
        rows,
    })
}

/// Evaluate: every λ of the plan, and the per-λ rows with the cost the critic predicts.
fn evaluate_grid(plan: &Plan, config: &EvalConfig) -> Result<(Vec<LambdaEval>, Vec<FrontierRow>), EvalError> {
    let mut evals = Vec::with_capacity(plan.lambdas.len());
    for &lambda in &plan.lambdas {
        let eval = plan.evaluate(config, lambda)?;
        let row = eval.row();
        tracing::info!(lambda, reward = row.reward_sum, cost = row.cost_sum, goals = row.goals, "λ evaluated.");
        evals.push(eval);
    }
    let horizon = plan.task.spec().horizon;
    let predicted = predicted_cost_sums(&plan.dir, &plan.model, &plan.manifest, &plan.lambdas, horizon);
    let rows = evals
        .iter()
        .zip(predicted)
        .map(|(e, predicted)| FrontierRow { predicted_cost_sum: predicted, ..e.row() })
        .collect();
    Ok((evals, rows))
}

/// Search: the λ meeting `budget` by `config.search`, and the episodes that measure it; with
/// the env steps they took.
fn search_budget(plan: &Plan, config: &EvalConfig, budget: f64) -> Result<(SearchResult, u64), EvalError> {
    let horizon = plan.task.spec().horizon;
    let (searched, measured, trace) = match config.search {
        SearchMethod::Replay | SearchMethod::ReplayAll => {
            let searched =
                crate::search::search_replay(&plan.dir, &plan.model, &plan.manifest, budget, horizon, config.search)?;
            let eval = plan.evaluate(config, searched.lambda)?;
            (searched, eval, Vec::new())
        }
        SearchMethod::Latest => {
            let episodes = crate::search::EpisodePlan { episodes: config.episodes, envs: plan.envs, seed: config.seed };
            let run = crate::search::act_latest(
                &plan.model,
                &plan.manifest,
                &plan.task,
                budget,
                &config.latest,
                episodes,
                None,
            )?;
            let lambda = run.searched.lambda;
            (run.searched, LambdaEval { lambda, episodes: run.episodes }, run.lambda_trace)
        }
    };
    let row = measured.row();
    tracing::info!(
        budget,
        lambda = searched.lambda,
        status = %searched.status,
        cost = row.cost_sum,
        predicted = searched.predicted_cost_sum,
        "searched λ evaluated."
    );
    let result = SearchResult {
        budget,
        method: config.search,
        status: searched.status,
        lambda: searched.lambda,
        predicted_cost_sum: searched.predicted_cost_sum,
        cost_sum: row.cost_sum,
        cost_sum_std: row.cost_sum_std,
        reward_sum: row.reward_sum,
        cost_to_budget: if budget > 0.0 { row.cost_sum / budget } else { f64::INFINITY },
        lambda_trace: trace,
        details: searched,
    };
    Ok((result, steps_of(&measured)))
}

/// Write: the CSV tables, the frontier plot (with `baselines` and the search) and, given a
/// training log, the training curves.
fn write_outputs(
    plan: &Plan,
    config: &EvalConfig,
    rows: &[FrontierRow],
    evals: &[LambdaEval],
    baselines: &[BaselinePoint],
    search: Option<&SearchResult>,
) -> Result<Written, EvalError> {
    let out = |name: &str| config.out_dir.join(name);
    let spec = plan.task.spec();
    let (csv, episodes_csv_path) = (out(FRONTIER_CSV), out(EPISODES_CSV));
    write(&csv, frontier_csv(rows))?;
    write(&episodes_csv_path, episodes_csv(evals))?;
    let frontier = Frontier {
        title: format!("{} ({}), {} episodes per λ", spec.task, spec.variant, config.episodes),
        points: rows.iter().map(FrontierPoint::from).collect(),
        baselines: baselines.to_vec(),
        searched: search.map(|s| FrontierPoint {
            lambda: s.lambda,
            reward: s.reward_sum,
            cost: s.cost_sum,
            reward_std: 0.0,
            cost_std: s.cost_sum_std,
        }),
        search_note: search
            .map(|s| s.status)
            .filter(|&status| status != SearchStatus::Feasible)
            .map(|status| status.label().to_owned()),
    };
    let (plot, plot_png) = (out(FRONTIER_SVG), out(FRONTIER_PNG));
    write(&plot, plot::frontier_svg(&frontier)?)?;
    write(&plot_png, plot::frontier_png(&frontier)?)?;
    let (training_plot, training_plot_png) = match &config.training_log {
        Some(log) => {
            let text = std::fs::read_to_string(log).map_err(|source| EvalError::Io { path: log.clone(), source })?;
            let (svg, png) = (out(TRAINING_SVG), out(TRAINING_PNG));
            write(&svg, plot::training_curves_svg(&text, &plot::TRAINING_KEYS)?)?;
            write(&png, plot::training_curves_png(&text, &plot::TRAINING_KEYS)?)?;
            (Some(svg), Some(png))
        }
        None => (None, None),
    };
    Ok(Written { csv, episodes_csv: episodes_csv_path, plot, plot_png, training_plot, training_plot_png })
}

/// Ĵ_c(λ) over the checkpoint's state sample for every λ, on the episode scale; `None` for
/// every λ when the checkpoint has no state sample or the estimate fails (logged).
fn predicted_cost_sums(
    dir: &Path,
    model: &CostModel,
    manifest: &Manifest,
    lambdas: &[f64],
    horizon: u32,
) -> Vec<Option<f64>> {
    if manifest.config.algorithm.traits().trust_region() {
        // No cost critic to predict with.
        return vec![None; lambdas.len()];
    }
    let estimate = || -> Result<Vec<f64>, String> {
        let conversion = BudgetConversion::new(manifest.config.gamma, horizon, BudgetScale::Stationary)
            .map_err(|e| e.to_string())?;
        let sample = dvac_agent::checkpoint::load_states(dir, model.obs_dim()).map_err(|e| e.to_string())?;
        lambdas
            .iter()
            .map(|&l| {
                dvac_agent::search::sample_j_c(model, &sample, l)
                    .map(|j| conversion.to_episode(j))
                    .map_err(|e| e.to_string())
            })
            .collect()
    };
    match estimate() {
        Ok(values) => values.into_iter().map(Some).collect(),
        Err(reason) => {
            tracing::warn!(%reason, "no predicted cost sums (the cost critic over the state sample)");
            vec![None; lambdas.len()]
        }
    }
}

/// One marker per row of another evaluation's `frontier.json`, labelled with its algorithm,
/// the budget it was trained to if any, and λ (`sac-pid d=30 λ=0.71`, say).
fn read_baseline(path: &Path) -> Result<Vec<BaselinePoint>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io { path: path.to_owned(), source })?;
    let invalid = |reason: String| invalid("--baseline", format!("{}: {reason}", path.display()));
    let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?;
    let algorithm = json.get("algorithm").and_then(|a| a.as_str()).unwrap_or("baseline");
    let budget = match json.get("trained_budget").and_then(serde_json::Value::as_f64) {
        Some(d) => format!(" d={d}"),
        None => String::new(),
    };
    let rows = json.get("frontier").and_then(|f| f.as_array()).ok_or_else(|| invalid("no `frontier` array".into()))?;
    rows.iter()
        .map(|row| {
            let field = |name: &str| {
                row.get(name)
                    .and_then(serde_json::Value::as_f64)
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| invalid(format!("a frontier row lacks a finite `{name}`")))
            };
            let lambda = field("lambda")?;
            Ok(BaselinePoint {
                label: format!("{algorithm}{budget} {}", plot::lambda_label(lambda)),
                reward: field("reward_sum")?,
                cost: field("cost_sum")?,
            })
        })
        .collect()
}

impl From<&FrontierRow> for FrontierPoint {
    fn from(r: &FrontierRow) -> Self {
        FrontierPoint {
            lambda: r.lambda,
            reward: r.reward_sum,
            cost: r.cost_sum,
            reward_std: r.reward_sum_std,
            cost_std: r.cost_sum_std,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dvac_agent::DvacConfig;
    use std::collections::BTreeMap;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn the_default_grid_is_even_in_w_and_spans_zero_to_lambda_max() {
        let grid = lambda_grid(20.0, 10);
        assert_eq!(grid.len(), 10);
        assert_eq!(grid[0], 0.0);
        assert_eq!(grid[9], 20.0, "the end is λ_max exactly");
        let w: Vec<f64> = grid.iter().map(|&l| w_of_lambda(l)).collect();
        let step = w_of_lambda(20.0) / 9.0;
        assert!(w.windows(2).all(|p| close(p[1] - p[0], step)), "{w:?}");
        assert!(close(grid[1], lambda_of_w(step)));
        assert!((grid[8] - 5.5).abs() < 0.05, "{grid:?}");
        assert_eq!(lambda_grid(0.0, 10), vec![0.0]);
        assert_eq!(lambda_grid(5.0, 1), vec![0.0]);
        assert_eq!(lambda_grid(3.0, 2), vec![0.0, 3.0]);
    }

    #[test]
    fn stats_are_mean_and_population_std() {
        let s = Stat::of(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]);
        assert!(close(s.mean, 5.0) && close(s.std, 2.0), "{s:?}");
        let one = Stat::of(&[3.5]);
        assert!(close(one.mean, 3.5) && one.std == 0.0);
        assert_eq!(Stat::of(&[]), Stat { mean: 0.0, std: 0.0 });
    }

    #[test]
    fn spearman_ranks_with_ties() {
        let x = [0.0, 1.0, 2.0, 3.0];
        assert_eq!(spearman(&x, &[9.0, 5.0, 4.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&x, &[1.0, 2.0, 30.0, 400.0]), Some(1.0));
        // Ranks of y with a tie: 1, 2.5, 2.5, 4.
        let rho = spearman(&x, &[1.0, 2.0, 2.0, 3.0]).expect("defined");
        assert!(close(rho, 4.5 / (5.0f64 * 4.5).sqrt()), "{rho}");
        assert_eq!(spearman(&x, &[1.0; 4]), None);
        assert_eq!(spearman(&[1.0], &[1.0]), None);
    }

    #[test]
    fn lambdas_parse_sorted_and_bad_ones_name_the_flag() {
        assert_eq!(parse_lambdas("1, 0,0.5,1").expect("valid"), vec![0.0, 0.5, 1.0]);
        for bad in ["-0.5", "0,nan", "inf", "", "0,,1", "x"] {
            let message = parse_lambdas(bad).expect_err(bad).to_string();
            assert!(message.starts_with("--lambdas: "), "{bad:?}: {message}");
            assert!(!message.contains('\n'));
        }
    }

    fn episode(env_index: usize, reward_sum: f64, cost_sum: f64) -> EpisodeSummary {
        EpisodeSummary {
            env_index,
            seed: 7,
            reward_sum,
            cost_sum,
            cost_indicator_sum: cost_sum / 2.0,
            goals_reached: 1,
            length: 100,
            terminated: false,
        }
    }

    #[test]
    fn rows_and_csv_have_one_line_per_lambda_and_episode() {
        let evals = vec![
            LambdaEval { lambda: 0.0, episodes: vec![episode(0, 10.0, 4.0), episode(1, 14.0, 8.0)] },
            LambdaEval { lambda: 1.5, episodes: vec![episode(0, 6.0, 1.0), episode(1, 6.0, 3.0)] },
        ];
        let rows: Vec<FrontierRow> = evals.iter().map(LambdaEval::row).collect();
        assert_eq!(
            (rows[0].reward_sum, rows[0].reward_sum_std, rows[0].cost_sum, rows[0].cost_sum_std),
            (12.0, 2.0, 6.0, 2.0)
        );
        assert_eq!((rows[1].w, rows[1].cost_indicator_sum, rows[1].goals, rows[1].length), (0.6, 1.0, 1.0, 100.0));

        let csv = frontier_csv(&rows);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        let header: Vec<&str> = lines[0].split(',').collect();
        assert_eq!(header[..4], ["lambda", "w", "episodes", "reward_sum"]);
        assert!(lines.iter().all(|l| l.split(',').count() == header.len()));
        assert_eq!(lines[1], "0,0,2,12,2,6,2,3,1,1,0,100,", "no predicted cost without a state sample");

        let per_episode = episodes_csv(&evals);
        assert_eq!(per_episode.lines().count(), 5);
        assert_eq!(per_episode.lines().nth(4), Some("1.5,1,1,7,6,3,1.5,1,100,false"));

        let json = serde_json::to_value(&rows[1]).expect("json");
        let keys: Vec<&str> = json.as_object().expect("object").keys().map(String::as_str).collect();
        assert_eq!(keys.len(), header.len(), "the JSON rows carry the CSV's columns: {keys:?}");
        assert!(header.iter().all(|h| json.get(h).is_some()));
    }

    fn tiny_checkpoint(root: &Path, obs: usize, act: usize) -> PathBuf {
        let config = DvacConfig { hidden: vec![16, 16], ..DvacConfig::default() };
        let agent = dvac_agent::Dvac::new(config, obs, act).expect("agent");
        checkpoint::save(&agent, root, &BTreeMap::from([("env_steps".to_owned(), 123)]), 2).expect("save")
    }

    fn config(root: &Path, out: &Path) -> EvalConfig {
        let options = TaskOptions { horizon: 40, ..TaskOptions::default() };
        EvalConfig {
            lambdas: Some(vec![0.0, 2.0]),
            episodes: 3,
            envs: Some(2),
            seed: 11,
            out_dir: out.to_path_buf(),
            ..EvalConfig::new(root.to_path_buf(), "PointGoal1".into(), options)
        }
    }

    #[test]
    fn episodes_split_over_envs_by_share_and_repeat_exactly() {
        let dir = tempfile::tempdir().expect("tempdir");
        let ckpt = tiny_checkpoint(dir.path(), 24, 2);
        let (model, _) = checkpoint::load_cost_model(&ckpt).expect("load");
        let model = model.policy();
        let task = dvac_envs::task("PointGoal1", &TaskOptions { horizon: 30, ..TaskOptions::default() }).expect("task");
        let eval = evaluate_lambda(model, &task, 1.0, 5, 2, 3, EvalActions::Deterministic).expect("eval");
        let envs: Vec<usize> = eval.episodes.iter().map(|e| e.env_index).collect();
        assert_eq!(envs, [0, 1, 0, 1, 0], "env 0 runs 3 episodes, env 1 two");
        assert!(eval.episodes.iter().all(|e| e.length == 30));
        let seeds: std::collections::BTreeSet<u64> = eval.episodes.iter().map(|e| e.seed).collect();
        assert_eq!(seeds.len(), 5, "every episode has its own layout");
        assert_eq!(evaluate_lambda(model, &task, 1.0, 5, 2, 3, EvalActions::Deterministic).expect("again"), eval);
        let other = evaluate_lambda(model, &task, 0.0, 5, 2, 3, EvalActions::Deterministic).expect("λ = 0");
        let other_seeds: Vec<u64> = other.episodes.iter().map(|e| e.seed).collect();
        assert_eq!(other_seeds, eval.episodes.iter().map(|e| e.seed).collect::<Vec<_>>(), "same layouts per λ");
    }

    #[test]
    fn sampled_actions_repeat_by_seed_and_differ_from_the_mean() {
        let dir = tempfile::tempdir().expect("tempdir");
        let ckpt = tiny_checkpoint(dir.path(), 24, 2);
        let (model, _) = checkpoint::load_cost_model(&ckpt).expect("load");
        let model = model.policy();
        let task = dvac_envs::task("PointGoal1", &TaskOptions { horizon: 30, ..TaskOptions::default() }).expect("task");
        let sampled = evaluate_lambda(model, &task, 1.0, 4, 2, 3, EvalActions::Sampled).expect("sampled");
        assert_eq!(evaluate_lambda(model, &task, 1.0, 4, 2, 3, EvalActions::Sampled).expect("again"), sampled);
        let mean = evaluate_lambda(model, &task, 1.0, 4, 2, 3, EvalActions::Deterministic).expect("mean");
        let seeds = |e: &LambdaEval| e.episodes.iter().map(|x| x.seed).collect::<Vec<_>>();
        assert_eq!(seeds(&sampled), seeds(&mean), "the same layouts");
        let rewards = |e: &LambdaEval| e.episodes.iter().map(|x| x.reward_sum).collect::<Vec<_>>();
        assert_ne!(rewards(&sampled), rewards(&mean), "noise changes the trajectories");
    }

    #[test]
    fn run_writes_every_file_from_a_checkpoint_root() {
        let dir = tempfile::tempdir().expect("tempdir");
        tiny_checkpoint(&dir.path().join("ckpt"), 24, 2);
        let out = dir.path().join("out");
        let report = run(&config(&dir.path().join("ckpt"), &out)).expect("eval");
        assert_eq!(report.frontier.len(), 2);
        assert_eq!((report.grid, report.envs, report.trained_env_steps), ("given", 2, Some(123)));
        assert_eq!(report.env_steps, 2 * 3 * 40);
        assert_eq!(report.lambda_max, 20.0);
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(FRONTIER_JSON)).expect("json")).expect("parses");
        assert_eq!(json, serde_json::to_value(&report).expect("value"));
        assert_eq!(std::fs::read_to_string(out.join(FRONTIER_CSV)).expect("csv").lines().count(), 3);
        assert_eq!(std::fs::read_to_string(out.join(EPISODES_CSV)).expect("csv").lines().count(), 7);
        assert!(std::fs::read_to_string(out.join(FRONTIER_SVG)).expect("svg").contains("λ=2"));

        let mut grid = config(&dir.path().join("ckpt"), &out);
        (grid.lambdas, grid.grid_points, grid.episodes) = (None, 3, 1);
        let report = run(&grid).expect("default grid");
        assert_eq!(report.grid, "uniform-w");
        assert_eq!(report.frontier.iter().map(|r| r.lambda).collect::<Vec<_>>(), lambda_grid(20.0, 3));
    }

    #[test]
    fn bad_inputs_are_refused_before_any_episode() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().join("ckpt");
        tiny_checkpoint(&root, 24, 2);
        let out = dir.path().join("out");
        let message = |c: &EvalConfig| run(c).expect_err("refused").to_string();

        let mut c = config(&root, &out);
        c.episodes = 0;
        assert_eq!(message(&c), "--episodes: must be at least 1");
        let mut c = config(&root, &out);
        c.envs = Some(0);
        assert!(message(&c).starts_with("--envs"));
        let mut c = config(&root, &out);
        c.lambdas = Some(vec![0.0, f64::NAN]);
        assert!(message(&c).starts_with("--lambdas"));
        let mut c = config(&root, &out);
        c.task = "PointButton1".into();
        let m = message(&c);
        assert!(m.contains("obs 24") && m.contains("PointButton1 has obs 56"), "{m}");
        let mut c = config(&root, &out);
        (c.lambdas, c.grid_points) = (None, 0);
        assert!(message(&c).starts_with("--grid-points: must be at least 1 (0 only with --budget"));
        let mut c = config(&root, &out);
        (c.budget, c.search, c.latest.every) = (Some(10.0), SearchMethod::Latest, 0);
        assert!(message(&c).starts_with("--every"), "{}", message(&c));
        let mut c = config(&root, &out);
        (c.budget, c.search, c.latest.ema) = (Some(10.0), SearchMethod::Latest, 1.5);
        assert!(message(&c).starts_with("--ema"), "{}", message(&c));
        let mut c = config(&root, &out);
        c.checkpoint = dir.path().join("nowhere");
        let m = message(&c);
        assert!(m.contains("nowhere") && m.contains("no checkpoint"), "{m}");
        // A checkpoint trained in CarGoal1 has PointGoal1's widths: only its task record tells.
        let ckpt = checkpoint::resolve(&root).expect("latest");
        let record = checkpoint::TaskRecord { task: "CarGoal1".into(), hazards: None, horizon: 1000 };
        std::fs::write(ckpt.join(checkpoint::TASK_FILE), record.to_json()).expect("write");
        let m = message(&config(&root, &out));
        assert!(m.contains("trained in CarGoal1, not PointGoal1") && m.contains("--task CarGoal1"), "{m}");
        assert!(!out.exists(), "nothing written");
    }
}
