//! `dvac-eval`: the offline tools' binary. Thin: parses flags, sets up logging, calls the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

use dvac_envs::TaskArgs;
use dvac_eval::frontier::{self, EvalConfig};
use dvac_eval::search::{self, SearchArgs, SearchMethod};
use dvac_eval::watch;

// Evaluation allocates and frees many short-lived tensor buffers per batch of envs; mimalloc
// reuses them where glibc's allocator returns large blocks to the OS.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "dvac-eval",
    version,
    about = "DVAC-rs offline tools: a checkpoint's λ frontier, the λ searches, plots"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Evaluate a checkpoint over a λ grid with deterministic actions: per λ the mean ± std of
    /// reward, cost and indicator-cost sums and goals; writes frontier.csv, episodes.csv,
    /// frontier.json and frontier.svg to --out-dir; the last stdout line is the JSON summary.
    Frontier {
        /// A checkpoint directory, or a checkpoint root whose LATEST names the newest.
        #[arg(long, env = "DVAC_CHECKPOINT")]
        checkpoint: PathBuf,
        #[command(flatten)]
        task: TaskArgs,
        /// Comma-separated λ values (default: --grid-points values even in λ/(1+λ) over
        /// [0, λ_max of the checkpoint's prior]).
        #[arg(long, env = "DVAC_LAMBDAS", allow_hyphen_values = true)]
        lambdas: Option<String>,
        /// Size of the default λ grid (0 with --budget: evaluate the searched λ alone).
        #[arg(long, env = "DVAC_GRID_POINTS", default_value_t = frontier::DEFAULT_GRID_POINTS)]
        grid_points: usize,
        /// Episodes per λ.
        #[arg(long, env = "DVAC_EPISODES", default_value_t = 10)]
        episodes: usize,
        /// Parallel envs per λ (default: one per episode).
        #[arg(long, env = "DVAC_ENVS")]
        envs: Option<usize>,
        /// Seed of the episode layouts, the same for every λ.
        #[arg(long, env = "DVAC_SEED", default_value_t = 0)]
        seed: u64,
        /// Directory of the result files.
        #[arg(long, env = "DVAC_OUT_DIR", default_value = "runs/eval")]
        out_dir: PathBuf,
        /// A per-episode cost budget: also search the λ meeting it (by --search), evaluate it
        /// and highlight it in the plot.
        #[arg(long, env = "DVAC_BUDGET")]
        budget: Option<f64>,
        /// How the budget's λ is searched.
        #[arg(long, value_enum, default_value = "replay")]
        search: SearchMethod,
        #[command(flatten)]
        latest: LatestArgs,
        /// Another evaluation's frontier.json (e.g. a SAC-PID run's) to draw as separate
        /// markers; repeatable.
        #[arg(long = "baseline")]
        baselines: Vec<PathBuf>,
        /// A cluster run's progress.jsonl: also draw its training curves (training.svg).
        #[arg(long)]
        training_log: Option<PathBuf>,
        /// How episodes act: the policy's mean action, or samples from π (the behaviour the
        /// critics were trained on; seeded by --seed).
        #[arg(long, value_enum, default_value = "deterministic")]
        actions: frontier::EvalActions,
    },
    /// Find the λ whose predicted per-episode cost meets --budget: "replay" from the
    /// checkpoint's stored state sample (the states acted nearest each λ; "replay-all": every
    /// one), "latest" online while acting --episodes episodes.
    /// The last stdout line is a JSON summary.
    Search {
        /// A checkpoint directory, or a checkpoint root whose LATEST names the newest.
        #[arg(long, env = "DVAC_CHECKPOINT")]
        checkpoint: PathBuf,
        /// Per-episode (undiscounted) cost-sum budget.
        #[arg(long, env = "DVAC_BUDGET")]
        budget: f64,
        /// Estimator of Ĵ_c.
        #[arg(long, value_enum, default_value = "replay")]
        method: SearchMethod,
        /// The task (its horizon converts the budget; "latest" acts in it).
        #[command(flatten)]
        task: TaskArgs,
        /// Episodes acted by "latest".
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Parallel envs of "latest".
        #[arg(long, default_value_t = 10)]
        envs: usize,
        /// Seed of "latest"'s episodes.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        latest: LatestArgs,
        /// "latest": serve the λ in use and the predicted cost on /metrics here while acting.
        #[arg(long, env = "DVAC_METRICS_ADDR")]
        metrics_addr: Option<std::net::SocketAddr>,
    },
    /// Follow a training run's checkpoint root and evaluate the newest checkpoint each time
    /// training has passed another --every-env-steps env steps (deterministic actions, the
    /// same layouts every time): the evaluation curve. One JSON line per point to --out, the
    /// last point's figures on /metrics (dvac_eval_reward_sum / dvac_eval_cost_sum by λ).
    /// Ends after the checkpoint at --until-env-steps, or on SIGTERM / Ctrl-C.
    Watch {
        /// The learner's checkpoint root (the directory whose LATEST names the newest).
        #[arg(long, env = "DVAC_CHECKPOINT")]
        checkpoint: PathBuf,
        #[command(flatten)]
        task: TaskArgs,
        /// Comma-separated λ values (default: --grid-points values even in λ/(1+λ) over
        /// [0, λ_max of the checkpoint's prior]; a baseline's own λ).
        #[arg(long, env = "DVAC_LAMBDAS", allow_hyphen_values = true)]
        lambdas: Option<String>,
        /// Size of the default λ grid.
        #[arg(long, env = "DVAC_GRID_POINTS", default_value_t = 3)]
        grid_points: usize,
        /// Episodes per λ.
        #[arg(long, env = "DVAC_EPISODES", default_value_t = 5)]
        episodes: usize,
        /// Parallel envs per λ (default: one per episode).
        #[arg(long, env = "DVAC_ENVS")]
        envs: Option<usize>,
        /// Seed of the episode layouts, the same for every point.
        #[arg(long, env = "DVAC_SEED", default_value_t = 0)]
        seed: u64,
        /// Env steps of training between two points.
        #[arg(long, env = "DVAC_EVERY_ENV_STEPS")]
        every_env_steps: u64,
        /// Stop after the checkpoint trained on this many env steps (the run's budget).
        #[arg(long, env = "DVAC_UNTIL_ENV_STEPS")]
        until_env_steps: Option<u64>,
        /// The curve file (JSON lines, appended to).
        #[arg(long, env = "DVAC_OUT", default_value = "runs/eval/eval-curve.jsonl")]
        out: PathBuf,
        /// Serve the last point's figures on /metrics here (port 0: any free port).
        #[arg(long, env = "DVAC_METRICS_ADDR")]
        metrics_addr: Option<std::net::SocketAddr>,
    },
    /// How well the cost critic predicts the cost that follows: per λ, episodes with the
    /// policy, Q_c at every visited state against the discounted cost that followed (binned by
    /// Q_c), beside the replay search's estimate and the measured cost sum; the twins against
    /// the soft return that followed, and how far λ moves the mean action; writes
    /// calibration.json to --out-dir; the last stdout line is the JSON summary.
    Calibration {
        /// A checkpoint directory, or a checkpoint root whose LATEST names the newest.
        #[arg(long, env = "DVAC_CHECKPOINT")]
        checkpoint: PathBuf,
        #[command(flatten)]
        task: TaskArgs,
        /// Comma-separated λ values (default: --grid-points values even in λ/(1+λ) over
        /// [0, λ_max of the checkpoint's prior]; a baseline's own λ).
        #[arg(long, env = "DVAC_LAMBDAS", allow_hyphen_values = true)]
        lambdas: Option<String>,
        /// Size of the default λ grid.
        #[arg(long, env = "DVAC_GRID_POINTS", default_value_t = 3)]
        grid_points: usize,
        /// Episodes per λ.
        #[arg(long, env = "DVAC_EPISODES", default_value_t = 20)]
        episodes: usize,
        /// Parallel envs per λ (default: one per episode).
        #[arg(long, env = "DVAC_ENVS")]
        envs: Option<usize>,
        /// Seed of the episode layouts, the same for every λ.
        #[arg(long, env = "DVAC_SEED", default_value_t = 0)]
        seed: u64,
        /// Equal-count bins of the visited states by Q_c.
        #[arg(long, default_value_t = 5)]
        bins: usize,
        /// Directory of calibration.json.
        #[arg(long, env = "DVAC_OUT_DIR", default_value = "runs/calibration")]
        out_dir: PathBuf,
        /// How episodes act: the policy's mean action, or samples from π.
        #[arg(long, value_enum, default_value = "deterministic")]
        actions: frontier::EvalActions,
    },
    /// The paper's Figure 3 from `make paper`'s paper.json: one panel per task, DVAC's λ grid
    /// averaged over its seeds, its searches and the baselines as markers; writes OUT.svg and
    /// OUT.png. The last stdout line is a JSON summary.
    Figure {
        /// `make paper`'s gathered runs (runs/paper/paper.json).
        #[arg(long)]
        paper: PathBuf,
        /// The figure's path without extension.
        #[arg(long, default_value = "runs/paper/figure3")]
        out: PathBuf,
    },
}

/// Settings of the "latest" search (`search --method latest`, `frontier --search latest`).
#[derive(Clone, Copy, Debug, clap::Args)]
struct LatestArgs {
    /// "latest": re-search every this many steps, where one step acts every env once.
    #[arg(long, default_value_t = 100)]
    every: u64,
    /// "latest": states in the window (each step adds one per env).
    #[arg(long, default_value_t = 1000)]
    window: usize,
    /// "latest": EMA weight of each new λ, in (0, 1].
    #[arg(long, default_value_t = 0.2)]
    ema: f64,
}

impl LatestArgs {
    fn config(self) -> dvac_agent::search::LatestConfig {
        let Self { every, window, ema } = self;
        dvac_agent::search::LatestConfig { window, every, ema, ..Default::default() }
    }
}

fn main() -> std::process::ExitCode {
    dvac_transport::telemetry::exit_code("dvac-eval", try_main())
}

fn try_main() -> anyhow::Result<()> {
    dvac_transport::telemetry::init_logging();
    match Cli::parse().command {
        Command::Frontier {
            checkpoint,
            task,
            lambdas,
            grid_points,
            episodes,
            envs,
            seed,
            out_dir,
            budget,
            search,
            latest,
            baselines,
            training_log,
            actions,
        } => {
            let config = EvalConfig {
                checkpoint,
                options: task.options(),
                task: task.task,
                lambdas: lambdas.as_deref().map(frontier::parse_lambdas).transpose()?,
                grid_points,
                episodes,
                envs,
                seed,
                out_dir,
                budget,
                search,
                latest: latest.config(),
                baselines,
                training_log,
                actions,
            };
            let report = frontier::run(&config).context("evaluation failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Search { checkpoint, budget, method, task, episodes, envs, seed, latest, metrics_addr } => {
            let args = SearchArgs {
                checkpoint,
                budget,
                method,
                options: task.options(),
                task: task.task,
                episodes,
                envs,
                seed,
                latest: latest.config(),
                metrics_addr,
            };
            let serving = |addr: std::net::SocketAddr| {
                println!("{}", serde_json::json!({"search": "serving", "metrics": format!("http://{addr}/metrics")}));
            };
            let report = search::run(&args, serving).context("search failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Watch {
            checkpoint,
            task,
            lambdas,
            grid_points,
            episodes,
            envs,
            seed,
            every_env_steps,
            until_env_steps,
            out,
            metrics_addr,
        } => {
            let eval = EvalConfig {
                lambdas: lambdas.as_deref().map(frontier::parse_lambdas).transpose()?,
                grid_points,
                episodes,
                envs,
                seed,
                ..EvalConfig::new(checkpoint, task.task.clone(), task.options())
            };
            let config = watch::WatchConfig {
                eval,
                every_env_steps,
                until_env_steps,
                out,
                poll: std::time::Duration::from_millis(500),
            };
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            stop_on_signal(std::sync::Arc::clone(&stop))?;
            let serving = |addr: std::net::SocketAddr| {
                println!("{}", serde_json::json!({"watch": "serving", "metrics": format!("http://{addr}/metrics")}));
            };
            let metrics = watch::WatchMetrics::default();
            let points = watch::run(&config, metrics_addr, &metrics, &stop, serving).context("watch failed")?;
            let summary = serde_json::json!({"watch": "done", "points": points.len(), "out": config.out});
            println!("{summary}");
        }
        Command::Calibration {
            checkpoint,
            task,
            lambdas,
            grid_points,
            episodes,
            envs,
            seed,
            bins,
            out_dir,
            actions,
        } => {
            let config = EvalConfig {
                lambdas: lambdas.as_deref().map(frontier::parse_lambdas).transpose()?,
                grid_points,
                episodes,
                envs,
                seed,
                out_dir,
                actions,
                ..EvalConfig::new(checkpoint, task.task.clone(), task.options())
            };
            let report = dvac_eval::calibration::run(&config, bins).context("calibration failed")?;
            println!("{}", serde_json::to_string(&report).context("summary is serialisable")?);
        }
        Command::Figure { paper, out } => {
            let runs = dvac_eval::paper::read(&paper)?;
            let panels = dvac_eval::paper::figure(&runs)?;
            let (svg, png) = (out.with_extension("svg"), out.with_extension("png"));
            std::fs::write(&svg, dvac_eval::plot::panels_svg(&panels)?)
                .with_context(|| format!("cannot write {}", svg.display()))?;
            std::fs::write(&png, dvac_eval::plot::panels_png(&panels)?)
                .with_context(|| format!("cannot write {}", png.display()))?;
            let summary = serde_json::json!({"figure": "done", "panels": panels.len(), "svg": svg, "png": png});
            println!("{summary}");
        }
    }
    Ok(())
}

/// Sets `stop` on SIGTERM or Ctrl-C, from a thread of its own.
fn stop_on_signal(stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let signal = runtime.block_on(async { dvac_transport::telemetry::shutdown_signal() })?;
    std::thread::spawn(move || {
        runtime.block_on(signal);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    Ok(())
}
