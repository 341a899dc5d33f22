//! The evaluation curve of a training run (`dvac-eval watch`). It runs as a process of its own
//! beside the learner and its actors, and follows the learner's checkpoint root. Each time
//! training has passed another `every_env_steps` env steps, it evaluates the newest checkpoint:
//! deterministic actions, the same layouts every time (`seed`), a few λ values across the prior
//! (or a baseline's own λ), a handful of episodes each.
//!
//! Each evaluation is one JSON line in the curve file ([`CurvePoint`]), and its figures are
//! gauges on `/metrics` (`dvac_eval_reward_sum` and `dvac_eval_cost_sum` by λ). It shares the
//! cores with the actors and never talks to the learner, so a slow evaluation delays only the
//! next point of the curve, never an update.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dvac_agent::checkpoint;
use serde::Serialize;

use crate::frontier::{self, EvalConfig, EvalError, FrontierRow};
use crate::serve::MetricsServer;

/// The curve file's name in a cluster's run directory.
pub const CURVE_FILE: &str = "eval-curve.jsonl";

/// What to evaluate, how often, and where the curve goes.
#[derive(Clone, Debug, PartialEq)]
pub struct WatchConfig {
    /// The evaluation of one checkpoint. Its `checkpoint` is the learner's checkpoint root (the
    /// directory whose `LATEST` names the newest); `out_dir`, `budget` and the plot inputs are
    /// not used.
    pub eval: EvalConfig,
    /// Env steps of training between two points of the curve (≥ 1).
    pub every_env_steps: u64,
    /// Stop once a checkpoint trained on this many env steps has been evaluated (the run's
    /// budget); `None`: until stopped.
    pub until_env_steps: Option<u64>,
    /// The curve file (JSON lines, appended to).
    pub out: PathBuf,
    /// How often the checkpoint root is looked at.
    pub poll: Duration,
}

/// One point of the curve: one checkpoint over its λ values.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CurvePoint {
    /// The checkpoint directory evaluated.
    pub checkpoint: PathBuf,
    /// Updates it was trained for.
    pub updates: u64,
    /// Env steps it was trained on.
    pub env_steps: u64,
    /// Seconds since the watch started, when the point was done.
    pub seconds: f64,
    /// Seconds the evaluation took.
    pub eval_seconds: f64,
    /// Per λ: mean ± std of reward, cost, indicator-cost sums and goals over the episodes.
    pub lambdas: Vec<FrontierRow>,
}

/// The gauges of the last point, served on `/metrics`.
#[derive(Clone)]
pub struct WatchMetrics {
    /// The registry they are in.
    pub registry: prometheus::Registry,
    /// Mean reward sum per episode at each λ.
    pub reward_sum: prometheus::GaugeVec,
    /// Mean cost sum per episode at each λ.
    pub cost_sum: prometheus::GaugeVec,
    /// Env steps the last evaluated checkpoint was trained on.
    pub env_steps: prometheus::IntGauge,
    /// Points evaluated.
    pub evaluations: prometheus::IntCounter,
}

impl Default for WatchMetrics {
    fn default() -> Self {
        use dvac_transport::telemetry::register;
        let registry = prometheus::Registry::new();
        let by_lambda = |name: &str, help: &str| {
            register(&registry, prometheus::GaugeVec::new(prometheus::Opts::new(name, help), &["lambda"]))
        };
        Self {
            reward_sum: by_lambda(
                "dvac_eval_reward_sum",
                "Mean reward sum per episode of the last evaluated checkpoint, deterministic actions.",
            ),
            cost_sum: by_lambda("dvac_eval_cost_sum", "Mean cost sum per episode of the last evaluated checkpoint."),
            env_steps: register(
                &registry,
                prometheus::IntGauge::new("dvac_eval_env_steps", "Env steps the last evaluated checkpoint trained on."),
            ),
            evaluations: register(
                &registry,
                prometheus::IntCounter::new("dvac_eval_evaluations_total", "Checkpoints evaluated for the curve."),
            ),
            registry,
        }
    }
}

impl WatchMetrics {
    fn record(&self, point: &CurvePoint) {
        for row in &point.lambdas {
            let label = lambda_label(row.lambda);
            self.reward_sum.with_label_values(&[&label]).set(row.reward_sum);
            self.cost_sum.with_label_values(&[&label]).set(row.cost_sum);
        }
        self.env_steps.set(i64::try_from(point.env_steps).unwrap_or(i64::MAX));
        self.evaluations.inc();
    }
}

/// A λ as a label: four decimals, enough to tell a grid's values apart.
fn lambda_label(lambda: f64) -> String {
    format!("{lambda:.4}")
}

/// The env-step count the next point is due at, after a point at `env_steps`: the next
/// multiple of `every` above it.
fn next_due(env_steps: u64, every: u64) -> u64 {
    let every = every.max(1);
    (env_steps / every).saturating_add(1).saturating_mul(every)
}

/// Why a watch stopped early.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    /// A setting out of range.
    #[error("{flag}: {reason}")]
    Invalid {
        /// The flag at fault.
        flag: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The curve file could not be written, or `/metrics` not served.
    #[error("{path}: {source}")]
    Io {
        /// The file or address.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A checkpoint could not be evaluated (other than one removed while being read).
    #[error(transparent)]
    Eval(Box<EvalError>),
}

/// The newest checkpoint under `root` and the env steps it was trained on, if there is one
/// with a readable manifest (a learner may be between writing one and pointing at it).
fn newest(root: &Path) -> Option<(PathBuf, u64)> {
    let dir = checkpoint::latest(root).ok().flatten()?;
    let manifest = checkpoint::read_manifest(&dir).ok()?;
    Some((dir, manifest.counters.get("env_steps").copied().unwrap_or(0)))
}

/// Follows `config.eval.checkpoint` and evaluates it at every due point until `stop` is set or
/// the `until_env_steps` point is done; serves the gauges on `metrics_addr` meanwhile. Returns
/// the points evaluated. A checkpoint the learner rotates away while it is being read is
/// skipped with a warning: the next one is evaluated instead.
///
/// # Errors
/// [`WatchError`] for bad settings, an unwritable curve file or metrics address, or a
/// checkpoint that does not fit the task.
pub fn run(
    config: &WatchConfig,
    metrics_addr: Option<std::net::SocketAddr>,
    metrics: &WatchMetrics,
    stop: &AtomicBool,
    on_serving: impl FnOnce(std::net::SocketAddr),
) -> Result<Vec<CurvePoint>, WatchError> {
    if config.every_env_steps == 0 {
        return Err(WatchError::Invalid { flag: "--every-env-steps", reason: "must be at least 1".into() });
    }
    if config.eval.episodes == 0 {
        return Err(WatchError::Invalid { flag: "--episodes", reason: "must be at least 1".into() });
    }
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| WatchError::Io { path, source }
    };
    if let Some(dir) = config.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let mut out = std::fs::OpenOptions::new().create(true).append(true).open(&config.out).map_err(io(&config.out))?;
    let server = match metrics_addr {
        Some(addr) => {
            let (server, bound) = MetricsServer::start(addr, metrics.registry.clone())
                .map_err(|source| WatchError::Io { path: format!("--metrics-addr {addr}"), source })?;
            on_serving(bound);
            Some(server)
        }
        None => None,
    };
    let result = follow(config, metrics, stop, &mut out);
    if let Some(server) = server {
        server.stop();
    }
    result
}

fn follow(
    config: &WatchConfig,
    metrics: &WatchMetrics,
    stop: &AtomicBool,
    out: &mut std::fs::File,
) -> Result<Vec<CurvePoint>, WatchError> {
    let start = Instant::now();
    let root = &config.eval.checkpoint;
    let (mut due, mut points) = (0u64, Vec::new());
    // The last checkpoint looked at, and the env steps it had then (a name can be reused).
    let mut last: Option<(PathBuf, u64)> = None;
    while !stop.load(Ordering::Relaxed) {
        // The run's last checkpoint is due whatever the cadence: it ends the watch.
        let final_one = |steps: u64| config.until_env_steps.is_some_and(|until| steps >= until);
        let found = newest(root).filter(|seen| last.as_ref() != Some(seen));
        let Some((dir, steps)) = found.filter(|(_, steps)| *steps >= due || final_one(*steps)) else {
            std::thread::sleep(config.poll);
            continue;
        };
        last = Some((dir.clone(), steps));
        let began = Instant::now();
        let eval = match frontier::evaluate_checkpoint(&EvalConfig { checkpoint: dir.clone(), ..config.eval.clone() }) {
            Ok(eval) => eval,
            // Rotated away between being named and being read: the next one will do.
            Err(EvalError::Checkpoint { path, source }) if !dir.exists() => {
                tracing::warn!(path = %path.display(), error = %source, "checkpoint gone before it was evaluated");
                continue;
            }
            Err(e) => return Err(WatchError::Eval(Box::new(e))),
        };
        let env_steps = eval.env_steps.unwrap_or(steps);
        let point = CurvePoint {
            checkpoint: eval.checkpoint,
            updates: eval.updates,
            env_steps,
            seconds: start.elapsed().as_secs_f64(),
            eval_seconds: began.elapsed().as_secs_f64(),
            lambdas: eval.rows,
        };
        let line = serde_json::to_string(&point)
            .map_err(|e| WatchError::Io { path: config.out.display().to_string(), source: std::io::Error::other(e) })?;
        writeln!(out, "{line}")
            .and_then(|()| out.flush())
            .map_err(|source| WatchError::Io { path: config.out.display().to_string(), source })?;
        metrics.record(&point);
        tracing::info!(env_steps, seconds = point.eval_seconds, "curve point evaluated");
        points.push(point);
        due = next_due(env_steps, config.every_env_steps);
        if final_one(env_steps) {
            break;
        }
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_fall_due_at_each_multiple_past_the_last() {
        assert_eq!(next_due(0, 1000), 1000);
        assert_eq!(next_due(999, 1000), 1000);
        assert_eq!(next_due(1000, 1000), 2000);
        // A checkpoint well past several multiples makes one point, not a burst.
        assert_eq!(next_due(5400, 1000), 6000);
        assert_eq!(next_due(u64::MAX, 1000), u64::MAX);
        assert_eq!(next_due(7, 0), 8, "0 is refused by run; here it counts as 1");
    }

    #[test]
    fn lambda_labels_tell_grid_values_apart() {
        let grid = frontier::lambda_grid(0.3, 10);
        let labels: std::collections::BTreeSet<String> = grid.iter().map(|&l| lambda_label(l)).collect();
        assert_eq!(labels.len(), grid.len());
        assert_eq!(lambda_label(0.0), "0.0000");
    }
}
